"""A frame pair's order and exposures (:mod:`triscan.agent.capture`): the schedule on its own,
then on the simulated camera at every latency it models — the kept frames always come with the
pair's exposure, the flushed frames of a long exposure cost one frame period, and what the camera
renders for the kept frames does not change."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from triscan.agent.camera import NOMINAL_EXPOSURE_US, Exposure
from triscan.agent.capture import capture_pair, exposure_writes, flush_exposure, pair_kinds
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import load_scene

N = NOMINAL_EXPOSURE_US


class _World:
    """The laser the capture switches; the joint still."""

    def __init__(self) -> None:
        self.on = False

    def laser_on(self, scanner: str, t_ns: int) -> bool:
        del scanner, t_ns
        return self.on

    def joint_rad(self, t_ns: int) -> float:
        del t_ns
        return 0.0

    def laser(self, on: bool) -> None:
        self.on = on


def _camera(latency: int = 1, seed: int = 3) -> tuple[SimCamera, _World]:
    world = _World()
    return SimCamera(Renderer(load_scene("paper_table1"), "r1", seed=seed), world,
                     exposure_latency_frames=latency), world


def test_the_schedule_asks_each_frame_latency_frames_ahead() -> None:
    long, short = Exposure(3 * N), flush_exposure(Exposure(3 * N))
    assert short == Exposure(N)
    kinds = pair_kinds(1)
    assert kinds == ["laser_on", "flush", "on", "laser_off", "flush", "off"]
    # latency 1, the pair's exposure asked already: short before ON (for the flush after it), long
    # before that flush (for OFF), short before OFF (for the next pair's first flush)
    assert exposure_writes(kinds, 1, long, short, long) == [None, short, long, short]
    assert exposure_writes(kinds, 1, long, long, long) == [None, None, None, None]  # no short flush: nothing
    # latency 2 (the pair waits a frame more): before frame i, frame i + 2's exposure
    kinds2 = pair_kinds(1, wait_frames=1)
    assert exposure_writes(kinds2, 2, long, short, long) == [None, short, long, short, None]
    assert pair_kinds(1, 1, off_before=True, laser_on=True) == [
        "laser_off", "flush", "flush", "off0", "laser_on", "flush", "on", "laser_off", "flush", "off"]


@pytest.mark.parametrize("latency, flush_frames, off_before", list(itertools.product((0, 1, 2, 3), (0, 1, 2),
                                                                                    (False, True))))
def test_kept_frames_always_have_the_pairs_exposure(latency: int, flush_frames: int, off_before: bool) -> None:
    """A sequence of pairs whose exposure changes (short, long, long, short, 4 periods at gain 2 ...),
    short flushed frames against flushed frames at the pair's exposure: the same kept frames, never
    more time."""
    sequence = [Exposure(N), Exposure(3 * N), Exposure(3 * N), Exposure(N / 2), Exposure(4 * N, 2.0),
                Exposure(2 * N), Exposure(2 * N), Exposure(N)]
    runs = []
    for short in (True, False):
        cam, world = _camera(latency)
        images = []
        for e in sequence:
            before = cam.frames_elapsed
            pair = capture_pair(cam, world.laser, flush_frames=flush_frames, exposure=e, off_before=off_before,
                                laser_on=world.on, short_flush=short)
            assert pair.on.exposure == pair.off.exposure == e
            assert pair.off_before is None if not off_before else pair.off_before.exposure == e
            assert pair.frames == cam.frames_elapsed - before
            periods = -(-e.exposure_us // N)
            assert pair.short_flush == (short and max(flush_frames, latency) + flush_frames
                                        < 2 * flush_frames * periods)
            assert not world.on  # the laser is left off
            images += [pair.on.image, pair.off.image]
        runs.append((cam.frame_periods, images))
    (short_periods, short_images), (long_periods, long_images) = runs
    assert short_periods <= long_periods
    assert all(np.array_equal(a, b) for a, b in zip(short_images, long_images, strict=True))


def test_flushed_frames_of_a_long_exposure_cost_one_period_and_change_no_kept_frame() -> None:
    def run(short: bool) -> tuple[int, list[np.ndarray]]:
        cam, world = _camera(1)
        images = []
        for _ in range(5):
            pair = capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(3 * N), short_flush=short)
            images += [pair.on.image, pair.off.image]
        return cam.frame_periods, images

    short_periods, short_images = run(True)
    long_periods, long_images = run(False)
    # the first pair's flush runs at the start exposure (one period), then every pair: 3 + 1 + 3 + 1
    assert short_periods == 1 + 3 + 1 + 3 + 4 * 8
    assert long_periods == 1 + 3 + 3 + 3 + 4 * 12
    assert all(np.array_equal(a, b) for a, b in zip(short_images, long_images, strict=True))


def test_a_pair_at_or_under_one_period_asks_nothing_more() -> None:
    """Short pairs keep their exposure in the flushed frames: no register writes, no waits."""
    cam, world = _camera(2)
    capture_pair(cam, world.laser, exposure=Exposure(N / 2))
    asked = len(cam._pending)
    pair = capture_pair(cam, world.laser, exposure=Exposure(N / 2))
    assert pair.wait_frames == 0 and not pair.short_flush and len(cam._pending) <= asked
    assert pair.frames == 4


def test_a_change_waits_out_a_latency_longer_than_the_flush() -> None:
    cam, world = _camera(3)
    pair = capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(3 * N))
    assert pair.wait_frames == 2 and pair.on.exposure == Exposure(3 * N) and pair.short_flush
    again = capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(3 * N))
    # the flushed frames were asked short, so the pair's exposure is asked again: it waits again
    # (3 one-period frames, 1 more: 4 periods against 6 at 3 periods each)
    assert again.wait_frames == 2 and again.on.exposure == again.off.exposure == Exposure(3 * N)
    periods = cam.frame_periods
    capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(3 * N))
    assert cam.frame_periods - periods == 3 + 3 + 1 + 3
    # at 2 periods short frames would cost as much as they save (3 + 1 against 2 + 2): not taken
    two = capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(2 * N))
    assert not two.short_flush and two.on.exposure == two.off.exposure == Exposure(2 * N)
    plain = capture_pair(cam, world.laser, flush_frames=1, exposure=Exposure(2 * N), short_flush=False)
    assert plain.on.exposure == Exposure(2 * N) and plain.wait_frames == 0


def test_without_exposure_control_the_camera_is_left_as_it_is() -> None:
    cam, world = _camera(1)
    pair = capture_pair(cam, world.laser, flush_frames=2)
    assert pair.exposure is None and pair.frames == 6 and not cam._pending
    assert pair.on.exposure == pair.off.exposure == Exposure(N)
    assert float(np.mean(pair.on.image)) > float(np.mean(pair.off.image))  # the laser was on for ON only
