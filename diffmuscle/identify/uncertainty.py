"""Standard errors of a least-squares fit: the Gauss-Newton covariance.

Pure NumPy on the Jacobian the fit computes (`diffmuscle.identify.fit`
differentiates its residual vector with `jax.jacfwd`); nothing here touches
JAX tracing, files or the command line.

**The model.** The fit minimises ``sum_k r_k(theta)^2`` with
``r_k = (M_model,k - M_recorded,k)/M_scale``. Near the optimum
``r ~ r0 + J*dtheta`` and, if the residual noise has covariance ``Sigma``,
``cov(theta) = H^-1 J^T Sigma J H^-1`` with ``H = J^T J`` (the sandwich).
With white torque noise only, ``Sigma = s^2*I`` and this is the textbook
``s^2*H^-1`` with ``s^2 = RSS/(n - p)``.

**Angle noise (errors in variables).** With teacher forcing the model is
driven by the *recorded* angles, so potentiometer noise of sd ``sigma_phi``
enters the predicted torque, mostly through the velocity estimate (4)
``v_k = (phi_k - phi_{k-1})/T_sp`` (0.02 deg gives ``sqrt(2)*0.02/0.1 ~ 0.3``
deg/s) and a little through ``f_angle(phi_k)`` and ``phi_k/C_p``. To first
order it adds ``G*e`` to the residuals, with ``G = dr/dphi`` (lower
bidiagonal per trial: ``r_k`` depends on ``phi_k`` and ``phi_{k-1}`` only)
and ``e`` the angle noise; so ``Sigma = s_M^2*I + sigma_phi^2*G*G^T``,
correlated between neighbouring samples. The torque-noise part is the
*effective* residual variance left over:
``s_M^2 = max(RSS/(n-p) - sigma_phi^2*||G||_F^2/n, 0)``, and the sandwich
above uses the full ``Sigma``. ``sigma_phi`` is given by the user or
estimated from the recordings (`estimate_angle_noise_deg`), separately for
load trials (measured angles) and isometric/imposed ones (set by a motor). What this
does not cover: the bias of errors-in-variables (attenuation of the fitted
slope of fv) and samples whose noisy velocity crosses the dynamic factor's
threshold; both grow with ``sigma_phi^2`` and are why the calibration
degrades at 0.1-0.2 deg (see the README's figures).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "Covariance",
    "gauss_newton_covariance",
    "correlation",
    "correlation_warnings",
    "AngleNoise",
    "checked_given_noise",
    "estimate_angle_noise",
    "estimate_angle_noise_deg",
    "baseline_sd",
    "transpose_bidiagonal",
]

CORRELATION_WARN = 0.99


@dataclasses.dataclass(frozen=True)
class Covariance:
    """The covariance of the free parameters (natural units).

    **Fields:**
    - `labels`: one name per parameter, e.g. ``"a"``, ``"f_angle.torque_Nm[2]"``.
    - `cov`: shape `(p, p)`; rows of unidentifiable parameters are NaN.
    - `identifiable`: shape `(p,)` bool: False where the data carry no
      information on the parameter (zero column of J, or a null direction).
    - `sigma_torque2`: the effective white residual variance ``s_M^2``
      (normalised units).
    - `sigma_angle_deg`: the angle noise sd used per trial (deg), shape `(B,)`.
    """

    labels: tuple[str, ...]
    cov: np.ndarray
    identifiable: np.ndarray
    sigma_torque2: float
    sigma_angle_deg: np.ndarray

    @property
    def standard_errors(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))


def transpose_bidiagonal(d0: np.ndarray, d1: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``G^T y`` for ``(G x)_k = d0_k*x_k + d1_k*x_{k-1}`` along axis 1.

    **Arguments:** `d0`, `d1` of shape `(B, N)` (``d1[:, 0]`` unused), `y` of
    shape `(B, N, ...)`. **Returns:** shape of `y`.
    """
    extra = (slice(None), slice(None)) + (None,) * (y.ndim - 2)
    out = d0[extra] * y
    out[:, :-1] += d1[:, 1:][extra] * y[:, 1:]
    return out


def gauss_newton_covariance(
    J: np.ndarray,
    r: np.ndarray,
    labels,
    *,
    n_valid: int,
    d0: np.ndarray | None = None,
    d1: np.ndarray | None = None,
    sigma_angle_deg=0.0,
    rcond: float = 1e-12,
) -> Covariance:
    """The sandwich covariance described in the module docstring.

    **Arguments:**
    - `J`: the Jacobian of the residuals in natural units, shape `(B, N, p)`
      (masked samples are zero rows).
    - `r`: the residuals at the optimum, shape `(B, N)`.
    - `labels`: `p` parameter names.
    - `n_valid`: the number of unmasked residuals.
    - `d0`, `d1`: the two diagonals of ``G = dr/dphi`` (shape `(B, N)`), or
      None to ignore angle noise.
    - `sigma_angle_deg`: the angle noise sd (deg), a scalar or one per trial `(B,)`.
    - `rcond`: relative eigenvalue cut of the (scaled) ``J^T J`` below
      which a direction counts as unidentifiable.
    """
    B, N, p = J.shape
    Jf = J.reshape(B * N, p)
    H = Jf.T @ Jf
    diag = np.diag(H).copy()
    has_info = diag > 0
    scale = np.where(has_info, 1.0 / np.sqrt(np.where(has_info, diag, 1.0)), 0.0)
    Hs = H * scale[:, None] * scale[None, :]
    w, V = np.linalg.eigh(Hs)
    keep = w > rcond * max(float(w.max(initial=0.0)), 1e-300)
    Hs_inv = (V[:, keep] / w[keep]) @ V[:, keep].T
    # A parameter is unidentifiable if it has no information or a large share of
    # a discarded (null) direction.
    null_share = (V[:, ~keep] ** 2).sum(axis=1) if (~keep).any() else np.zeros(p)
    identifiable = has_info & (null_share < 1e-6)
    H_inv = Hs_inv * scale[:, None] * scale[None, :]

    dof = max(n_valid - p, 1)
    rss = float(np.sum(r**2))
    s2 = rss / dof
    sa = np.broadcast_to(np.asarray(sigma_angle_deg, float), (B,))
    if d0 is not None and np.any(sa > 0):
        # G scaled by each trial's angle noise sd: Sigma = s_M^2*I + (G*sa)(G*sa)^T
        d0s, d1s = d0 * sa[:, None], d1 * sa[:, None]
        g2 = float(np.sum(d0s**2) + np.sum(d1s[:, 1:] ** 2))
        s2_torque = max(s2 - g2 / n_valid, 0.0)
        GtJ = transpose_bidiagonal(d0s, d1s, J).reshape(B * N, p)
        meat = s2_torque * H + GtJ.T @ GtJ
    else:
        s2_torque = s2
        meat = s2 * H
    cov = H_inv @ meat @ H_inv
    cov[~identifiable, :] = np.nan
    cov[:, ~identifiable] = np.nan
    return Covariance(tuple(labels), cov, identifiable, s2_torque, sa.copy())


def correlation(cov: np.ndarray) -> np.ndarray:
    """The correlation matrix of a covariance (NaN rows stay NaN)."""
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / sd[:, None] / sd[None, :]
    np.fill_diagonal(c, np.where(np.isfinite(sd) & (sd > 0), 1.0, np.nan))
    return c


def correlation_warnings(corr: np.ndarray, labels, threshold: float = CORRELATION_WARN) -> list[str]:
    """One message per pair of parameters with ``|corr| > threshold``."""
    out = []
    p = corr.shape[0]
    for i in range(p):
        for j in range(i + 1, p):
            c = corr[i, j]
            if np.isfinite(c) and abs(c) > threshold:
                out.append(
                    f"parameters {labels[i]} and {labels[j]} are correlated (corr = {c:+.4f}): "
                    "the data hardly separate them: their errors are tied (one's error moves the other's)"
                )
    return out


BASELINE_MIN_DOF = 20  # residual degrees of freedom the resting baselines need before they alone set the noise (sd within ~16 %)


class AngleNoise(NamedTuple):
    """The load trials' angle noise a fit uses: its sd (deg), where it came
    from (``"resting baselines"`` or ``"second differences"``: estimated;
    ``"given"`` or ``"experiment"``: told), and a warning for the fit's
    result where that sd is doubtful (`estimate_angle_noise`,
    `checked_given_noise`), else None."""

    sd_deg: float
    source: str
    warning: str | None = None


# The angles' own estimate this many times the noise a user gave: the given noise is too small.
# The estimate reads 1.05-1.5 times the truth from the second differences (motion adds to
# them), about 1 from the baselines, so a true noise level never comes near this factor.
GIVEN_NOISE_FACTOR = 3.0
_NOISE_FLOOR_DEG = 1e-6  # an estimate below this is rounding: the angles are exact


def checked_given_noise(sd_deg: float, source: str, estimate: AngleNoise) -> AngleNoise:
    """The angle noise a fit was told (`sd_deg`, from `source`: ``"given"``
    or ``"experiment"``), with a warning where the angles' own `estimate`
    (`estimate_angle_noise`) is over `GIVEN_NOISE_FACTOR` times larger: the
    error bars, which assume the noise told, are then too narrow (measured
    2026-12-25: 5 deg of load-angle noise given as 0.05 deg gave thr a
    standard error of 1.4 deg/s and no warning; noise of 0.058 deg given as
    0 an interval [9.98, 10.07] deg/s beside a truth of 8). A told noise
    larger than the estimate is not warned of: a quantised encoder reads a
    resting baseline as 0 noise, though its moving angles carry the
    rounding's."""
    told = "the experiment file's angle_noise_deg" if source == "experiment" else "the angle noise given"
    warning = None
    if estimate.warning is None and estimate.sd_deg > max(GIVEN_NOISE_FACTOR * sd_deg, _NOISE_FLOOR_DEG):
        warning = (
            f"the load trials' angles look noisier than {told} ({sd_deg:.4g} deg): their own estimate is "
            f"{estimate.sd_deg:.4g} deg ({estimate.source}); the error bars assume {sd_deg:.4g} deg and are then too "
            "narrow: check the noise level, or leave it out to use the estimate"
        )
    return AngleNoise(float(sd_deg), source, warning)


def estimate_angle_noise_deg(angle_deg: np.ndarray, mask: np.ndarray, stim: np.ndarray | None = None) -> float:
    """The sd (deg) of [`estimate_angle_noise`][]."""
    return estimate_angle_noise(angle_deg, mask, stim).sd_deg


def estimate_angle_noise(angle_deg: np.ndarray, mask: np.ndarray, stim: np.ndarray | None = None) -> AngleNoise:
    """Angle noise sd (deg) from recorded angles, robust to the motion.

    **From the resting baselines** (where `stim` is given): a trial rests
    until its stimulation starts (MODEL.md: every trial starts at rest, and
    the muscle is silent until its first pulse), so the angles before its
    first nonzero `stim` are the noise alone about a constant. Each trial's
    baseline (at least 3 samples) is fitted by a straight line, which a
    slow drift of a real rig's baseline does not bias, and
    ``sigma^2 = sum(residual^2) / sum(n_i - 2)``: unbiased, within about
    7 % (one sd) with the 10-sample baselines of 12 load trials. Used where
    the baselines give at least `BASELINE_MIN_DOF` degrees of freedom. A
    coarsely quantised recording (an encoder whose step is well above its
    noise) reads a resting baseline as one constant step, so 0 here, though
    the moving angles carry a rounding error of sd ``step/sqrt(12)``: give
    that noise level to the fit (`angle_noise_deg`, ``--angle-noise-deg``).

    **Otherwise from the second differences.** The second difference of
    white noise of sd ``sigma`` is Gaussian with sd ``sqrt(6)*sigma``;
    motion adds to it but rests, holds and plateaus do not, so the lower
    quartile of ``|d2 phi|`` is dominated by noise:
    ``sigma = Q25(|d2 phi|)/(0.3186*sqrt(6))`` (0.3186 is the lower quartile
    of ``|N(0, 1)|``). Motion biases it up (conservative): on load trials
    of the truth family 1.2-1.5 times the truth at 0.02 deg, 1.05-1.4 at
    0.1 deg, against 1.0 for the baselines (README, "Angle noise").

    **Arguments:** `angle_deg`, `mask` of shape `(B, N)` (the trials to pool;
    mask 0 marks padding); `stim` of shape `(B, N)`, the pulse width or u
    (only whether it is nonzero matters), or None. Give `stim` for load
    trials only: a motor moves imposed trials before any stimulation, and a
    trial that is never stimulated has no baseline.
    **Returns:** an [`AngleNoise`][]: the sd in deg and which of the two
    gave it; with fewer than 10 usable samples, 0 and a warning that says
    the noise could not be estimated.
    """
    angle_deg, mask = np.asarray(angle_deg, float), np.asarray(mask)
    if stim is not None:
        sigma = baseline_sd(angle_deg, mask, np.asarray(stim, float))
        if sigma is not None:
            return AngleNoise(sigma, "resting baselines")
    valid = (mask[:, 2:] > 0) & (mask[:, 1:-1] > 0) & (mask[:, :-2] > 0)
    d2 = np.abs(np.diff(angle_deg, n=2, axis=1)[valid])
    d2 = d2[np.isfinite(d2)]
    if d2.size < 10:
        return AngleNoise(
            0.0,
            "second differences",
            f"the load trials' angle noise could not be estimated ({d2.size} usable second differences, 10 needed, and "
            "no resting baseline): the fit assumes none, so its error bars ignore the angle noise; give the noise "
            "level (--angle-noise-deg)",
        )
    return AngleNoise(float(np.quantile(d2, 0.25) / (0.3186 * np.sqrt(6.0))), "second differences")


def baseline_sd(angle_deg: np.ndarray, mask: np.ndarray, stim: np.ndarray) -> float | None:
    """The pooled sd of the resting baselines (the samples before each
    trial's first nonzero `stim`) about a line per trial, in the unit of
    the values given (`angle_deg` here; a torque's baselines work alike), or
    None where they give fewer than `BASELINE_MIN_DOF` degrees of freedom.
    Exactly 0 for noise-free baselines at rest. Shapes `(B, N)`."""
    ss, dof = 0.0, 0
    for a, m, s in zip(angle_deg, mask, stim, strict=True):
        started = np.flatnonzero(np.abs(np.nan_to_num(s, nan=1.0)) > 0)  # an unreadable stimulus counts as started
        if not started.size:
            continue  # never stimulated (a passive trial, perhaps released away from rest): no baseline
        k0 = int(started[0])
        ok = (m[:k0] > 0) & np.isfinite(a[:k0])
        seg, t = a[:k0][ok], np.flatnonzero(ok).astype(float)
        if seg.size < 3:
            continue
        # about the first sample and the mean time, so that a baseline at rest without noise (a
        # synthetic one) has residuals of exactly 0, not of rounding
        y, t = seg - seg[0], t - t.mean()
        resid = y - y.mean() - t * ((t @ y) / (t @ t))
        ss += float(resid @ resid)
        dof += seg.size - 2
    if dof < BASELINE_MIN_DOF:
        return None
    return math.sqrt(ss / dof)
