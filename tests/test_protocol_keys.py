"""Key expressions: builders validate names, the parser inverts them."""

from __future__ import annotations

import numpy as np
import pytest

from triscan.protocol import KeyExprError, KeyParts, keys


def test_builders() -> None:
    assert keys.profile_key("lab", "r1") == "triscan/lab/robot/r1/profile"
    assert keys.status_key("lab", "r1") == "triscan/lab/robot/r1/status"
    assert keys.sweep_key("lab", "r-2.b") == "triscan/lab/robot/r-2.b/sweep"
    assert keys.alive_key("lab", "r1") == "triscan/lab/robot/r1/alive"
    assert keys.cmd_key("lab", "r1") == "triscan/lab/robot/r1/cmd/**"
    assert keys.cmd_key("lab", "r1", "sweep", "start") == "triscan/lab/robot/r1/cmd/sweep/start"
    assert keys.fusion_key("lab", "obstacles") == "triscan/lab/fusion/obstacles"
    assert keys.fusion_key("lab", "cloud") == "triscan/lab/fusion/cloud"
    assert keys.all_robots_key("lab", "profile") == "triscan/lab/robot/*/profile"
    assert keys.all_robots_key("lab") == "triscan/lab/robot/**"


@pytest.mark.parametrize(
    "bad", ["", "r*", "**", "a/b", "$x", "r?", "r#1", "r 1", " r", "@r", "-r", ".r", "é", "r\n",
            "x" * 65, None, 3],
)  # fmt: skip
def test_names_with_wildcards_separators_or_spaces_are_refused(bad: object) -> None:
    with pytest.raises(KeyExprError):
        keys.profile_key("lab", bad)
    with pytest.raises(KeyExprError):
        keys.fusion_key(bad, "status")
    assert not keys.is_valid_name(bad)


def test_unknown_topics_are_refused() -> None:
    with pytest.raises(KeyExprError, match="topic"):
        keys.robot_key("lab", "r1", "cloud")
    with pytest.raises(KeyExprError, match="topic"):
        keys.fusion_key("lab", "profile")
    with pytest.raises(KeyExprError, match="cmd path"):
        keys.cmd_key("lab", "r1", "*")


@pytest.mark.parametrize(
    ("key", "parts"),
    [
        ("triscan/lab/robot/r1/profile", KeyParts("lab", "robot", "profile", "r1")),
        ("triscan/f-2/robot/R_9/alive", KeyParts("f-2", "robot", "alive", "R_9")),
        ("triscan/lab/robot/r1/cmd/sweep/start",
         KeyParts("lab", "robot", "cmd", "r1", ("sweep", "start"))),
        ("triscan/lab/fusion/obstacles", KeyParts("lab", "fusion", "obstacles")),
        # a site's regions (docs/sites.md): after the per-robot prefix, and after a regional service's topic
        ("triscan/lab/robot/r1/profile/east/west", KeyParts("lab", "robot", "profile", "r1", regions=("east", "west"))),
        ("triscan/lab/robot/r1/sweep/a", KeyParts("lab", "robot", "sweep", "r1", regions=("a",))),
        ("triscan/lab/fusion/export/east", KeyParts("lab", "fusion", "export", regions=("east",))),
        ("triscan/lab/fusion/ack/r1/east", KeyParts("lab", "fusion", "ack", "r1", regions=("east",))),
    ],
)  # fmt: skip
def test_parse(key: str, parts: KeyParts) -> None:
    assert keys.parse_key(key) == parts


@pytest.mark.parametrize(
    "key",
    ["", "triscan", "other/lab/robot/r1/profile", "triscan/lab/robot/r1", "triscan/lab/robot/*/profile",
     "triscan/lab/robot/r1/profile/b/a", "triscan/lab/robot/r1/profile/a/a", "triscan/lab/robot/r1/profile/x/*",
     "triscan/lab/robot/r1/status/x", "triscan/lab/robot/r1/cmd", "triscan/lab/fusion/profile",
     "triscan/lab/fusion/status/x/y", "triscan/lab/fusion/alive/x", "triscan/lab/fusion/ack/r1/a/b",
     "triscan/l*b/fusion/status", "triscan/lab/robots/r1/profile"],
)  # fmt: skip
def test_parse_refuses(key: str) -> None:
    with pytest.raises(KeyExprError):
        keys.parse_key(key)


def test_builders_and_parser_agree() -> None:
    for topic in keys.ROBOT_TOPICS:
        parts = keys.parse_key(keys.robot_key("lab", "r7", topic))
        assert (parts.fleet, parts.robot, parts.topic) == ("lab", "r7", topic)
    for topic in keys.FUSION_TOPICS:
        assert keys.parse_key(keys.fusion_key("lab", topic)).topic == topic


def test_seqs_round_trip_as_ranges() -> None:
    assert keys.format_seqs([7, 1, 2, 3, 3, 9, 10]) == "1-3,7,9-10"
    assert keys.parse_seqs("1-3,7,9-10") == [1, 2, 3, 7, 9, 10]
    assert keys.parse_seqs(" 4 ") == [4]
    seqs = sorted({int(x) for x in np.random.default_rng(2).integers(0, 500, 120)})
    assert keys.parse_seqs(keys.format_seqs(seqs)) == seqs


@pytest.mark.parametrize(("text", "match"), [("", "at least one"), ("5-3", "first <= last"),
                                             ("-2", "numbers or ranges"), ("a-b", "numbers or ranges"),
                                             ("0-100000", "at most")])
def test_bad_seqs_are_named(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        keys.parse_seqs(text)
