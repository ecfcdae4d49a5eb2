"""A fleet nobody else can join (issue 12): the CA, mutual TLS and access control, on real Zenoh.

Every check is made on the receiving side: a forged put is looked for where it would arrive
(the service's router session, a second client's subscriber, the service's counters), because
a put that access control denies vanishes without an error on the sender's side.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from triscan.fusion.bundle import unpack
from triscan.fusion.fuser import Fuser
from triscan.fusion.service import FusionService, export_key
from triscan.fusion.service import main as fusion_main
from triscan.fusion.settings import FusionSettings
from triscan.protocol import Pose, Profile, decode, encode, keys
from triscan.protocol.acl import access_control
from triscan.protocol.pki import FleetCA, KeyFolder, KeyFolderError, RosterWatch
from triscan.protocol.session import (
    client_config,
    data_publisher,
    first_reply,
    free_tcp_port,
    open_session,
    secure,
    secure_router_config,
    wait_for_subscribers,
)
from triscan.tools.keys_cli import main as keys_main

FLEET = "sec"
FORGED = b"forged by an outsider"


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> FleetCA:
    ca = FleetCA.init(tmp_path_factory.mktemp("keys") / "ca", FLEET)
    ca.issue("base", "base", ("127.0.0.1", "localhost"))
    for rid in ("r1", "r2", "r3"):
        ca.issue(rid)
    ca.issue("v1", "viewer")
    ca.issue("op1", "operator")
    return ca


def kf(ca: FleetCA, name: str) -> KeyFolder:
    return KeyFolder.load(ca.dir / name)


def tls_ep() -> str:
    return f"tls/127.0.0.1:{free_tcp_port()}"


def profile(robot: str, seq: int, boot: int = 7) -> Profile:
    pts = np.array([[0.2, 0.0, 0.0], [0.2, 0.01, 0.0]], dtype=np.float32)
    return Profile(robot_id=robot, boot_id=boot, seq=seq, sweep_id=1, capture_time_ns=1, joint_rad=0.0,
                   scanner="rear", points=pts, intensity=np.full(2, 200, np.uint8), quality=np.full(2, 90, np.uint8),
                   pose=Pose())


class Service:
    """The fusion service on a secured router (its roster watched), with a subscriber beside it."""

    def __init__(self, ca: FleetCA, ep: str) -> None:
        base = kf(ca, "base")
        self.router = open_session(secure_router_config(base, [ep]))
        self.settings = FusionSettings(fleet=FLEET, align=False)
        self.service = FusionService(Fuser(self.settings), self.router, self.settings,
                                     roster=RosterWatch(base.roster_path, period_s=0.0))
        self.seen: list[str] = []  # the keys of what reached the router's session, but its own publications
        self.payloads: list[bytes] = []
        self._sub = self.router.declare_subscriber(f"triscan/{FLEET}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        self.payloads.append(payload)
        key = str(sample.key_expr)
        own = (keys.fusion_key(FLEET, "status"), keys.fusion_key(FLEET, "obstacles"),  # the service's publications
               keys.fusion_key(FLEET, "points"))
        if (key not in own and "/fusion/ack/" not in key) or FORGED in payload:
            self.seen.append(key)

    def close(self) -> None:
        self._sub.undeclare()
        self.service.close()
        self.router.close()


@pytest.fixture
def svc(ca: FleetCA) -> Iterator[tuple[Service, str]]:
    ep = tls_ep()
    s = Service(ca, ep)
    yield s, ep
    s.close()


def raw_tls_client(ep: str, ca_pem: Path, cert: Path | None, key: Path | None) -> zenoh.Config:
    """A client config made by hand, as an outsider would (no KeyFolder checks)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    tls: dict[str, Any] = {"root_ca_certificate": str(ca_pem)}
    if cert is not None:
        tls |= {"connect_certificate": str(cert), "connect_private_key": str(key), "enable_mtls": True}
    c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


# ----------------------------------------------------------------------------- the CA and its folders


def test_keys_cli_makes_folders_private_keys_0600_never_printed(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path / "ca")
    assert keys_main(["init", "--fleet", "lab", "--dir", d]) == 0
    assert keys_main(["issue", "r1", "--dir", d]) == 0
    assert keys_main(["issue-base", "base", "--host", "10.0.0.5", "--host", "base.local", "--dir", d]) == 0
    assert keys_main(["issue-viewer", "v", "--dir", d]) == 0
    assert keys_main(["issue-operator", "op", "--dir", d]) == 0
    assert keys_main(["issue", "r2", "--dir", d]) == 0
    out = capsys.readouterr().out
    assert "PRIVATE KEY" not in out
    root = Path(d)
    assert stat.S_IMODE((root / "ca-key.pem").stat().st_mode) == 0o600
    for ident in ("r1", "base", "v", "op", "r2"):
        assert stat.S_IMODE((root / ident / "key.pem").stat().st_mode) == 0o600
        assert {"cert.pem", "key.pem", "ca.pem"} <= {p.name for p in (root / ident).iterdir()}
        assert (root / ident / "ca.pem").read_bytes() == (root / "ca.pem").read_bytes()
    r1, r2, base = KeyFolder.load(root / "r1"), KeyFolder.load(root / "r2"), KeyFolder.load(root / "base")
    assert (r1.name, r1.role, r1.fleet) == ("r1", "robot", "lab")
    assert base.hosts == ("10.0.0.5", "base.local")
    assert r1.base_hosts == () and r2.base_hosts == ("10.0.0.5", "base.local")  # r2 was issued after the base
    roster = base.roster()
    assert (roster.robots, roster.viewers, roster.operators, roster.bases) == (("r1", "r2"), ("v",), ("op",),
                                                                               ("base",))
    # revoke: off the roster; the name is never issued again
    assert keys_main(["revoke", "r1", "--dir", d]) == 0
    assert base.roster().robots == ("r2",)
    assert keys_main(["issue", "r1", "--dir", d]) == 2
    assert "never issued again" in capsys.readouterr().err
    assert keys_main(["issue-viewer", "r2", "--dir", d]) == 2  # names are unique across roles
    with pytest.raises(SystemExit):  # --host is required (argparse says so)
        keys_main(["issue-base", "b2", "--dir", d])
    capsys.readouterr()
    assert keys_main(["list", "--json", "--dir", d]) == 0
    listing = json.loads(capsys.readouterr().out)
    states = {r["name"]: r["state"] for r in listing["identities"]}
    assert states == {"r1": "revoked", "r2": "valid", "base": "valid", "v": "valid", "op": "valid"}
    assert all(r["days_left"] > 360 for r in listing["identities"])
    assert keys_main(["init", "--dir", d]) == 2  # never overwrites a CA
    assert keys_main(["list", "--dir", str(tmp_path / "nothing")]) == 2
    assert "fleet.json: missing" in capsys.readouterr().err


def test_key_folders_are_checked_when_loaded(ca: FleetCA, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    old = FleetCA.init(tmp_path / "old", FLEET)
    old.issue("gone", days=1, not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=3))
    with pytest.raises(KeyFolderError, match="expired"):
        KeyFolder.load(old.dir / "gone")
    old.issue("soon", days=10)
    with caplog.at_level(logging.WARNING, logger="triscan.protocol.pki"):
        KeyFolder.load(old.dir / "soon")
    assert "expires in" in caplog.text
    (old.dir / "soon" / "key.pem").chmod(0o644)
    with pytest.raises(KeyFolderError, match="readable by others"):
        KeyFolder.load(old.dir / "soon")
    (old.dir / "soon" / "key.pem").chmod(0o600)
    (old.dir / "soon" / "ca.pem").write_bytes((ca.dir / "ca.pem").read_bytes())  # a folder of mixed CAs
    with pytest.raises(KeyFolderError, match="not signed by the CA"):
        KeyFolder.load(old.dir / "soon")
    with pytest.raises(KeyFolderError, match="no such key folder"):
        KeyFolder.load(tmp_path / "nope")


def test_acl_has_one_subject_per_identity_and_no_wildcard(ca: FleetCA) -> None:
    acl = access_control(ca.roster())
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(len(s["cert_common_names"]) == 1 for s in acl["subjects"])
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == {"base", "r1", "r2", "r3", "v1", "op1"}
    robot_rules = [r for r in acl["rules"] if r["id"].startswith("robot-r1-")]
    puts = [r for r in robot_rules if "put" in r["messages"] and r["flows"] == ["ingress"]]
    assert puts and all(k == f"triscan/{FLEET}/robot/r1/**" for r in puts for k in r["key_exprs"])
    outgoing = [k for r in robot_rules if "put" in r["messages"] and r["flows"] == ["egress"] for k in r["key_exprs"]]
    # what reaches r1: its own acknowledgements only (fusion/ack/r1, a regional service's fusion/ack/r1/<region>)
    assert outgoing == [f"triscan/{FLEET}/fusion/ack/r1/**"]
    assert all(r["permission"] == "allow" for r in acl["rules"])


# ----------------------------------------------------------------------------- who can connect


def test_no_certificate_another_ca_or_an_expired_one_cannot_connect(ca: FleetCA, svc: tuple[Service, str],
                                                                    tmp_path: Path) -> None:
    _, ep = svc
    with pytest.raises(zenoh.ZError):
        zenoh.open(raw_tls_client(ep, ca.dir / "ca.pem", None, None))
    other = FleetCA.init(tmp_path / "other", FLEET)
    other.issue("r1")  # the same name, the wrong CA
    with pytest.raises(zenoh.ZError):
        zenoh.open(raw_tls_client(ep, ca.dir / "ca.pem", other.dir / "r1" / "cert.pem", other.dir / "r1" / "key.pem"))
    ca.issue("late", days=1, not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=2))  # expired yesterday
    late = ca.dir / "late"
    with pytest.raises(zenoh.ZError):
        zenoh.open(raw_tls_client(ep, ca.dir / "ca.pem", late / "cert.pem", late / "key.pem"))
    ca.revoke("late")
    # and the right certificate does connect
    with open_session(client_config([ep], identity=kf(ca, "r1"))):
        pass


def test_cli_without_keys_refuses_to_start_and_insecure_says_so(tmp_path: Path, ca: FleetCA) -> None:
    env = dict(os.environ, TRISCAN_KEYS=str(tmp_path / "nothing-here"))
    agent = [sys.executable, "-m", "triscan.agent.node", "--robot", "r1", "--sim", "paper_table1", "--once",
             "--connect-timeout-s", "1", "--spool-dir", str(tmp_path / "spool")]
    p = subprocess.run(agent, capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 2 and "--insecure" in p.stderr and "nothing-here" in p.stderr
    p = subprocess.run([*agent, "--keys", str(ca.dir / "r2")], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 2 and "speaks only as itself" in p.stderr
    p = subprocess.run([*agent, "--keys", str(ca.dir / "r1"), "--mode", "peer"], capture_output=True, text=True,
                       timeout=60, env=env)
    assert p.returncode == 2 and "peer mode" in p.stderr
    p = subprocess.run([*agent, "--insecure", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--no-multicast"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 1 and "INSECURE" in p.stderr  # said at start; then no router in 1 s
    assert fusion_main(["--keys", str(ca.dir / "r1"), "--listen", tls_ep()]) == 2  # a robot cannot be the base


# ----------------------------------------------------------------------------- what each identity may do


def test_a_robot_puts_only_under_its_own_keys(ca: FleetCA, svc: tuple[Service, str]) -> None:
    s, ep = svc
    seen_by_base: list[str] = []
    with (open_session(client_config([ep], identity=kf(ca, "base"))) as base_client,
          open_session(client_config([ep], identity=kf(ca, "r1"))) as r1):
        base_client.declare_subscriber(f"triscan/{FLEET}/robot/**", lambda x: seen_by_base.append(str(x.key_expr)))
        time.sleep(0.5)  # the declaration reaches the router (nothing tells r1's publisher of this one)
        pub = data_publisher(r1, keys.profile_key(FLEET, "r1"))
        assert wait_for_subscribers(pub, 10)  # the service's subscription is visible under ACL
        for key in (keys.profile_key(FLEET, "r2"), keys.fusion_key(FLEET, "obstacles"), keys.status_key(FLEET, "r2")):
            r1.put(key, encode(profile("r2", 0)))
            r1.put(key, FORGED)
        r1.put(keys.profile_key(FLEET, "r1"), encode(profile("r2", 1)))  # its own key, another robot's id
        pub.put(encode(profile("r1", 0)))
        assert _wait(lambda: s.service.fuser.counters.profiles == 1, 10)
        assert _wait(lambda: s.service.engine.rejected() == 1, 10)  # the wrong id inside, refused by the service
        time.sleep(0.5)
        assert sorted(set(s.seen)) == [keys.profile_key(FLEET, "r1")]
        assert sorted(set(seen_by_base)) == [keys.profile_key(FLEET, "r1")]
        assert s.service.status().profiles_accepted == 1 and s.service.status().profiles_rejected == 1
        assert s.service.fuser.robot_ids == ["r1"]
        # r1 hears its own acknowledgements, not r2's
        acks: dict[str, list[bytes]] = {"r1": [], "r2": []}
        subs = [r1.declare_subscriber(keys.ack_key(FLEET, r), lambda x, r=r: acks[r].append(x.payload.to_bytes()))
                for r in ("r1", "r2")]
        assert _wait(lambda: bool(acks["r1"]), 10)
        ack = decode(acks["r1"][-1])
        assert ack.robot_id == "r1" and ack.profiles_through == 1  # type: ignore[union-attr]
        s.service.fuser.ingest(profile("r2", 0))  # the service knows r2 too now: it acknowledges r2
        time.sleep(1.5)
        assert acks["r2"] == []
        for sub in subs:
            sub.undeclare()
        pub.undeclare()


def test_queries_resend_and_cloud_under_acl(ca: FleetCA, svc: tuple[Service, str], tmp_path: Path) -> None:
    s, ep = svc
    asked: dict[str, list[str]] = {"r1": [], "r2": []}

    def answer(rid: str) -> Callable[[zenoh.Query], None]:
        def cb(q: zenoh.Query) -> None:
            asked[rid].append(str(q.selector))
            q.reply(str(q.key_expr), json.dumps({"resent": 0, "missing": []}))
        return cb

    with (open_session(client_config([ep], identity=kf(ca, "r1"))) as r1,
          open_session(client_config([ep], identity=kf(ca, "r2"))) as r2,
          open_session(client_config([ep], identity=kf(ca, "v1"))) as viewer,
          open_session(client_config([ep], identity=kf(ca, "op1"))) as operator):
        q1 = r1.declare_queryable(keys.cmd_key(FLEET, "r1"), answer("r1"))
        q2 = r2.declare_queryable(keys.cmd_key(FLEET, "r2"), answer("r2"))
        # the service asks a robot to resend: answered
        assert _wait(lambda: s.service.request_resend("r1", 7, [3, 4], timeout_s=2) is not None, 10)
        # r1 cannot command r2; a viewer cannot command anyone; an operator can
        assert first_reply(r1, keys.cmd_key(FLEET, "r2", "laser") + "?on=1", 1.5) is None
        assert first_reply(viewer, keys.cmd_key(FLEET, "r2", "laser") + "?on=1", 1.5) is None
        assert asked["r2"] == []
        reply = first_reply(operator, keys.cmd_key(FLEET, "r2", "status"), 10)
        assert reply is not None and reply.ok is not None and len(asked["r2"]) == 1
        # the viewer reads the cloud; export (it writes files on the base) is the operator's
        reply = first_reply(viewer, keys.fusion_key(FLEET, "cloud"), 10)
        assert reply is not None and reply.ok is not None and reply.ok.payload.to_bytes().startswith(b"ply")
        assert first_reply(viewer, export_key(FLEET), 1.5) is None
        reply = first_reply(operator, export_key(FLEET), 60)
        assert reply is not None and reply.ok is not None
        assert "ply" in unpack(reply.ok.payload.to_bytes(), tmp_path / "op")
        assert (tmp_path / "op" / "fused.ply").exists()
        # a viewer cannot publish a summary, nor read a robot's data
        got: list[str] = []
        viewer.declare_subscriber(f"triscan/{FLEET}/robot/**", lambda x: got.append(str(x.key_expr)))
        points: list[bytes] = []  # ... but it reads the fused cloud as ROS 2 PointCloud2 (a ROS bridge's rights)
        viewer.declare_subscriber(keys.fusion_key(FLEET, "points"), lambda x: points.append(x.payload.to_bytes()))
        viewer.put(keys.fusion_key(FLEET, "obstacles"), FORGED)
        pub = data_publisher(r1, keys.profile_key(FLEET, "r1"))
        assert wait_for_subscribers(pub, 10)
        pub.put(encode(profile("r1", 9)))
        assert _wait(lambda: keys.profile_key(FLEET, "r1") in s.seen, 10)
        time.sleep(0.3)
        assert got == [] and keys.fusion_key(FLEET, "obstacles") not in s.seen
        assert _wait(lambda: bool(points), 10)
        from triscan.fusion.runexport import typestore

        cloud = typestore().deserialize_cdr(points[-1], "sensor_msgs/msg/PointCloud2")
        assert cloud.header.frame_id == "map" and cloud.width == len(s.service.fuser.fused()[0])
        for e in (q1, q2, pub):
            e.undeclare()


def test_a_revoked_robot_is_refused_at_once_and_reaches_nobody_after_the_restart(tmp_path: Path) -> None:
    ca = FleetCA.init(tmp_path / "ca", FLEET)
    ca.issue("base", "base", ("127.0.0.1",))
    ca.issue("r1")
    ca.issue("r3")
    ep = tls_ep()
    s = Service(ca, ep)
    try:
        with open_session(client_config([ep], identity=kf(ca, "r3"))) as r3:
            pub = data_publisher(r3, keys.profile_key(FLEET, "r3"))
            assert wait_for_subscribers(pub, 10)
            pub.put(encode(profile("r3", 0)))
            assert _wait(lambda: s.service.fuser.counters.profiles == 1, 10)
            ca.revoke("r3")  # while the service runs: the roster check refuses from now on
            pub.put(encode(profile("r3", 1)))
            assert _wait(lambda: s.service.engine.rejected() == 1, 10)
            assert s.service.fuser.counters.profiles == 1
            assert s.service.engine.receiver.stats().by_field == {"roster": 1}
            pub.undeclare()
    finally:
        s.close()
    s = Service(ca, ep)  # the restart: the router's rules no longer name r3
    asked: list[str] = []
    try:
        with (open_session(client_config([ep], identity=kf(ca, "r1"))) as r1,
              open_session(client_config([ep], identity=kf(ca, "base"))) as base_client,
              open_session(client_config([ep], identity=KeyFolder.load(ca.dir / "r3"))) as r3):
            heard: list[str] = []
            base_client.declare_subscriber(f"triscan/{FLEET}/robot/**", lambda x: heard.append(str(x.key_expr)))
            r3.declare_queryable(keys.cmd_key(FLEET, "r3"), lambda q: (asked.append("x"), q.reply(str(q.key_expr),
                                                                                                   b"{}")))
            pub3 = data_publisher(r3, keys.profile_key(FLEET, "r3"))
            pub3.put(encode(profile("r3", 3)))
            r3.put(keys.profile_key(FLEET, "r3"), encode(profile("r3", 2)))
            pub1 = data_publisher(r1, keys.profile_key(FLEET, "r1"))
            assert wait_for_subscribers(pub1, 10)
            # wait_for_subscribers can be met by the service's subscriber before base_client's has reached the
            # router: put until both have heard r1 (what arrives is tested, not what was sent)
            def r1_heard() -> bool:
                return keys.profile_key(FLEET, "r1") in heard and keys.profile_key(FLEET, "r1") in s.seen

            for seq in range(50):
                pub1.put(encode(profile("r1", seq)))
                if _wait(r1_heard, 0.2):
                    break
            assert r1_heard()
            time.sleep(0.3)
            assert keys.profile_key(FLEET, "r3") not in heard + s.seen
            assert s.service.request_resend("r3", 7, [0], timeout_s=1.0) is None and asked == []
            for e in (pub1, pub3):
                e.undeclare()
    finally:
        s.close()


def test_a_secured_session_refuses_what_would_bypass_it(ca: FleetCA, tmp_path: Path) -> None:
    from triscan.protocol.session import ZenohSettings

    r1 = kf(ca, "r1")
    with pytest.raises(KeyFolderError, match="peer mode"):
        secure(ZenohSettings(mode="peer"), r1)
    with pytest.raises(KeyFolderError, match="tls/"):
        secure(ZenohSettings(mode="client", connect=("udp/127.0.0.1:1",)), r1)
    assert secure(ZenohSettings(mode="client", connect=("tcp/127.0.0.1:1",)), r1).connect == ("tls/127.0.0.1:1",)
    # r1 was issued after the base: it connects there by default; one issued before knows no base
    assert secure(ZenohSettings(mode="client"), r1).connect == ("tls/127.0.0.1:7447",)
    early = FleetCA.init(tmp_path / "early", FLEET)
    early.issue("r0")
    early.issue("base", "base", ("127.0.0.1",))
    with pytest.raises(KeyFolderError, match="knows no base"):
        secure(ZenohSettings(mode="client"), KeyFolder.load(early.dir / "r0"))
    router = secure_router_config(kf(ca, "base"))
    assert router.listen == ("tls/127.0.0.1:7447",) and router.multicast is False  # never 0.0.0.0
    assert router.access_control is not None and router.access_control["default_permission"] == "deny"


def test_roster_watch_keeps_the_last_good_roster(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    ca = FleetCA.init(tmp_path / "ca", FLEET)
    ca.issue("base", "base", ("127.0.0.1",))
    ca.issue("r1")
    watch = RosterWatch(ca.dir / "base" / "roster.json", period_s=0.0)
    assert watch.admits("r1") and not watch.admits("r9")
    (ca.dir / "base" / "roster.json").write_text("{not json")
    with caplog.at_level(logging.ERROR):
        assert watch.admits("r1")
    assert "keeping the roster" in caplog.text
    ca.issue("r2")
    assert watch.admits("r2")


def test_agent_and_export_clis_over_mtls(ca: FleetCA, svc: tuple[Service, str], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """``triscan-agent --keys DIR/r1`` sweeps into the secured service; ``triscan-fusion export --keys``
    as an operator makes it export; as a viewer it is refused (no answer)."""
    s, ep = svc
    port = ep.rsplit(":", 1)[1]
    p = subprocess.run([sys.executable, "-m", "triscan.agent.node", "--robot", "r1", "--keys", str(ca.dir / "r1"),
                        "--connect", f"tcp/127.0.0.1:{port}", "--sim", "paper_table1", "--sweep", "0:5:5", "--once",
                        "--wait-subscriber-s", "10", "--spool-dir", str(tmp_path / "spool")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "tls/127.0.0.1:" in p.stderr and "INSECURE" not in p.stderr  # tcp/ became tls/
    assert _wait(lambda: s.service.fuser.counters.profiles == 2, 20)
    assert s.service.fuser.robot_ids == ["r1"]
    out = tmp_path / "exported"
    assert fusion_main(["export", "--keys", str(ca.dir / "op1"), "--connect", ep, "--out", str(out)]) == 0
    assert (out / "fused.ply").exists()
    capsys.readouterr()
    assert fusion_main(["export", "--keys", str(ca.dir / "v1"), "--connect", ep, "--out", str(out)]) == 2
    assert "runs as base or operator" in capsys.readouterr().err
