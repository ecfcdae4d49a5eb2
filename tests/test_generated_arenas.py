"""Generated arenas fused the service's way, scored against their truth (a few fixed seeds).

Each arena of ``triscan-sim generate`` is swept by its fleet with the ideal ray-cast scanner
(``triscan.tools.fleetscan.raycast_scene``: 4 mm / 0.4° odometry errors), fused in process through
the wire, and scored as ``triscan-bench obstacles`` scores it: no decided verdict may need fewer
robots than the truth or say drive/pass wrongly, every lit object is covered, and every decided
verdict equals the truth's.
"""

from __future__ import annotations

import math

import pytest

from triscan.tools.arena_gen import generate_scene
from triscan.tools.bench_obstacles import fuse_messages, scan, score_scene, summary

# 17, 22: ramps seen at their low end (unsafe_bounds before top_seen_min_m); 32, 45: gateways that pass
# by a strip seen clear in every row though no row was seen clear from face to face; 19: a gateway
# between two rotated boxes "measured" 182 mm over the 35 mm its sides were seen facing, 159 mm at a
# corner nobody lit (unsafe_bounds before a measured width needed the passage seen clear past its rows);
# 2, 13: platforms seen on two faces, their rectangles turned along the L's hypotenuse, "at least"
# 413 and 322 mm deep, true 305 and 294; 6, 30: blocks seen from both sides by two robots, 9 mm wider
# than they are by the robots' registration (top depths on the wrong side before their lower ends
# were taken without the turn and the registration)
SEEDS = (1, 2, 3, 4, 5, 6, 13, 17, 19, 22, 30, 32, 45)


@pytest.fixture(scope="module")
def scores() -> list:
    out = []
    for seed in SEEDS:
        scene = generate_scene(seed)
        messages, observed, deciding = scan(scene, seed, "raycast")
        obstacles, grid = fuse_messages(messages)
        out.append(score_scene(seed, scene, obstacles, grid, observed, deciding))
    return out


def test_no_decided_verdict_is_a_false_safe(scores: list) -> None:
    for sc in scores:
        assert sc.false_safe == 0, (sc.seed, sc.unsafe)


def test_decided_verdicts_equal_the_truth(scores: list) -> None:
    r = summary(scores)
    assert r["decided_correct"] == 1.0
    assert r["decided"] > 0.2  # the evidence decides a part of them (the rest: docs/crossing.md)
    assert r["recall"] >= 0.75


def test_evidence_beats_hits_alone(scores: list) -> None:
    # the same arenas without ray carving: nothing is ever known free, fewer verdicts are decided
    base = []
    for seed in SEEDS:
        scene = generate_scene(seed)
        messages, observed, deciding = scan(scene, seed, "raycast")
        obstacles, grid = fuse_messages(messages, carve=False)
        base.append(score_scene(seed, scene, obstacles, grid, observed, deciding))
    assert summary(scores)["decided"] > summary(base)["decided"]


def test_measured_sizes_hold_the_truth(scores: list) -> None:
    # a verdict takes the unsafe end of a measured interval: a size measured outside its
    # uncertainty (by more than a voxel) could decide wrongly
    for sc in scores:
        assert not sc.wrong_measured, (sc.seed, sc.wrong_measured)


#: arenas run through the image pipeline too (the renderer and the agent's stripe code), where
#: the benchmark found what the ray-cast scanner does not show: line-width effects at rims
RENDERED = (1, 4, 30)


@pytest.fixture(scope="module")
def rendered() -> dict:
    out = {}
    for seed in RENDERED:
        scene = generate_scene(seed)
        messages, observed, deciding = scan(scene, seed, "render")
        obstacles, grid = fuse_messages(messages)
        out[seed] = (scene, obstacles, score_scene(seed, scene, obstacles, grid, observed, deciding))
    return out


def test_rendered_arenas_keep_measured_sizes_and_trusted_bounds_true(rendered: dict) -> None:
    # seed 4: with only a voxel past the floor hits, hole1 (58.2 mm) was bounded "at most 57.4 mm";
    # seed 30: the median of the rows measured gateway1 (137 mm) "at least 139.5 mm"
    for seed, (_, _, sc) in rendered.items():
        assert sc.false_safe == 0, (seed, sc.unsafe)
        assert not sc.wrong_measured, (seed, sc.wrong_measured)
        assert not sc.unsafe_bounds, (seed, sc.unsafe_bounds)


def test_a_trench_seen_only_at_its_far_walls_top_gets_no_measured_depth(rendered: dict) -> None:
    # seed 1: the rear cameras see only the top few mm of trench1's far wall (64.5 mm deep), over
    # an area as the sweep moves the line; those hits, 4-8 mm below the floor, once "measured" its
    # depth 7.6 ± 5 mm. Hits that shallow cannot tell a bottom from a rim.
    scene, obstacles, _ = rendered[1]
    (t,) = [o for o in scene.objects if o.name == "trench1"]
    trench = [o for o in obstacles if o.kind in ("hole", "trench") and math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) < 0.2]
    assert trench, "trench1 is lit and must be covered"
    for o in trench:
        depth = o.to_json()["dimensions"]["depth"]
        assert depth["known"] != "measured" or depth["value_mm"] + depth["uncertainty_mm"] >= 59.5, depth


def test_the_end_of_each_interval_a_verdict_takes_holds_the_truth(scores: list) -> None:
    # a gap's width at most, a gateway's at least, a height at most, a top depth at least: a bound on the wrong side of
    # the truth can decide fewer robots than the truth needs, decided here or not
    for sc in scores:
        assert not sc.unsafe_bounds, (sc.seed, sc.unsafe_bounds)


@pytest.mark.parametrize("seed", [32, 45])
def test_a_gateway_passes_by_a_strip_seen_clear_in_every_row(seed: int) -> None:
    # no row of the gap was seen clear from face to face, but a strip wider than a robot's pass
    # width was, in every row: the free width is at least that strip, and the truth agrees
    from triscan.fusion.crossing import pass_gateway
    from triscan.tools.truth import expected_obstacles

    scene = generate_scene(seed)
    messages, _, _ = scan(scene, seed, "raycast")
    obstacles, _ = fuse_messages(messages)
    by_strip = [o for o in obstacles if o.kind == "gateway" and o.verdict == "pass"
                and o.to_json()["dimensions"]["width"]["known"] != "measured"]
    assert by_strip
    truths = [t for t in expected_obstacles(scene) if t.kind == "gateway"]
    for o in by_strip:
        t = min(truths, key=lambda t: math.hypot(t.x_m - o.x_m, t.y_m - o.y_m))
        lo, hi = o.to_json()["bounds_mm"]["width"]
        assert lo <= 1e3 * t.width_m <= hi + 0.05
        assert pass_gateway(lo / 1e3).feasible and t.verdict == "pass"
