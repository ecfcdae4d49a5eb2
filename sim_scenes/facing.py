"""Two robots facing each other: robot A's ON/OFF pairs while robot B's laser lights the scene.

The scenario of other robots' lines (issue 14): all lasers are 650 nm, so when B stands in front of
A and faces it, B's line falls on the floor and the objects A looks at. :func:`facing_scene`
generates the scene (floor, a few seeded boxes between and beside the robots, A at the origin, B
``distance_m`` in front of A's scanner, facing it); :func:`facing_pairs` renders A's sweep of
ON/OFF pairs on the agent's timing while B's laser toggles on its own clock
(:class:`~triscan.sim_scenes.other_lasers.Blink`), with its own joint angle. Each pair keeps A's
truth (``truth``: A's line) and where B's line fell (``truth.others`` in the ON frame,
``others_off`` in the OFF frame); :meth:`FacingPairs.false_line_points` says which of an
extractor's points lie on B's line and not on A's.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from triscan.agent.kinematics import RobotBody
from triscan.sim_scenes.other_lasers import Blink, RobotLaser
from triscan.sim_scenes.render import FRAME_PERIOD_S, FramePair, Renderer, Truth
from triscan.sim_scenes.scene import AMBIENT_LEVELS, ObjectSpec, RobotSpec, Scene
from triscan.sim_scenes.world import World

log = logging.getLogger(__name__)

#: the robots of a facing scene: A (whose camera is rendered) and B (whose laser lights it)
ROBOT_A, ROBOT_B = "r1", "r2"
#: the agent's pair timing in frames: the ON frame, then the OFF frame this many frames later
#: (the agent flushes one frame after each laser switch), and a pair every so many frames
OFF_AFTER_FRAMES, PAIR_FRAMES = 2, 4
#: A's joint angles of the default sweep, degrees (its line on the floor 103-217 mm from its face; at the
#: default 450 mm B's line, joint -12°, lies 260 mm from A's face)
DEFAULT_A_JOINTS_DEG = (-24.0, -22.0, -20.0, -18.0, -16.0, -14.0, -12.0, -10.0)


def facing_scene(seed: int = 0, *, distance_m: float = 0.45, yaw_offset_deg: float = 0.0,
                 lateral_m: float = 0.0, scanner: str = "rear", objects: int = 3,
                 ambient: str | float = "office", body: RobotBody = RobotBody()) -> Scene:
    """A scene with robot A (``r1``) at the origin, yaw 0, and B (``r2``) facing its scanner.

    Parameters
    ----------
    seed : int
        Draws the objects (same seed, same scene).
    distance_m : float
        Face to face: from A's scanner face to B's, along A's camera axis, metres (0.15 … 1.5).
    yaw_offset_deg : float
        B turned by this much about its base_link from facing A exactly, degrees.
    lateral_m : float
        B moved sideways (map y) by this much, metres.
    scanner : "rear" or "front"
        The scanner both robots carry and face each other with (rear: A looks along −x).
    objects : int
        Boxes drawn between and beside the robots (20–80 mm high, 30–80 mm wide, reflectivity
        0.2–0.9), clear of both robots' cubes by 40 mm and of each other.
    ambient : str or float
        The scene's ambient light (``"office"``, ``"dark"``, ``"sunlight"`` or a grey level).
    """
    if scanner not in ("rear", "front"):
        raise ValueError(f"scanner: expected 'rear' or 'front', got {scanner!r}")
    if not 0.15 <= distance_m <= 1.5:
        raise ValueError(f"distance_m: expected 0.15 .. 1.5 m, got {distance_m}")
    if not 0 <= objects <= 12:
        raise ValueError(f"objects: expected 0 .. 12, got {objects}")
    half = body.cube_m / 2
    view = -1.0 if scanner == "rear" else 1.0  # A's camera looks along map x times this
    bx = view * (half + distance_m + half)
    # B turned half round looks back along -view with the same scanner
    robots = (RobotSpec(ROBOT_A, 0.0, 0.0, 0.0, scanner, (scanner,)),
              RobotSpec(ROBOT_B, bx, lateral_m, 180.0 + yaw_offset_deg, scanner, (scanner,)))
    rng = np.random.default_rng([seed, 14])
    placed: list[tuple[float, float, float]] = [(0.0, 0.0, half * math.sqrt(2)), (bx, lateral_m, half * math.sqrt(2))]
    objs: list[ObjectSpec] = []
    lo, hi = sorted((view * half, bx - view * half))
    for k in range(objects):
        for _ in range(200):
            sx, sy = rng.uniform(0.03, 0.08, 2)
            x, y = rng.uniform(lo, hi), rng.uniform(-0.25, 0.25)
            r = math.hypot(sx, sy) / 2
            if all(math.hypot(x - px, y - py) > r + pr + 0.04 for px, py, pr in placed):
                break
        else:
            continue
        placed.append((x, y, r))
        objs.append(ObjectSpec("box", round(x, 4), round(y, 4), round(float(rng.uniform(0, 90)), 2),
                               (round(sx, 4), round(sy, 4), round(float(rng.uniform(0.02, 0.08)), 4)),
                               round(float(rng.uniform(0.2, 0.9)), 3), f"box{k + 1}"))
    level = AMBIENT_LEVELS[ambient] if isinstance(ambient, str) else float(ambient)
    return Scene(f"facing_{seed}", level, 0.5, robots, tuple(objs), floor_size_m=(2.0 + abs(bx), 2.0),
                 floor_center_m=(bx / 2, 0.0),
                 truth={"generator_seed": seed, "distance_mm": round(distance_m * 1e3, 3),
                        "yaw_offset_deg": yaw_offset_deg, "lateral_mm": round(lateral_m * 1e3, 3)})


@dataclass(frozen=True, eq=False)
class FacingPairs:
    """A's ON/OFF pairs with B's laser on its own clock (:func:`facing_pairs`).

    Attributes
    ----------
    scene : Scene
    pairs : tuple of FramePair
        A's pairs; ``truth`` is A's line, ``truth.others`` B's line in the ON frame (one Truth, or
        none when B was off), ``others_off`` in the OFF frame.
    a_joint_rad, b_joint_rad : ndarray, shape (P,)
        The robots' joint angles at each pair, rad.
    t_on_ns, t_off_ns : ndarray, shape (P,)
        Times of A's ON and OFF frames, ns of the shared simulated clock.
    b_on : ndarray, shape (P, 2), bool
        Whether B's laser was on during A's ON frame (column 0) and OFF frame (column 1).
    """

    scene: Scene
    pairs: tuple[FramePair, ...]
    a_joint_rad: np.ndarray
    b_joint_rad: np.ndarray
    t_on_ns: np.ndarray
    t_off_ns: np.ndarray
    b_on: np.ndarray

    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def truths(self) -> tuple[Truth, ...]:
        """A's truth of each pair."""
        return tuple(p.truth for p in self.pairs)

    def b_rows_px(self, i: int) -> np.ndarray:
        """(W,) true row of B's line in pair ``i``'s ON frame, px; NaN where it is not seen."""
        p = self.pairs[i]
        rows = np.full(p.on.shape[1], np.nan)
        for o in p.truth.others:
            rows = np.where(np.isfinite(rows), rows, o.rows_px)
        return rows

    def false_line_points(self, i: int, rows_px: np.ndarray, tol_px: float = 3.0) -> np.ndarray:
        """(W,) bool: columns where an extractor's row (``rows_px`` (W,), NaN where none) lies within
        ``tol_px`` of B's line in pair ``i``'s ON frame and farther than ``tol_px`` from A's line."""
        rows = np.asarray(rows_px, dtype=np.float64)
        a = self.pairs[i].truth.rows_px
        with np.errstate(invalid="ignore"):
            on_b = np.abs(rows - self.b_rows_px(i)) <= tol_px
            near_a = np.abs(rows - a) <= tol_px
        return on_b & ~near_a


def facing_pairs(
    scene: Scene | None = None, *, seed: int = 0, a_joints_deg: Sequence[float] = DEFAULT_A_JOINTS_DEG,
    b_joint_deg: float = -12.0, b_on_frames: float = 2.1, b_off_frames: float = 2.7, b_phase: float = 0.0,
    b_power_mw: float | None = None, t0_ns: int = 0, color: str = "grey", **scene_options: float | int | str,
) -> FacingPairs:
    """Render A's ON/OFF pairs of a sweep while B faces it with its laser toggling on its own clock.

    A takes a pair every :data:`PAIR_FRAMES` (4) frames, its ON frame at ``t0_ns + 4 k`` frames and
    its OFF frame :data:`OFF_AFTER_FRAMES` (2) frames later, as the agent does (one frame flushed
    after each switch). B's laser is on for ``b_on_frames`` frames and off for ``b_off_frames``
    (its own period: 4.8 frames by default, so over the default 8 pairs B is on in both of A's
    frames, in its OFF frame only, in neither, in its ON frame only: ``b_on`` = TT FT FT FF TF TF
    TT FT), switched on ``b_phase`` of its period after ``t0_ns``.

    Parameters
    ----------
    scene : Scene, optional
        A scene with robots ``r1`` (A) and ``r2`` (B); None: ``facing_scene(seed, **scene_options)``
        (``distance_m``, ``yaw_offset_deg``, ``lateral_m``, ``scanner``, ``objects``, ``ambient``).
    seed : int
        Seeds the scene's objects and both renderers' noise.
    a_joints_deg : sequence of float
        A's joint angle at each pair, degrees (a front scanner: ignored, 0).
    b_joint_deg : float
        B's joint angle, degrees.
    b_on_frames, b_off_frames : float
        B's on and off times, camera frames (1/30 s).
    b_phase : float
        Phase of B's switch-on, fraction 0 … 1 of its period.
    b_power_mw : float, optional
        B's laser power; None: the scene's.
    color : "grey" or "bgr"
    """
    if scene is None:
        scene = facing_scene(seed, **scene_options)  # type: ignore[arg-type]
    elif scene_options:
        raise ValueError(f"scene options {sorted(scene_options)}: only without a scene")
    if not 0.0 <= b_phase <= 1.0:
        raise ValueError(f"b_phase: expected 0 .. 1, got {b_phase}")
    world = World(scene)
    renderer = Renderer(scene, ROBOT_A, seed=seed, world=world)
    blink = Blink.frames(b_on_frames, b_off_frames, b_phase * (b_on_frames + b_off_frames), t0_ns=t0_ns)
    b = RobotLaser(scene, ROBOT_B, laser_on=blink, joint_rad=math.radians(b_joint_deg), power_mw=b_power_mw)
    rear = renderer.geometry.mount == "rear"
    frame_ns = FRAME_PERIOD_S * 1e9
    pairs, t_on, t_off, b_on, qa = [], [], [], [], []
    for k, q_deg in enumerate(a_joints_deg):
        q = math.radians(q_deg) if rear else 0.0
        ton = t0_ns + round(k * PAIR_FRAMES * frame_ns)
        toff = ton + round(OFF_AFTER_FRAMES * frame_ns)
        s_on, s_off = b.source_at(ton), b.source_at(toff)
        pairs.append(renderer.render_pair(q, color=color, others=[s for s in (s_on,) if s is not None],
                                          others_off=[s for s in (s_off,) if s is not None]))
        t_on.append(ton)
        t_off.append(toff)
        b_on.append((s_on is not None, s_off is not None))
        qa.append(q)
    log.debug("facing pairs %s: %d pairs, B on in ON/OFF frames %s", scene.name, len(pairs), b_on)
    return FacingPairs(scene, tuple(pairs), np.array(qa), np.full(len(pairs), math.radians(b_joint_deg)),
                       np.array(t_on, dtype=np.int64), np.array(t_off, dtype=np.int64), np.array(b_on, dtype=bool))
