"""Headless Chromium driven over the DevTools protocol on a pipe (no WebSocket library needed).

``Chromium(profile_dir)`` starts ``chromium --headless --remote-debugging-pipe`` with the flags a
closed network needs (no background connections, no QUIC, no sync, a new empty profile) and
software WebGL (SwiftShader); :meth:`Chromium.open` loads a page in a new tab, :meth:`Page.screenshot`
returns a PNG as a person would see it, and :meth:`Page.requests` lists every URL the page asked
for. The protocol's messages are JSON, each ended by a NUL byte, on file descriptors 3 (to the
browser) and 4 (from it).
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--no-default-browser-check",
         # WebGL on the CPU: the viewer draws with it under --headless --disable-gpu
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader")


def _high_fd(fd: int) -> int:
    """``fd`` moved to a descriptor number of at least 10 (the old one closed)."""
    import fcntl

    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


class Chromium:
    """One headless browser; close it (or use it as a context manager)."""

    def __init__(self, profile_dir: Path, width: int = 1280, height: int = 800, log: Path | None = None) -> None:
        profile_dir.mkdir(parents=True, exist_ok=True)
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        # above 9, so that putting them on 3 and 4 overwrites neither (a test runner may hold low fds)
        to_browser_r, from_browser_w = (_high_fd(fd) for fd in (to_browser_r, from_browser_w))
        cmd = ["chromium", *FLAGS, f"--user-data-dir={profile_dir}", "--remote-debugging-pipe",
               f"--window-size={width},{height}", "about:blank"]
        self._err = (log or profile_dir / "chromium.log").open("wb")
        # the protocol's pipe must be fds 3 and 4 in the browser: a small launcher puts them there
        launch = ("import os, sys; r, w = int(sys.argv[1]), int(sys.argv[2]); os.dup2(r, 3); os.dup2(w, 4); "
                  "os.close(r); os.close(w); os.execvp(sys.argv[3], sys.argv[3:])")
        self.proc = subprocess.Popen([sys.executable, "-c", launch, str(to_browser_r), str(from_browser_w), *cmd],
                                     pass_fds=(to_browser_r, from_browser_w), stdin=subprocess.DEVNULL,
                                     stdout=self._err, stderr=subprocess.STDOUT, start_new_session=True)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf = b""
        self._id = 0
        self._lock = threading.Lock()
        self.events: list[dict[str, Any]] = []

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict[str, Any]:
        """Send one command and return its result (events that arrive meanwhile go to :attr:`events`)."""
        import select

        with self._lock:
            self._id += 1
            msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
            if session is not None:
                msg["sessionId"] = session
            os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
            while True:
                while b"\0" not in self._buf:
                    ready, _, _ = select.select([self._from_browser], [], [], timeout_s)
                    if not ready:
                        raise TimeoutError(f"chromium did not answer {method} within {timeout_s} s")
                    chunk = os.read(self._from_browser, 1 << 20)
                    if not chunk:
                        raise RuntimeError(f"chromium closed the pipe (exit {self.proc.poll()})")
                    self._buf += chunk
                line, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(line)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return dict(reply.get("result", {}))
                if "method" in reply:
                    self.events.append(reply)

    def open(self, url: str, block: tuple[str, ...] = ()) -> Page:
        """Load ``url`` in a new tab, recording its requests; requests to URLs matching a pattern of
        ``block`` (``*`` any characters) fail as on a network without them."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        self.call("Network.enable", session=session)
        if block:
            self.call("Network.setBlockedURLs", {"urls": list(block)}, session=session)
        self.call("Page.enable", session=session)
        self.call("Page.navigate", {"url": url}, session=session)
        return page

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_browser, self._from_browser):
            try:
                os.close(fd)
            except OSError:
                pass
        self._err.close()

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Page:
    """A tab of :class:`Chromium`."""

    def __init__(self, browser: Chromium, session: str) -> None:
        self.browser, self.session = browser, session

    def screenshot(self) -> bytes:
        """The page as it is drawn now, PNG bytes."""
        data = self.browser.call("Page.captureScreenshot", {"format": "png"}, session=self.session)["data"]
        return base64.b64decode(data)

    def requests(self) -> list[str]:
        """Every URL this page requested so far (the page, its scripts, its data connections)."""
        return [e["params"]["request"]["url"] for e in self.browser.events
                if e.get("method") == "Network.requestWillBeSent" and e.get("sessionId") == self.session]
