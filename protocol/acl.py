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
    subscriptions on ``robot/*/profile|sweep|status`` and the regional ones under
    ``robot/*/profile/**`` and ``robot/*/sweep/**`` (so its publishers' matching status turns true);
    subscribe to and receive its own acknowledgements, ``fusion/ack/<id>`` and a regional
    service's ``fusion/ack/<id>/<region>``, and see the service's liveliness token ``fusion/alive``.
base ``<name>`` (a fusion service's identity when it is a *client*: ``triscan-fusion export``, and the
    identity of each router of a mesh as the other routers see it, ``docs/sites.md``)
    read every robot (subscribe, liveliness), query their ``cmd/**``; publish, declare
    queryables, reply and query under ``triscan/<fleet>/fusion/**``; forward the robots'
    Profiles, SweepDones and statuses between routers (put under ``robot/*/profile/**``,
    ``robot/*/sweep/**``, ``robot/*/status``) and declare the robots' liveliness tokens and command
    queryables it routes (``robot/**``).
viewer ``<name>``
    subscribe to and query ``fusion/obstacles``, ``fusion/status``, ``fusion/cloud``, ``fusion/points``
    (the fused cloud as ROS 2 PointCloud2, for a zenoh-bridge-ros2dds) and ``fusion/explore`` (what
    the explorer did); nothing else
    (``fusion/export`` writes files on the base station: an operator's).
operator ``<name>``
    a viewer's rights, ``fusion/export`` (a site's regional ``fusion/export/<region>`` too: one query
    on ``fusion/export/**`` gathers every region), and query any robot's ``cmd/**``.

A viewer also reads a regional service's ``fusion/<topic>/<region>`` of the topics above.
"""

from __future__ import annotations

from typing import Any, Final

from triscan.protocol.keys import ROOT, check_name
from triscan.protocol.pki import Roster

#: the message types of Zenoh 1.x access control (``DEFAULT_CONFIG.json5``)
MESSAGES: Final = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                   "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
FLOWS: Final = ("ingress", "egress")
VIEWER_TOPICS: Final = ("obstacles", "status", "cloud", "points", "explore")


def _rule(rid: str, flow: str, messages: tuple[str, ...], key_exprs: list[str]) -> dict[str, Any]:
    assert flow in FLOWS and all(m in MESSAGES for m in messages)
    return {"id": rid, "flows": [flow], "messages": list(messages), "permission": "allow", "key_exprs": key_exprs}


def identity_rules(fleet: str, name: str, role: str) -> list[dict[str, Any]]:
    """The allow rules of one identity (ids ``<role>-<name>-<n>``), see the module docstring."""
    f = f"{ROOT}/{check_name(fleet, 'fleet')}"
    own = f"{f}/robot/{check_name(name, 'identity name')}"
    fusion = f"{f}/fusion"
    # a regional service's topics carry its region after the fleet's: fusion/<topic>/<region>
    readable = [k for t in VIEWER_TOPICS for k in (f"{fusion}/{t}", f"{fusion}/{t}/**")]
    specs: list[tuple[str, tuple[str, ...], list[str]]]
    if role == "robot":
        ack = f"{fusion}/ack/{name}"
        specs = [
            ("ingress", ("put", "liveliness_token", "declare_queryable", "reply"), [f"{own}/**"]),
            ("egress", ("query",), [f"{own}/cmd/**"]),
            # the service's acknowledgements of its data (a regional service's: ack/<id>/<region>)
            ("ingress", ("declare_subscriber",), [f"{ack}/**"]),
            ("egress", ("put",), [f"{ack}/**"]),
            ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), [f"{fusion}/alive"]),
            ("egress", ("liveliness_token",), [f"{fusion}/alive"]),
            ("egress", ("declare_subscriber",),
             [f"{own}/**", f"{f}/robot/*/profile/**", f"{f}/robot/*/sweep/**", f"{f}/robot/*/status"]),
        ]
    elif role == "base":
        # the same rules both ways: a base identity is another router of the mesh (docs/sites.md)
        # as well as a service's client (triscan-fusion export); each router forwards what its robots
        # send to the services of the others, and their tokens, command queryables and replies
        robot_data = [f"{f}/robot/*/profile/**", f"{f}/robot/*/sweep/**", f"{f}/robot/*/status"]
        both = [
            (("put",), [*robot_data, f"{fusion}/**"]),
            (("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "liveliness_token"),
             [f"{f}/robot/**", f"{fusion}/**"]),
            (("query", "reply", "declare_queryable"), [f"{f}/robot/*/cmd/**", f"{fusion}/**"]),
        ]
        specs = [(flow, msgs, kes) for msgs, kes in both for flow in FLOWS]
        specs.append(("egress", ("put",), [f"{f}/robot/**"]))
    elif role in ("viewer", "operator"):
        queryable = [*readable, f"{fusion}/export", f"{fusion}/export/**"] if role == "operator" else readable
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
