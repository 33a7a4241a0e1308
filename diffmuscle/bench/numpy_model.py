"""Vectorised NumPy implementations of the load-protocol simulation: the
baselines of `diffmuscle bench sim`. Arrays run over the batch of trials; a
Python loop runs over time (and substeps), as a careful NumPy user would
write it. Per-trial parameters are arrays of shape `(B,)` (curve values
`(B, n)` on shared knots)."""

from __future__ import annotations

import numpy as np


def hinge(x, xp, fp):
    """Per-row piecewise-linear interpolation on shared knots `xp` (n,),
    values `fp` (B, n), clamped at the ends (what `np.interp` does per row)."""
    xc = np.clip(x, xp[0], xp[-1])
    slopes = np.diff(fp, axis=1) / np.diff(xp)
    y = fp[:, 0] + slopes[:, 0] * (xc - xp[0])
    for i in range(1, xp.shape[0] - 1):
        y += (slopes[:, i] - slopes[:, i - 1]) * np.maximum(xc - xp[i], 0.0)
    return y


def dynamic_fv(v, s_prev, dt, h1, h2, tau, thr):
    above = v > thr
    s = np.where(above, 0.0, s_prev + dt)
    with np.errstate(over="ignore", invalid="ignore"):
        rec = 1.0 - (1.0 - h1) * np.where(np.isfinite(s), np.exp(-np.where(np.isfinite(s), s, 0.0) / tau), 0.0)
    return np.where(above, np.maximum(h1 - h2 * v, 0.0), rec), s


def discrete_loss(p: dict, u: np.ndarray, angle: np.ndarray, torque: np.ndarray) -> np.ndarray:
    """The discrete model against its load (eq. 8), dynamic velocity factor;
    returns the per-trial sum of squared angle and torque errors (B,)."""
    B, N = u.shape
    l1, l2, l3, nom = p["l1"], p["l2"], p["l3"], p["phi_nom"]
    G = l3 / (1 - l1 - l2)
    phi1 = (nom + G * p["M_p0"]) / (1 + G / p["C_p"])
    phi2 = phi1.copy()
    A1 = np.zeros(B)
    A2 = np.zeros(B)
    M1 = p["M_p0"] - phi1 / p["C_p"]
    s1 = np.full(B, np.inf)
    a, T = p["a"], p["T"]
    sse = np.zeros(B)
    u_prev = np.zeros(B)
    for k in range(N):
        phi = l1 * phi1 + l2 * phi2 + l3 * M1 + (1 - l1 - l2) * nom
        A = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u_prev
        v = (phi - phi1) / T
        fv, s1 = dynamic_fv(v, s1, T, p["h1"], p["h2"], p["tau"], p["thr"])
        M = A * hinge(phi, p["fa_x"], p["fa_y"]) * fv + p["M_p0"] - phi / p["C_p"]
        sse += (phi - angle[:, k]) ** 2 + (M - torque[:, k]) ** 2
        phi2, phi1, A2, A1, M1, u_prev = phi1, phi, A1, A, M, u[:, k]
    return sse


def continuous_loss(p: dict, u: np.ndarray, angle: np.ndarray, torque: np.ndarray, n_sub: int = 10) -> np.ndarray:
    """The continuous plant (implicit Euler, exact piecewise solve), dynamic
    velocity factor; per-trial sum of squared errors (B,)."""
    B, N = u.shape
    I, Bd, C, nom = p["I"], p["B"], p["C"], p["phi_nom"]
    a, T, Cp, Mp0 = p["a"], p["T"], p["C_p"], p["M_p0"]
    h1, h2, tau, thr = p["h1"], p["h2"], p["tau"], p["thr"]
    h = T / n_sub
    phi = (nom + C * Mp0) / (1 + C / Cp)
    v = np.zeros(B)
    s = np.full(B, np.inf)
    A1 = np.zeros(B)
    A2 = np.zeros(B)
    u_prev = np.zeros(B)
    sse = np.zeros(B)
    alpha = I / h + Bd + h / C + h / Cp
    for k in range(N):
        fv = np.ones(B)
        for _ in range(n_sub):
            beta = -I * v / h + (phi - nom) / C - Mp0 + phi / Cp
            K = A1 * hinge(phi, p["fa_x"], p["fa_y"])
            F, _ = dynamic_fv(np.zeros(B), s, h, h1, h2, tau, thr)
            r0 = (K * F - beta) / alpha
            r1 = (K * h1 - beta) / (alpha + K * h2)
            r2 = -beta / alpha
            ok0 = r0 <= thr
            ok1 = (r1 > thr) & (h1 - h2 * r1 >= 0)
            ok2 = (r2 > thr) & (h1 - h2 * r2 <= 0)
            v = np.where(ok0, r0, np.where(ok1, r1, np.where(ok2, r2, thr)))
            fv, s = dynamic_fv(v, s, h, h1, h2, tau, thr)
            phi = phi + h * v
        A = 2 * a * A1 - a * a * A2 + (1 - a) ** 2 * u_prev
        M = A * hinge(phi, p["fa_x"], p["fa_y"]) * fv + Mp0 - phi / Cp
        sse += (phi - angle[:, k]) ** 2 + (M - torque[:, k]) ** 2
        A2, A1, u_prev = A1, A, u[:, k]
    return sse
