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

import numpy as np

__all__ = [
    "Covariance",
    "gauss_newton_covariance",
    "correlation",
    "correlation_warnings",
    "estimate_angle_noise_deg",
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
                    "the data cannot separate them; their standard errors are large and tied"
                )
    return out


def estimate_angle_noise_deg(angle_deg: np.ndarray, mask: np.ndarray) -> float:
    """Angle noise sd (deg) from recorded angles, robust to the motion.

    The second difference of white noise of sd ``sigma`` is Gaussian with sd
    ``sqrt(6)*sigma``; motion adds to it but rests, holds and plateaus (most
    samples of the paper's protocols) do not. The lower quartile of
    ``|d2 phi|`` is therefore dominated by noise:
    ``sigma = Q25(|d2 phi|)/(0.3186*sqrt(6))`` (0.3186 is the lower quartile
    of ``|N(0, 1)|``). Motion still biases it up a little: conservative.

    **Arguments:** `angle_deg`, `mask` of shape `(B, N)` (the trials to pool).
    **Returns:** the sd in deg (0 with fewer than 10 usable samples).
    """
    valid = (mask[:, 2:] > 0) & (mask[:, 1:-1] > 0) & (mask[:, :-2] > 0)
    d2 = np.abs(np.diff(angle_deg, n=2, axis=1)[valid])
    if d2.size < 10:
        return 0.0
    return float(np.quantile(d2, 0.25) / (0.3186 * np.sqrt(6.0)))
