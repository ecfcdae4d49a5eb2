"""Exposure control: the chooser on arrays, the simulated camera honouring exposure frame by
frame, the agent's Profiles stamped with it, and the floor found farther with it on."""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent.camera import NOMINAL_EXPOSURE_US, Exposure
from triscan.agent.exposure import (
    ExposureController,
    ExposureSettings,
    PairLevels,
    pair_levels,
    split_signal,
    whole_periods,
)
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import load_scene

N = NOMINAL_EXPOSURE_US


def _pair(rng: np.random.Generator, ambient: float, line: float, width: int = 640) -> tuple[np.ndarray, ...]:
    """A synthetic pair: flat ambient with noise, a horizontal line of ``line`` DN at row 240."""
    off = np.clip(rng.normal(ambient, 1.0, (480, width)), 0, 255).astype(np.uint8)
    on = off.astype(np.float64)
    on[238:243] += line * np.exp(-0.5 * ((np.arange(238, 243) - 240) / 1.0) ** 2)[:, None]
    return np.clip(on, 0, 255).astype(np.uint8), off


def test_pair_levels_reads_ambient_line_and_faint_part() -> None:
    rng = np.random.default_rng(1)
    on, off = _pair(rng, 40.0, 100.0)
    centers = np.full(640, 240.0)
    centers[:100] = np.nan
    peak = np.linspace(20.0, 120.0, 640)
    lv = pair_levels(on, off, centers, peak, threshold_dn=8.0)
    assert 40 <= lv.ambient_dn <= 44 and 130 <= lv.line_on_dn <= 150 and lv.found == 540
    assert lv.line_faint_dn == pytest.approx(np.percentile(peak[100:], 10))
    none = pair_levels(on, off, np.full(640, np.nan), peak, 8.0)
    assert none.found == 0 and math.isnan(none.line_on_dn) and math.isnan(none.line_faint_dn)
    with pytest.raises(ValueError, match=r"expected shape \(640,\)"):
        pair_levels(on, off, centers[:10], peak, 8.0)
    with pytest.raises(ValueError, match="expected the shape of on"):
        pair_levels(on, off[:10], centers, peak, 8.0)


def test_split_signal_uses_time_then_gain_then_longer_time() -> None:
    cfg = ExposureSettings()
    assert split_signal(N / 4, cfg) == Exposure(N / 4, 1.0)
    assert split_signal(1.5 * N, cfg) == Exposure(N, 1.5)
    e = split_signal(3 * N, cfg)
    assert e.gain == 2.0 and e.exposure_us == pytest.approx(1.5 * N)
    assert split_signal(100 * N, cfg) == Exposure(cfg.max_us, 2.0)
    assert split_signal(1.0, cfg).exposure_us == cfg.min_us


def test_an_exposure_past_the_frame_period_fills_the_whole_periods_its_frame_takes() -> None:
    cfg = ExposureSettings()  # period_slack 0.15
    big = 1e9
    assert whole_periods(Exposure(0.8 * N, 1.0), big, cfg) == Exposure(0.8 * N, 1.0)  # within one frame
    assert whole_periods(Exposure(1.05 * N, 2.0), big, cfg) == Exposure(N, 2.0)  # a sliver past: cut
    assert whole_periods(Exposure(2.1 * N, 2.0), big, cfg) == Exposure(2 * N, 2.0)
    assert whole_periods(Exposure(1.6 * N, 2.0), big, cfg) == Exposure(2 * N, 2.0)  # paid for anyway: filled
    assert whole_periods(Exposure(3.5 * N, 2.0), big, cfg) == Exposure(cfg.max_us, 2.0)  # 4 N
    capped = whole_periods(Exposure(1.6 * N, 2.0), 2 * 1.8 * N, cfg)  # the ambient allows 1.8 N at gain 2
    assert capped.exposure_us == pytest.approx(1.8 * N) and capped.gain == 2.0
    kept = ExposureSettings(period_slack=0.0)
    assert whole_periods(Exposure(1.05 * N, 2.0), big, kept) == Exposure(1.05 * N, 2.0)


def test_a_line_that_shrinks_at_the_cap_is_given_up_at_once() -> None:
    cfg = ExposureSettings()
    ctl = ExposureController(cfg, Exposure(cfg.max_us, cfg.max_gain))
    ctl.update(_levels(30.0, 60.0, 14.0, found=620))  # at the cap, the line whole
    assert not ctl.out_of_reach
    ctl.current = Exposure(cfg.max_us, cfg.max_gain)
    # the next step farther: a fifth of it left, its faint part just over the threshold
    assert ctl.update(_levels(30.0, 45.0, 9.0, found=120)) == Exposure(N) and ctl.out_of_reach
    ctl.reset(Exposure(cfg.max_us, cfg.max_gain))
    ctl.update(_levels(30.0, 60.0, 14.0, found=620))
    ctl.current = Exposure(0.5 * cfg.max_us, cfg.max_gain)  # below the cap: a shrinking line is still followed
    assert ctl.update(_levels(30.0, 45.0, 9.0, found=120)).relative > 1 and not ctl.out_of_reach
    # repeated shots of a far wall at the cap vary 90-250 columns: that is no fading line
    ctl.reset(Exposure(cfg.max_us, cfg.max_gain))
    for found in (233, 90, 247, 101):
        ctl.current = Exposure(cfg.max_us, cfg.max_gain)
        ctl.update(_levels(30.0, 60.0, 14.0, found=found))
        assert not ctl.out_of_reach


def _levels(ambient: float, line_on: float, faint: float, found: int = 600) -> PairLevels:
    return PairLevels(ambient, line_on, faint, 8.0, found)


def test_a_bright_line_shortens_and_a_faint_one_lengthens_the_exposure() -> None:
    cfg = ExposureSettings()
    ctl = ExposureController(cfg, Exposure(N))
    short = ctl.update(_levels(30.0, 255.0, 150.0))  # saturated line: down at once
    assert short.exposure_us < 0.95 * N and short.gain == 1.0
    ctl.reset(Exposure(N))
    steps = [ctl.update(_levels(30.0, 45.0, 4.0)) for _ in range(3)]  # faint: up, at most 2x per pair
    assert [e.relative for e in steps] == pytest.approx([2.0, 4.0, 8.0])
    assert steps[0] == Exposure(N, 2.0) and steps[-1] == Exposure(4 * N, 2.0)  # gain first, then time
    # still as faint at the cap (the levels do not grow): out of reach, back to a full frame
    assert ctl.update(_levels(30.0, 45.0, 4.0)) == Exposure(N) and ctl.out_of_reach


def test_ambient_stays_below_saturation() -> None:
    ctl = ExposureController(ExposureSettings(), Exposure(N))
    e = ctl.update(_levels(150.0, 160.0, 9.0))  # sunlight: the OFF frame at 150 DN
    assert e.relative * (150.0 - 2.0) + 2.0 <= 200.0 + 1e-6


def test_no_line_probes_then_falls_back_and_out_of_reach_is_given_up() -> None:
    cfg = ExposureSettings(probe_pairs=2)
    ctl = ExposureController(cfg, Exposure(N))
    nothing = _levels(30.0, math.nan, math.nan, 0)
    a, b, c = ctl.update(nothing), ctl.update(nothing), ctl.update(nothing)
    assert a.relative == pytest.approx(2.0) and b.relative == pytest.approx(4.0) and c == Exposure(N)
    ctl.reset(Exposure(cfg.max_us, cfg.max_gain))
    assert ctl.update(_levels(30.0, 40.0, 1.0)) == Exposure(N)  # barely there at the cap: given up
    assert ctl.out_of_reach and ctl.update(nothing) == Exposure(N)  # no probing while out of reach


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="max_gain"):
        ExposureSettings(max_gain=0.5)
    with pytest.raises(ValueError, match="min_us"):
        ExposureSettings(min_us=1e6, max_us=1e5)
    with pytest.raises(ValueError, match="exposure_us"):
        Exposure(0.0)


class _World:
    def __init__(self) -> None:
        self.on = True

    def laser_on(self, scanner: str, t_ns: int) -> bool:
        return self.on

    def joint_rad(self, t_ns: int) -> float:
        return 0.0


def test_the_sim_camera_applies_a_new_exposure_one_frame_late_and_stretches_long_frames() -> None:
    r = Renderer(load_scene("paper_table1"), "r1", seed=3)
    cam = SimCamera(r, _World())
    f0 = cam.grab()
    assert f0.exposure == Exposure(N) and cam.exposure_latency_frames == 1
    got = cam.set_exposure(Exposure(8 * N, 1.0))
    assert got == Exposure(8 * N) and cam.exposure == got
    f1 = cam.grab()  # still the old exposure: the frame was integrating already
    t1 = cam.t_ns
    f2 = cam.grab()
    assert f1.exposure == Exposure(N) and f2.exposure == Exposure(8 * N)
    assert cam.t_ns - t1 == 8 * cam.period_ns  # a long exposure stretches the frame
    assert np.mean(f2.image) > 3 * np.mean(f1.image)
    assert np.mean(f2.image == 255) > 10 * max(np.mean(f1.image == 255), 1e-4)  # saturated
    cam.set_exposure(Exposure(N / 4))
    cam.flush(1)
    f3 = cam.grab()
    assert f3.exposure == Exposure(N / 4) and np.mean(f3.image) < 0.5 * np.mean(f1.image)
    assert cam.set_exposure(Exposure(1.0, 100.0)) == Exposure(65.0, 16.0)  # clamped to the sensor's range


def test_the_floor_is_found_farther_with_exposure_control() -> None:
    """A generated bare floor (not a shipped scene), office light: the agent's sweep order."""
    from triscan.tools.bench_exposure import floor_range_mm, floor_sweep

    fixed = floor_sweep("office", False, seed=5)
    control = floor_sweep("office", True, seed=5)
    r_fixed = floor_range_mm([fixed["steps"]])
    r_control = floor_range_mm([control["steps"]])
    assert r_fixed is not None and r_control is not None
    assert r_control >= 400 and r_control > r_fixed + 100
    assert fixed["frame_periods"] == 4 * 61  # 61 steps of 4 one-period frames
    assert control["frame_periods"] > fixed["frame_periods"]  # long exposures cost time (reported)
    # the flushed frames at the pairs' exposure (before short flushes): the same pairs, more time
    long_flush = floor_sweep("office", True, seed=5, short_flush=False)
    assert long_flush["steps"] == control["steps"]
    assert long_flush["frame_periods"] - control["frame_periods"] >= 10
    exposures = [s["exposure_us"] * s["gain"] for s in control["steps"]]
    near = exposures[:5]
    assert max(near) <= N * 1.5 and max(exposures) > 2 * N
