"""Two laser lines a few pixels apart in one column: a two-line fit that parts them.

Another robot's line that crosses ours, or runs beside it, comes within a few pixels of it over
some columns. Within ``competing_px`` (3 px) of each other the two cannot be told apart and the
column gives no point (:mod:`triscan.agent.stripe`); a few pixels farther apart they overlap in
one peak with a shoulder, which the single-line measurement cannot centre, so those columns were
flagged too. Where a sweep's tracker knows where our line is (the prior), the column's profile is
fitted with two Gaussian lines — ours of the width its neighbours have, near the prior; the other
of any width in a range — over a constant background, by damped Gauss-Newton steps
(Levenberg-Marquardt), all columns at once. The caller accepts a fit only where it parts the two
by more than the competing distance, ours near the prior, both above the threshold, and the fit
explains the profile to the noise level. The fit takes the line nearer the prior for ours, so the
prior must be good to a pixel or so: the tracker's prediction moved on by the line's last step, or
a later pair's line moved back by its step (:func:`triscan.agent.stripe_lookback.back_prior`), never
a line a joint step away.

Pure maths: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TwoLines", "fit_two_lines", "parted"]

#: the other line's Gaussian sigma is kept within this range, px
SIGMA_RANGE_PX = (0.6, 4.0)
#: a fit parts the two lines when ours lies within PRIOR_PX of the prior, the other farther than the
#: competing distance plus MARGIN_PX plus SEPARATION_SIGMAS standard errors of the separation (the
#: fit's covariance) from ours, and the residual within RMS_NOISE times the noise. The covariance
#: alone is too sure (0.06 px where our width, fixed at its neighbours', is off by up to 15 %: lines
#: 3.0 px apart fit at up to 3.2 px); MARGIN_PX is that model error. It was 1 px, and no covariance
#: term, while a look-back's prior was the later pair's line itself, a joint step off, and a sweep's
#: second pair was parted around a prior without a step: the fit then took the other line for ours
#: (docs/stripe.md, "Two lines 3-9 px apart")
PRIOR_PX = 1.5
MARGIN_PX = 0.2
SEPARATION_SIGMAS = 3.0
RMS_NOISE = 2.0


@dataclass(frozen=True)
class TwoLines:
    """Fitted parameters of M columns, each (M,) float64 (rows in the profile's coordinates, px).

    Attributes
    ----------
    ours, other : np.ndarray
        Centres of our line (started at the prior) and of the other line, px.
    ours_amplitude, other_amplitude : np.ndarray
        Peak heights above the background, grey levels.
    other_sigma : np.ndarray
        The other line's Gaussian sigma, px.
    rms : np.ndarray
        Root mean square residual of the fit, grey levels.
    converged : np.ndarray
        (M,) bool, the last step moved both centres by less than 0.02 px and the result is finite.
    separation_sigma : np.ndarray
        Standard error of ``other - ours`` from the fit's covariance (the residual's variance
        times the inverse of the normal matrix at the result), px; inf where singular.
    """

    ours: np.ndarray
    other: np.ndarray
    ours_amplitude: np.ndarray
    other_amplitude: np.ndarray
    other_sigma: np.ndarray
    rms: np.ndarray
    converged: np.ndarray
    separation_sigma: np.ndarray


def _gauss(x: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * ((x - c[:, None]) / s[:, None]) ** 2)


def fit_two_lines(
    profiles: np.ndarray, start: np.ndarray, sigma: np.ndarray, iterations: int = 16, keep_out_px: float = 2.0,
) -> TwoLines:
    """Fit two Gaussian lines and a constant to each of M profiles.

    Parameters
    ----------
    profiles : np.ndarray
        (M, K) float, the line signal of each column over K consecutive rows, grey levels.
    start : np.ndarray
        (M,) float64, where our line is expected in each profile (row 0 = the profile's first
        sample), px.
    sigma : np.ndarray
        (M,) float64, our line's Gaussian sigma, px (held fixed: the width its neighbours have).
    iterations : int
        Gauss-Newton steps.
    keep_out_px : float
        The other line is started at the highest residual (after our line at ``start``) at least
        this far from ``start``, px.

    Returns
    -------
    TwoLines
    """
    y = np.asarray(profiles, dtype=np.float64)
    m, k = y.shape
    x = np.arange(k, dtype=np.float64)[None, :]
    s1 = np.asarray(sigma, dtype=np.float64)
    c1 = np.asarray(start, dtype=np.float64).copy()
    near = np.abs(x - c1[:, None]) <= 1.0
    a1 = np.where(near, y, -np.inf).max(axis=1)
    a1 = np.where(np.isfinite(a1), a1, 0.0)
    b = np.minimum(np.median(y, axis=1), 0.25 * a1)
    rest = y - b[:, None] - a1[:, None] * _gauss(x, c1, s1)
    rest = np.where(np.abs(x - c1[:, None]) >= keep_out_px, rest, -np.inf)
    j = rest.argmax(axis=1)
    c2 = j.astype(np.float64)
    a2 = np.maximum(rest[np.arange(m), j], 1.0)
    s2 = s1.copy()
    lam = np.full(m, 1e-2)
    lo, hi = SIGMA_RANGE_PX
    moved = np.full(m, np.inf)
    for _ in range(iterations):
        g1, g2 = _gauss(x, c1, s1), _gauss(x, c2, s2)
        r = y - (b[:, None] + a1[:, None] * g1 + a2[:, None] * g2)
        jac = _jacobian(x, g1, g2, a1, a2, c1, c2, s1, s2)
        jtj = np.einsum("mki,mkj->mij", jac, jac)
        jtr = np.einsum("mki,mk->mi", jac, r)
        damp = jtj + lam[:, None, None] * np.eye(6)[None] * (np.einsum("mii->mi", jtj)[:, :, None] + 1e-9)
        try:
            step = np.linalg.solve(damp, jtr[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # a singular column: no step anywhere this round
            break
        step = np.where(np.isfinite(step), step, 0.0)
        step[:, [2, 4]] = np.clip(step[:, [2, 4]], -1.0, 1.0)
        nb, na1, nc1 = b + step[:, 0], np.maximum(a1 + step[:, 1], 0.0), c1 + step[:, 2]
        na2, nc2 = np.maximum(a2 + step[:, 3], 0.0), c2 + step[:, 4]
        ns2 = np.clip(s2 + step[:, 5], lo, hi)
        new_r = y - (nb[:, None] + na1[:, None] * _gauss(x, nc1, s1) + na2[:, None] * _gauss(x, nc2, ns2))
        better = (new_r**2).sum(axis=1) <= (r**2).sum(axis=1)
        moved = np.where(better, np.maximum(np.abs(step[:, 2]), np.abs(step[:, 4])), moved)
        b, a1, c1 = np.where(better, nb, b), np.where(better, na1, a1), np.where(better, nc1, c1)
        a2, c2, s2 = np.where(better, na2, a2), np.where(better, nc2, c2), np.where(better, ns2, s2)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if (moved < 0.02).all():  # every column converged: the later steps would move nothing that counts
            break
    g1, g2 = _gauss(x, c1, s1), _gauss(x, c2, s2)
    r = y - (b[:, None] + a1[:, None] * g1 + a2[:, None] * g2)
    rms = np.sqrt((r**2).mean(axis=1))
    ok = np.isfinite(c1) & np.isfinite(c2) & np.isfinite(rms) & (moved < 0.02)
    return TwoLines(c1, c2, a1, a2, s2, rms, ok, _separation_sigma(x, g1, g2, a1, a2, c1, c2, s1, s2, r))


def _jacobian(x: np.ndarray, g1: np.ndarray, g2: np.ndarray, a1: np.ndarray, a2: np.ndarray,
              c1: np.ndarray, c2: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """(M, K, 6) derivatives of the model (background, ours' amplitude and centre, the other's
    amplitude, centre and sigma) at each of the K rows; ``g1``, ``g2`` the two unit Gaussians there."""
    d1, d2 = (x - c1[:, None]) / s1[:, None] ** 2, (x - c2[:, None]) / s2[:, None] ** 2
    return np.stack([np.ones_like(g1), g1, a1[:, None] * g1 * d1, g2, a2[:, None] * g2 * d2,
                     a2[:, None] * g2 * d2 * (x - c2[:, None]) / s2[:, None]], axis=2)


def _separation_sigma(x: np.ndarray, g1: np.ndarray, g2: np.ndarray, a1: np.ndarray, a2: np.ndarray,
                      c1: np.ndarray, c2: np.ndarray, s1: np.ndarray, s2: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(M,) standard error of ``c2 - c1``, px: the residual variance (K - 6 degrees of freedom) times
    the inverse normal matrix of the six parameters at the result; inf where it is singular."""
    jac = _jacobian(x, g1, g2, a1, a2, c1, c2, s1, s2)
    jtj = np.einsum("mki,mkj->mij", jac, jac)
    dof = max(1, r.shape[1] - 6)
    var = (r**2).sum(axis=1) / dof
    out = np.full(r.shape[0], np.inf)
    det = np.linalg.det(jtj)
    good = np.isfinite(det) & (np.abs(det) > 0)
    if good.any():
        inv = np.linalg.inv(jtj[good])
        v = var[good] * (inv[:, 2, 2] + inv[:, 4, 4] - 2.0 * inv[:, 2, 4])
        out[good] = np.sqrt(np.maximum(v, 0.0))
    return out


def parted(fit: TwoLines, start: np.ndarray, n_rows: int, competing_px: float, threshold: float,
           noise: float) -> np.ndarray:
    """Which fits part the two lines: (M,) bool.

    Converged; ours within :data:`PRIOR_PX` of ``start``; the other more than ``competing_px`` +
    :data:`MARGIN_PX` + :data:`SEPARATION_SIGMAS` × ``separation_sigma`` from ours and inside the
    ``n_rows`` fitted; both peaks at least
    ``threshold`` (grey levels); the residual at most :data:`RMS_NOISE` × ``noise`` (the line
    signal's noise sigma, grey levels).
    """
    with np.errstate(invalid="ignore"):
        return (
            fit.converged
            & (np.abs(fit.ours - start) <= PRIOR_PX)
            & (np.abs(fit.other - fit.ours) - SEPARATION_SIGMAS * fit.separation_sigma > competing_px + MARGIN_PX)
            & (fit.other >= 0) & (fit.other <= n_rows - 1)
            & (fit.ours_amplitude >= threshold) & (fit.other_amplitude >= threshold)
            & (fit.rms <= RMS_NOISE * noise)
        )
