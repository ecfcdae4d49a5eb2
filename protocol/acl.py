"""Zenoh access control for a fleet, generated from its roster: one subject and policy per identity.

Zenoh 1.x matches a subject by the common name of the certificate a link authenticated with
(``cert_common_names``), and a rule's key expressions cannot name that CN, so every robot gets
a subject and rules of its own. The router checks every message that crosses one of its links
(``ingress`` from the remote side, ``egress`` towards it) against the rules of the link's
subject; a message is allowed when a rule's key expression *includes* its key expression, and
everything else is dropped without an error (``default_permission: "deny"``). The router's own
session (the fusion service) is not behind a link and is not filtered.

What each role may do (``docs/security.md`` has the threat model):

robot ``<id>``
    put, declare its liveliness token and its queryables, and reply, only under
    ``triscan/<fleet>/robot/<id>/**``; receive queries on its own ``cmd/**``; see the service's
    subscriptions on ``robot/*/profile|sweep|status`` (so its publishers' matching status turns true);
    subscribe to and receive its own acknowledgements, ``fusion/ack/<id>``, and see the service's
    liveliness token ``fusion/alive``.
base ``<name>`` (a fusion service's identity when it is a *client*: ``triscan-fusion export``, a mesh)
    read every robot (subscribe, liveliness), query their ``cmd/**``; publish, declare
    queryables, reply and query under ``triscan/<fleet>/fusion/**``.
viewer ``<name>``
    subscribe to and query ``fusion/obstacles``, ``fusion/status``, ``fusion/cloud`` and ``fusion/points``
    (the fused cloud as ROS 2 PointCloud2, for a zenoh-bridge-ros2dds); nothing else
    (``fusion/export`` writes files on the base station: an operator's).
operator ``<name>``
    a viewer's rights, ``fusion/export``, and query any robot's ``cmd/**``.
"""

from __future__ import annotations

from typing import Any, Final

from triscan.protocol.keys import ROOT, check_name
from triscan.protocol.pki import Roster

#: the message types of Zenoh 1.x access control (``DEFAULT_CONFIG.json5``)
MESSAGES: Final = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                   "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
FLOWS: Final = ("ingress", "egress")
VIEWER_TOPICS: Final = ("obstacles", "status", "cloud", "points")


def _rule(rid: str, flow: str, messages: tuple[str, ...], key_exprs: list[str]) -> dict[str, Any]:
    assert flow in FLOWS and all(m in MESSAGES for m in messages)
    return {"id": rid, "flows": [flow], "messages": list(messages), "permission": "allow", "key_exprs": key_exprs}


def identity_rules(fleet: str, name: str, role: str) -> list[dict[str, Any]]:
    """The allow rules of one identity (ids ``<role>-<name>-<n>``), see the module docstring."""
    f = f"{ROOT}/{check_name(fleet, 'fleet')}"
    own = f"{f}/robot/{check_name(name, 'identity name')}"
    fusion = f"{f}/fusion"
    readable = [f"{fusion}/{t}" for t in VIEWER_TOPICS]
    specs: list[tuple[str, tuple[str, ...], list[str]]]
    if role == "robot":
        ack = f"{fusion}/ack/{name}"
        specs = [
            ("ingress", ("put", "liveliness_token", "declare_queryable", "reply"), [f"{own}/**"]),
            ("egress", ("query",), [f"{own}/cmd/**"]),
            ("ingress", ("declare_subscriber",), [ack]),  # the service's acknowledgements of its data
            ("egress", ("put",), [ack]),
            ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), [f"{fusion}/alive"]),
            ("egress", ("liveliness_token",), [f"{fusion}/alive"]),
            ("egress", ("declare_subscriber",),
             [f"{own}/**", f"{f}/robot/*/profile", f"{f}/robot/*/sweep", f"{f}/robot/*/status"]),
        ]
    elif role == "base":
        specs = [
            ("ingress", ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"),
             [f"{f}/robot/**", f"{fusion}/**"]),
            ("egress", ("put", "liveliness_token"), [f"{f}/robot/**", f"{fusion}/**"]),
            ("ingress", ("query",), [f"{f}/robot/*/cmd/**", f"{fusion}/**"]),
            ("egress", ("reply",), [f"{f}/robot/*/cmd/**", f"{fusion}/**"]),
            ("ingress", ("put", "declare_queryable", "reply"), [f"{fusion}/**"]),
            ("egress", ("query", "declare_subscriber", "declare_queryable"), [f"{fusion}/**"]),
        ]
    elif role in ("viewer", "operator"):
        queryable = [*readable, f"{fusion}/export"] if role == "operator" else readable
        specs = [
            ("ingress", ("declare_subscriber",), readable),
            ("egress", ("put",), readable),
            ("ingress", ("query",), queryable),
            ("egress", ("reply", "declare_queryable"), queryable),
        ]
        if role == "operator":
            specs += [("ingress", ("query",), [f"{f}/robot/*/cmd/**"]),
                      ("egress", ("reply",), [f"{f}/robot/*/cmd/**"]),
                      ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), [f"{f}/robot/*/alive"]),
                      ("egress", ("liveliness_token",), [f"{f}/robot/*/alive"])]
    else:
        raise ValueError(f"role: expected robot, base, viewer or operator, got {role!r}")
    return [_rule(f"{role}-{name}-{i}", flow, msgs, kes) for i, (flow, msgs, kes) in enumerate(specs)]


def access_control(roster: Roster) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for ``roster``: deny by default, allow per identity.

    Parameters
    ----------
    roster : Roster
        The identities to admit; anyone else (a revoked robot, another CA's certificate that
        somehow authenticated, an invented id) matches no subject and is denied everything.

    Returns
    -------
    dict
        ``{"enabled": true, "default_permission": "deny", "rules": [...], "subjects": [...],
        "policies": [...]}``, ready for ``config.insert_json5("access_control", json.dumps(...))``.
        Every subject lists exactly one common name (an empty list would be a wildcard).
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, names in (("robot", roster.robots), ("base", roster.bases), ("viewer", roster.viewers),
                        ("operator", roster.operators)):
        for name in names:
            mine = identity_rules(roster.fleet, name, role)
            rules += mine
            sid = f"{role}-{name}"
            subjects.append({"id": sid, "cert_common_names": [name]})
            policies.append({"id": f"policy-{sid}", "rules": [r["id"] for r in mine], "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
