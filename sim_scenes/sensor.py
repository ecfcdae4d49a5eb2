"""The simulated image sensor: exposure, shot and read noise, 8-bit quantisation, saturation.

The renderer hands over the *expected* signal in grey levels at the nominal exposure (DN at
``exposure = 1``, before noise and clipping); :func:`expose` turns it into what an 8-bit
sensor delivers. Starting point the OV7670 datasheet (3.6 µm pixel, S/N 46 dB, dynamic range
52 dB), tuned so the paper's baseline pipeline shows the paper's limits (``docs/sim.md``):

- full well 40 000 e⁻ mapped onto 255 DN (157 e⁻/DN at gain 1): S/N at full well
  √40 000 = 200 = 46 dB, the datasheet's S/N; shot noise of a mid-grey pixel (128 DN) 0.9 DN;
- read noise 100 e⁻ (0.64 DN), so the dark floor is 52 dB below full well (the datasheet's
  dynamic range);
- a black level of 2 DN (dark pixels are not clipped to 0 before noise).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SensorConfig:
    """Sensor settings (a ``[sensor]`` table of a scene overrides any of them).

    Attributes
    ----------
    exposure : float
        Exposure relative to nominal (1 = the tuned 1/30 s); scales every signal.
    gain : float
        Analog gain; e⁻ per DN = full_well_e / 255 / gain.
    full_well_e : float
        Electrons at which a pixel saturates (at gain 1 this is 255 DN).
    read_noise_e : float
        Read noise sigma, electrons.
    black_level_dn : float
        Offset added before quantisation, grey levels.
    psf_sigma_px : float
        Lens blur (Gaussian sigma), pixels.
    """

    exposure: float = 1.0
    gain: float = 1.0
    full_well_e: float = 40000.0
    read_noise_e: float = 100.0
    black_level_dn: float = 2.0
    psf_sigma_px: float = 0.7

    def __post_init__(self) -> None:
        for name in ("exposure", "gain", "full_well_e"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0):
                raise ValueError(f"{name}: expected a number > 0, got {v!r}")
        for name in ("read_noise_e", "black_level_dn", "psf_sigma_px"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v >= 0):
                raise ValueError(f"{name}: expected a number >= 0, got {v!r}")

    @property
    def e_per_dn(self) -> float:
        """Electrons per grey level."""
        return self.full_well_e / 255.0 / self.gain


def expose(signal_dn: np.ndarray, rng: np.random.Generator, config: SensorConfig) -> np.ndarray:
    """One exposure of the expected signal: noise, black level, 8-bit quantisation, saturation.

    Parameters
    ----------
    signal_dn : ndarray, shape (H, W) or (H, W, 3), float32
        Expected signal at ``exposure = 1``, grey levels (may exceed 255).
    rng : numpy.random.Generator
        Source of the noise (seeded by the renderer: deterministic).
    config : SensorConfig

    Returns
    -------
    ndarray, same shape, uint8
        Grey levels; the pixel saturates at the full well (255).

    Notes
    -----
    Shot noise (Poisson) and read noise (Gaussian) are drawn as one Gaussian of variance
    ``electrons + read_noise²`` (exact in mean and variance; the Poisson skew is negligible
    above a few electrons, and the draw is three times faster).
    """
    s = np.asarray(signal_dn, dtype=np.float32)
    e_per_dn = np.float32(config.e_per_dn)
    electrons = s * np.float32(config.exposure * config.full_well_e / 255.0)
    np.clip(electrons, 0.0, np.float32(config.full_well_e * 1.5), out=electrons)
    sigma = np.sqrt(electrons + np.float32(config.read_noise_e**2))
    noise: Any = np.empty(s.shape, dtype=np.float32)
    # OpenCV's generator (per thread) is 4x faster than numpy's; seeded from ``rng`` every frame
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    cv2.randn(noise, 0.0, 1.0)  # type: ignore[call-overload]
    noise *= sigma
    electrons += noise
    electrons *= np.float32(1.0 / e_per_dn)
    electrons += np.float32(config.black_level_dn + 0.5)
    np.clip(electrons, 0.0, 255.0, out=electrons)
    return electrons.astype(np.uint8)
