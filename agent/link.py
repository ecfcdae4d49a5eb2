"""A robot's data path to the fusion service on Zenoh: publish, keep, get acknowledged, resend.

:class:`RobotLink` is what a robot publishes its Profiles and SweepDones through — the agent
(:class:`~triscan.agent.node.Agent`) and the soak's load generator (``triscan-bench soak``) alike:

- one data publisher per key (``profile``, ``sweep``), RELIABLE with congestion control BLOCK
  (:func:`~triscan.protocol.session.data_publisher`);
- the :class:`~triscan.agent.outbox.Outbox`: published while a subscriber matches, spooled to disk
  (:class:`~triscan.agent.spool.Spool`) while none does, every message kept in the unacknowledged
  store (:class:`~triscan.agent.pending.Pending`) until the service's FusionAck covers it;
- the service's acknowledgements (``fusion/ack/<robot>``) and liveliness (``fusion/alive``: a
  service that acknowledges is there, worth waiting for);
- the ``resend`` command's work (:meth:`RobotLink.resend_command`): the service asks for the
  Profiles of a finished sweep it did not get;
- in a site of several regions (:mod:`triscan.protocol.site`), the keys naming the regions whose
  services need each message (:class:`~triscan.agent.routing.RegionRouter`), and the regional
  services' acknowledgements (``fusion/ack/<robot>/<region>``).

The link owns none of the robot's hardware and no command queryable; it is closed before its
session.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from triscan.agent.outbox import Outbox
from triscan.agent.pending import Pending, message_ident
from triscan.agent.routing import RegionRouter
from triscan.agent.spool import Spool
from triscan.protocol import FusionAck, Profile, SweepDone, encode, keys
from triscan.protocol.errors import TriscanError
from triscan.protocol.site import Site

log = logging.getLogger(__name__)

AckCallback = Callable[[FusionAck], None]


class RobotLink:
    """One robot's publishers, outbox and acknowledgement subscription on an open session.

    Parameters
    ----------
    session : zenoh.Session
        The robot's session (its own identity on a secured fleet); closed by the caller after
        :meth:`close`.
    fleet, robot_id : str
    boot_id : int
        This run's boot (the ``resend`` command refuses another boot's sequence numbers).
    spool_dir : pathlib.Path
        ``SPOOL_DIR/<robot>``: the spool, and ``unacked/`` under it.
    spool_max_bytes : int
        Bound on each of the spool and the unacknowledged store, bytes.
    resend_keep : int
        Profiles kept in memory after they went out, for :meth:`resend_command`.
    reoffer_s : float
        Offer a message again when no acknowledgement covered it this long after it was sent, s.
    on_ack : callable(FusionAck), optional
        Called with every valid acknowledgement after the outbox applied it (a Zenoh thread).
    site : Site, optional
        The site's regions: each Profile's key names the regions whose services need it (None: one
        fusion service for the fleet).
    """

    def __init__(self, session: Any, fleet: str, robot_id: str, boot_id: int, spool_dir: Path, *,
                 spool_max_bytes: int = 64 * 1024 * 1024, resend_keep: int = 1024, reoffer_s: float = 5.0,
                 on_ack: AckCallback | None = None, site: Site | None = None) -> None:
        from triscan.protocol.session import data_publisher

        self.session = session
        self.fleet = fleet
        self.robot_id = robot_id
        self.boot_id = int(boot_id)
        #: the keys of the Profiles and SweepDones: with the regions that need them in a site
        self.router = RegionRouter(fleet, robot_id, site)
        #: the key whose subscribers decide whether anyone listens (the fleet's, or every region's)
        self.profile_key = self.router.listen_key
        self.sweep_key = self.router.sweep_key()
        self._on_ack_hook = on_ack
        #: puts handed to Zenoh, by topic (``profile``, ``sweep``): first sends, offers again and resends
        self.puts: dict[str, int] = {"profile": 0, "sweep": 0}
        self._pubs_lock = threading.Lock()
        self.pubs = {  # a site's region keys get theirs as they are first used (_publisher)
            self.profile_key: data_publisher(session, self.profile_key),
            self.sweep_key: data_publisher(session, self.sweep_key),
        }
        spool_dir = Path(spool_dir)
        self.outbox = Outbox(self._put, self.listening, Spool(spool_dir, spool_max_bytes), keep=resend_keep,
                             pending=Pending(spool_dir / "unacked", spool_max_bytes), reoffer_s=reoffer_s)
        # the service's acknowledgements, and a site's regional services' (ack/<robot>/<region>)
        self._ack_sub = session.declare_subscriber(keys.ack_key(fleet, robot_id) + "/**", self._on_ack)
        self._service_sub = session.liveliness().declare_subscriber(keys.fusion_key(fleet, "alive"),
                                                                    self._on_service, history=True)

    # -- publishing

    def publish_profile(self, profile: Profile, payload: bytes | None = None) -> None:
        """Hand a Profile (``payload``: its encoding, if already made) to the outbox, on the key of the
        regions that need it."""
        self.outbox.send(self.router.profile_key(profile), encode(profile) if payload is None else payload,
                         tag=profile.seq)

    def publish_sweep(self, done: SweepDone) -> None:
        """Hand a SweepDone to the outbox (to every region of a site: each accounts for its sequence numbers)."""
        self.outbox.send(self.sweep_key, encode(done))

    def _publisher(self, key: str) -> Any:
        """The publisher of ``key`` (declared at its first use: a site's keys vary with the regions)."""
        pub = self.pubs.get(key)
        if pub is None:
            from triscan.protocol.session import data_publisher

            with self._pubs_lock:
                pub = self.pubs.get(key)
                if pub is None:
                    pub = self.pubs[key] = data_publisher(self.session, key)
        return pub

    def _put(self, key: str, payload: bytes) -> None:
        if self.router.site is not None and len(payload) >= 32 and "/profile/" in key:
            ident = message_ident(key, payload)
            if ident is not None:
                self.router.note(key, ident[0], ident[2])
        self._publisher(key).put(payload)
        topic = key.split("/")[4]  # triscan/<fleet>/robot/<robot>/<topic>[/<region>...]
        self.puts[topic] = self.puts.get(topic, 0) + 1

    def listening(self) -> bool:
        """Whether a subscriber matches the Profiles (False once the session is closing)."""
        try:
            return bool(self.pubs[self.profile_key].matching_status.matching)
        except Exception:  # session closing
            return False

    # -- the service's side

    def _on_service(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.outbox.service_seen = True

    def _on_ack(self, sample: Any) -> None:
        """The fusion service's FusionAck: what of ours it holds durably."""
        from triscan.protocol import decode
        from triscan.protocol.receiver import check_message_key

        try:
            msg = decode(sample.payload.to_bytes())
            parts = keys.parse_key(str(sample.key_expr))
            check_message_key(parts, msg)
            if not isinstance(msg, FusionAck):
                raise TriscanError(f"expected a FusionAck, got {type(msg).__name__}")
        except TriscanError as exc:
            log.warning("acknowledgement on %s ignored: %s", sample.key_expr, exc)
            return
        region = parts.regions[0] if parts.regions else None
        gone = self.outbox.on_ack(msg.boot_id, msg.profiles_through, msg.sweeps_through, region)
        if gone:
            log.debug("acknowledged: %d messages of boot %x", gone, msg.boot_id)
        if self._on_ack_hook is not None:
            self._on_ack_hook(msg)

    def resend_command(self, params: dict[str, str]) -> dict[str, Any]:
        """The ``cmd/resend`` command: publish again the kept Profiles of ``params["seqs"]``.

        Returns the reply (``boot_id``, how many were ``resent``, the seqs ``missing``: no longer
        kept; with ``params["region"]``, a regional service's request, also those that went only
        ``elsewhere``); raises ``ValueError`` for another boot's request or malformed seqs.
        """
        if "boot" in params and int(params["boot"], 0) != self.boot_id:
            raise ValueError(f"boot: {params['boot']} is not this run's ({self.boot_id:#x}): its profiles are gone")
        seqs = keys.parse_seqs(params.get("seqs", ""))
        elsewhere: list[int] = []
        if "region" in params:  # a regional service: the ones that went only to other regions are not its
            elsewhere, seqs = self.router.elsewhere(keys.check_name(params["region"], "region"), self.boot_id, seqs)
        resent, missing = self.outbox.resend(seqs) if seqs else ([], [])
        if resent:
            log.info("resent %d profiles on request (%d no longer kept)", len(resent), len(missing))
        answer: dict[str, Any] = {"boot_id": self.boot_id, "resent": len(resent), "missing": keys.format_seqs(missing)}
        if "region" in params:
            answer["elsewhere"] = keys.format_seqs(elsewhere)
        return answer

    # -- stopping

    def deliver(self, drain_s: float, ack_wait_s: float) -> bool:
        """Send what the spool holds (up to ``drain_s`` while a subscriber listens) and, with a service
        that acknowledges seen in this run, wait up to ``ack_wait_s`` until everything is sent and
        acknowledged — through an outage too (the link comes back). True when nothing is left."""
        box = self.outbox
        if len(box.spool) and self.listening():
            box.drain(drain_s)
        pending = box.pending
        if pending is None or not box.acks_expected:
            return not len(box.spool)
        deadline = time.monotonic() + ack_wait_s
        while (len(box.spool) or len(pending)) and time.monotonic() < deadline:
            if self.listening():
                box.drain(max(0.0, deadline - time.monotonic()))
                box.wait_acked(min(1.0, max(0.0, deadline - time.monotonic())))
            else:
                time.sleep(0.1)
        if len(box.spool) or len(pending):
            log.warning("%d messages unsent and %d not acknowledged after %.0f s: kept for the next run",
                        len(box.spool), len(pending), ack_wait_s)
            return False
        return True

    def close(self) -> None:
        """Stop the outbox (the spool stays on disk, synced) and undeclare the link's entities."""
        self.outbox.close()
        if len(self.outbox.spool):
            log.info("%d messages kept in the spool %s for the next run", len(self.outbox.spool),
                     self.outbox.spool.directory)
        for entity in (self._ack_sub, self._service_sub, *list(self.pubs.values())):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
