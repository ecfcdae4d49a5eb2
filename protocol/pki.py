"""A fleet's certificate authority and the identity folders of its robots, base stations and people.

One CA per fleet signs one certificate per identity; the certificate's common name *is* the
identity (a robot's CN is its robot id) and Zenoh's access control matches rules to it
(:mod:`triscan.protocol.acl`). Layout (public, ``docs/security.md``)::

    DIR/ca.pem            the fleet CA's certificate
    DIR/ca-key.pem        its private key (0600): keep this folder off the robots
    DIR/fleet.json        the registry: fleet name, every identity issued, revoked or not
    DIR/ID/cert.pem       an identity's certificate (CN = ID)
    DIR/ID/key.pem        its private key (0600)
    DIR/ID/ca.pem         a copy of the CA certificate
    DIR/ID/identity.json  fleet, name, role, the base stations' hosts known when issued
    DIR/NAME/roster.json  a base station's roster: identities issued and not revoked, by role

Roles: ``robot`` (puts only under its own keys), ``base`` (a fusion service; its certificate
is valid for the host names and IPs it is reached at), ``viewer`` (reads ``fusion/**``),
``operator`` (a viewer that may also command robots). Keys are ECDSA P-256 (small, fast, and
what rustls verifies); private keys are written 0600 and never printed or logged.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
import os
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from triscan.protocol.atomic import PRIVATE_MODE, write_bytes
from triscan.protocol.errors import TriscanError
from triscan.protocol.keys import check_name

log = logging.getLogger(__name__)

Role = Literal["robot", "base", "viewer", "operator"]
ROLES: Final[tuple[Role, ...]] = ("robot", "base", "viewer", "operator")
REGISTRY_FORMAT: Final = 1
CA_DAYS: Final = 3650
IDENTITY_DAYS: Final = 365
#: a certificate that expires within this many days is warned about when it is loaded
WARN_DAYS: Final = 30
CA_CERT, CA_KEY, REGISTRY = "ca.pem", "ca-key.pem", "fleet.json"
CERT, KEY, CA_COPY, IDENTITY, ROSTER = "cert.pem", "key.pem", "ca.pem", "identity.json", "roster.json"


class KeyFolderError(TriscanError):
    """A key folder that is missing, incomplete, expired or inconsistent (the message says which file)."""


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (0600), replacing any old file."""
    write_bytes(path, data, mode=PRIVATE_MODE)


def _write_public(path: Path, data: bytes) -> None:
    write_bytes(path, data)


def _write_json(path: Path, obj: Any) -> None:
    _write_public(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise KeyFolderError(f"{path}: missing") from None
    except (OSError, ValueError) as exc:
        raise KeyFolderError(f"{path}: unreadable ({exc})") from None
    if not isinstance(data, dict):
        raise KeyFolderError(f"{path}: expected a JSON object")
    return data


# ----------------------------------------------------------------------------- certificates


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _san(hosts: Iterable[str]) -> list[Any]:
    from cryptography import x509

    names: list[Any] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def make_ca(fleet: str, days: int = CA_DAYS, *, not_before: dt.datetime | None = None) -> tuple[Any, Any]:
    """A new self-signed fleet CA: (private key, certificate), CN ``triscan fleet <fleet> CA``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _new_key()
    start = not_before or _now() - dt.timedelta(minutes=5)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"triscan fleet {fleet} CA"),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "triscan")])
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_cert(ca_key: Any, ca_cert: Any, name: str, role: Role, hosts: Sequence[str] = (), days: int = IDENTITY_DAYS,
              *, not_before: dt.datetime | None = None) -> tuple[Any, Any]:
    """A new identity signed by the CA: (private key, certificate) with CN ``name``.

    Every identity may authenticate as a TLS client; a ``base`` also as a server, valid for
    ``hosts`` (DNS names or IP addresses, at least one).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    check_name(name, "identity name")
    if role not in ROLES:
        raise ValueError(f"role: expected one of {ROLES}, got {role!r}")
    if role == "base" and not hosts:
        raise ValueError("a base station's certificate needs at least one --host (a name or IP it is reached at)")
    key = _new_key()
    start = not_before or _now() - dt.timedelta(minutes=5)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if role == "base" else [])
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                                 x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName(_san(hosts)), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def load_cert(path: Path) -> Any:
    """The X.509 certificate in PEM file ``path`` (KeyFolderError naming the file if it is not one)."""
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise KeyFolderError(f"{path}: missing") from None
    except (OSError, ValueError) as exc:
        raise KeyFolderError(f"{path}: not a PEM certificate ({exc})") from None


def common_name(cert: Any) -> str:
    """The certificate's subject common name."""
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def signed_by(cert: Any, ca_cert: Any) -> bool:
    """Whether ``cert`` carries a valid signature of ``ca_cert``'s key."""
    from cryptography.exceptions import InvalidSignature

    try:
        cert.verify_directly_issued_by(ca_cert)
    except (InvalidSignature, ValueError, TypeError):  # a bad signature, another issuer, another key type
        return False
    return True


def days_left(cert: Any, now: dt.datetime | None = None) -> float:
    """Days until ``cert`` expires (negative once it has)."""
    return (cert.not_valid_after_utc - (now or _now())).total_seconds() / 86400.0


# ----------------------------------------------------------------------------- the CA folder


@dataclass(frozen=True, slots=True)
class IdentityRecord:
    """One issued identity as the registry keeps it."""

    name: str
    role: Role
    serial: str
    not_after: str
    hosts: tuple[str, ...] = ()
    revoked: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"role": self.role, "serial": self.serial, "not_after": self.not_after, "hosts": list(self.hosts),
                "revoked": self.revoked}


@dataclass(frozen=True, slots=True)
class Roster:
    """The identities a base station admits, by role (issued and not revoked)."""

    fleet: str
    robots: tuple[str, ...] = ()
    bases: tuple[str, ...] = ()
    viewers: tuple[str, ...] = ()
    operators: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"fleet": self.fleet, "robots": list(self.robots), "bases": list(self.bases),
                "viewers": list(self.viewers), "operators": list(self.operators)}

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str = "roster") -> Roster:
        try:
            fleet = check_name(data["fleet"], "fleet")
            lists = {k: tuple(check_name(n, k) for n in data.get(k, ())) for k in
                     ("robots", "bases", "viewers", "operators")}
        except (KeyError, TypeError, TriscanError) as exc:
            raise KeyFolderError(f"{where}: not a roster ({exc})") from None
        return cls(fleet, **lists)

    @classmethod
    def load(cls, path: Path) -> Roster:
        return cls.from_json(_read_json(path), str(path))


@dataclass
class FleetCA:
    """A fleet's CA folder: issue, list and revoke identities.

    Use :meth:`init` for a new fleet and :meth:`open` for an existing one.
    """

    dir: Path
    fleet: str
    ca_key: Any = field(repr=False)
    ca_cert: Any
    records: dict[str, IdentityRecord]

    @classmethod
    def init(cls, directory: Path, fleet: str = "default", days: int = CA_DAYS) -> FleetCA:
        """Make a new CA in ``directory`` (refuses to overwrite one)."""
        directory = Path(directory)
        check_name(fleet, "fleet")
        if (directory / CA_KEY).exists() or (directory / CA_CERT).exists():
            raise KeyFolderError(f"{directory}: already holds a fleet CA ({CA_CERT}); use another folder")
        key, cert = make_ca(fleet, days)
        directory.mkdir(parents=True, exist_ok=True)
        directory.chmod(0o700)  # the CA key's folder: its owner's only
        _write_private(directory / CA_KEY, _key_pem(key))
        _write_public(directory / CA_CERT, _cert_pem(cert))
        ca = cls(directory, fleet, key, cert, {})
        ca._save()
        log.info("fleet %s: CA made in %s, valid until %s", fleet, directory, cert.not_valid_after_utc.date())
        return ca

    @classmethod
    def open(cls, directory: Path) -> FleetCA:
        """Open the CA in ``directory`` (KeyFolderError naming what is missing)."""
        from cryptography.hazmat.primitives import serialization

        directory = Path(directory)
        reg = _read_json(directory / REGISTRY)
        cert = load_cert(directory / CA_CERT)
        try:
            key = serialization.load_pem_private_key((directory / CA_KEY).read_bytes(), password=None)
        except FileNotFoundError:
            raise KeyFolderError(f"{directory / CA_KEY}: missing (not a CA folder made by init?)") from None
        except (OSError, ValueError) as exc:
            raise KeyFolderError(f"{directory / CA_KEY}: not a PEM private key ({exc})") from None
        try:
            fleet = check_name(reg["fleet"], "fleet")
            records = {n: IdentityRecord(n, r["role"], r["serial"], r["not_after"], tuple(r.get("hosts", ())),
                                         r.get("revoked")) for n, r in dict(reg["identities"]).items()}
        except (KeyError, TypeError, TriscanError) as exc:
            raise KeyFolderError(f"{directory / REGISTRY}: not a fleet registry ({exc})") from None
        return cls(directory, fleet, key, cert, records)

    def _save(self) -> None:
        _write_json(self.dir / REGISTRY, {"format": REGISTRY_FORMAT, "fleet": self.fleet,
                                          "identities": {n: r.to_json() for n, r in sorted(self.records.items())}})
        roster = self.roster()
        for name in roster.bases:
            if (self.dir / name).is_dir():
                _write_json(self.dir / name / ROSTER, roster.to_json())

    def roster(self) -> Roster:
        """The identities issued and not revoked, by role."""
        live = [r for r in self.records.values() if r.revoked is None]

        def names(role: str) -> tuple[str, ...]:
            return tuple(sorted(r.name for r in live if r.role == role))

        return Roster(self.fleet, names("robot"), names("base"), names("viewer"), names("operator"))

    def base_hosts(self) -> tuple[str, ...]:
        """The hosts of every live base station, in issue order (the first is the default endpoint)."""
        return tuple(h for r in self.records.values() if r.role == "base" and r.revoked is None for h in r.hosts)

    def issue(self, name: str, role: Role = "robot", hosts: Sequence[str] = (), days: int = IDENTITY_DAYS,
              *, not_before: dt.datetime | None = None) -> Path:
        """Issue (or renew) ``name``'s certificate into ``DIR/name/``; returns that folder.

        A name keeps its role; a revoked name is never issued again (Zenoh's access control
        knows identities by common name, so a new certificate would revive the revoked one).
        """
        check_name(name, "identity name")
        if name in (CA_CERT, CA_KEY, REGISTRY):
            raise ValueError(f"{name!r} is a file of the CA folder")
        old = self.records.get(name)
        if old is not None and old.revoked is not None:
            raise KeyFolderError(f"{name} was revoked on {old.revoked}: a revoked name is never issued again "
                            f"(its old certificate would be admitted with it); choose a new name")
        if old is not None and old.role != role:
            raise KeyFolderError(f"{name} is already a {old.role}; names are unique across roles")
        key, cert = make_cert(self.ca_key, self.ca_cert, name, role, hosts, days, not_before=not_before)
        folder = self.dir / name
        _write_private(folder / KEY, _key_pem(key))
        _write_public(folder / CERT, _cert_pem(cert))
        _write_public(folder / CA_COPY, _cert_pem(self.ca_cert))
        self.records[name] = IdentityRecord(name, role, format(cert.serial_number, "x"),
                                            cert.not_valid_after_utc.isoformat(), tuple(hosts))
        _write_json(folder / IDENTITY, {"fleet": self.fleet, "name": name, "role": role, "hosts": list(hosts),
                                        "base_hosts": list(self.base_hosts())})
        self._save()
        log.info("%s %s %s: valid until %s", "renewed" if old else "issued", role, name,
                 cert.not_valid_after_utc.date())
        return folder

    def revoke(self, name: str) -> IdentityRecord:
        """Revoke ``name``: off every base station's roster (the ACL and the roster check follow it)."""
        rec = self.records.get(name)
        if rec is None:
            raise KeyFolderError(f"{name}: no such identity in {self.dir / REGISTRY}")
        if rec.revoked is None:
            rec = IdentityRecord(rec.name, rec.role, rec.serial, rec.not_after, rec.hosts, _now().isoformat())
            self.records[name] = rec
            self._save()
            if rec.role == "base" and (self.dir / name / ROSTER).exists():
                (self.dir / name / ROSTER).unlink()
            log.info("revoked %s %s", rec.role, name)
        return rec


# ----------------------------------------------------------------------------- an identity's folder


@dataclass(frozen=True, slots=True)
class KeyFolder:
    """One identity's folder, checked: what a process needs to open a TLS session.

    Attributes
    ----------
    dir : pathlib.Path
        The folder.
    name, role, fleet : str
        The certificate's common name, the role and the fleet (``identity.json``).
    not_after : datetime.datetime
        When the certificate expires (UTC).
    hosts : tuple of str
        A base station's own host names and IPs (its certificate is valid for them).
    base_hosts : tuple of str
        The base stations' hosts known when the certificate was issued (the default endpoint).
    """

    dir: Path
    name: str
    role: Role
    fleet: str
    not_after: dt.datetime
    hosts: tuple[str, ...] = ()
    base_hosts: tuple[str, ...] = ()

    @property
    def cert(self) -> Path:
        return self.dir / CERT

    @property
    def key(self) -> Path:
        return self.dir / KEY

    @property
    def ca(self) -> Path:
        return self.dir / CA_COPY

    @property
    def roster_path(self) -> Path:
        return self.dir / ROSTER

    def roster(self) -> Roster:
        """The base station's roster (KeyFolderError when this folder has none)."""
        return Roster.load(self.roster_path)

    @classmethod
    def load(cls, directory: Path, *, now: dt.datetime | None = None) -> KeyFolder:
        """Check and load ``directory``; warns when the certificate expires within :data:`WARN_DAYS`.

        Raises
        ------
        KeyFolderError
            A missing file, a certificate not signed by the folder's CA, an expired certificate,
            a key that is readable by others, or an ``identity.json`` that disagrees with it.
        """
        directory = Path(directory)
        if not directory.is_dir():
            raise KeyFolderError(f"{directory}: no such key folder (make one with triscan-keys issue)")
        info = _read_json(directory / IDENTITY)
        cert, ca = load_cert(directory / CERT), load_cert(directory / CA_COPY)
        if not (directory / KEY).is_file():
            raise KeyFolderError(f"{directory / KEY}: missing")
        mode = (directory / KEY).stat().st_mode & 0o777
        if mode & 0o077:
            raise KeyFolderError(f"{directory / KEY}: readable by others (mode {mode:o}); chmod 600 it")
        if not signed_by(cert, ca):
            raise KeyFolderError(f"{directory / CERT}: not signed by the CA in {directory / CA_COPY}")
        name = common_name(cert)
        if name != info.get("name"):
            raise KeyFolderError(f"{directory / IDENTITY}: names {info.get('name')!r}, the certificate {name!r}")
        role = info.get("role")
        if role not in ROLES:
            raise KeyFolderError(f"{directory / IDENTITY}: role {role!r} is not one of {ROLES}")
        for what, c in (("certificate", cert), ("CA certificate", ca)):
            left = days_left(c, now)
            if left < 0:
                raise KeyFolderError(f"{directory}: the {what} expired on {c.not_valid_after_utc:%Y-%m-%d}; "
                                f"issue a new one (triscan-keys issue)")
            if left < WARN_DAYS:
                log.warning("%s: the %s expires in %.0f days (%s): renew it with triscan-keys issue", directory,
                            what, left, f"{c.not_valid_after_utc:%Y-%m-%d}")
        try:
            fleet = check_name(info.get("fleet"), "fleet")
        except TriscanError as exc:
            raise KeyFolderError(f"{directory / IDENTITY}: {exc}") from None
        return cls(directory, name, role, fleet, cert.not_valid_after_utc, tuple(info.get("hosts", ())),
                   tuple(info.get("base_hosts", ())))


def default_keys_dir() -> Path:
    """Where the CLIs look for their key folder without ``--keys``: ``$TRISCAN_KEYS``, else
    ``$XDG_CONFIG_HOME/triscan/keys`` (``~/.config/triscan/keys``)."""
    env = os.environ.get("TRISCAN_KEYS")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "triscan" / "keys"


class RosterWatch:
    """A base station's roster, re-read when its file changes (checked at most every ``period_s``).

    The fusion service asks :meth:`admits` for every message: a robot revoked while the service
    runs is refused from the next check on, before any restart rebuilds the router's rules.
    A roster file that turns unreadable keeps the last good roster (and says so once).
    """

    def __init__(self, path: Path, period_s: float = 1.0) -> None:
        self.path = Path(path)
        self.period_s = period_s
        self._clock = time.monotonic
        self._lock = threading.Lock()
        self._roster = Roster.load(self.path)
        self._robots = frozenset(self._roster.robots)
        self._mtime = self._stat()
        self._checked = self._clock()
        self._bad = False

    def _stat(self) -> int | None:
        try:
            return self.path.stat().st_mtime_ns
        except OSError:
            return None

    @property
    def roster(self) -> Roster:
        self._refresh()
        return self._roster

    def _refresh(self) -> None:
        now = self._clock()
        with self._lock:
            if now - self._checked < self.period_s:
                return
            self._checked = now
            mtime = self._stat()
            if mtime == self._mtime:
                return
            self._mtime = mtime
            try:
                roster = Roster.load(self.path)
            except KeyFolderError as exc:
                if not self._bad:
                    log.error("%s; keeping the roster read before (%d robots)", exc, len(self._robots))
                self._bad = True
                return
            self._bad = False
            gone, new = set(self._robots) - set(roster.robots), set(roster.robots) - set(self._robots)
            self._roster, self._robots = roster, frozenset(roster.robots)
            log.warning("roster %s changed: robots off %s, new %s", self.path, sorted(gone) or "-", sorted(new) or "-")

    def admits(self, robot: str) -> bool:
        """Whether ``robot`` is on the roster now."""
        self._refresh()
        return robot in self._robots
