"""An independent plain-Python (float, math) implementation of MODEL.md's
discrete model and continuous plant, written from the contract, not from the
library: loops over samples, scalar arithmetic, and a bisection to locate the
implicit substep's root."""

from __future__ import annotations

import math

import numpy as np


def interp(x, xp, fp):
    if x <= xp[0]:
        return fp[0]
    if x >= xp[-1]:
        return fp[-1]
    for i in range(len(xp) - 1):
        if xp[i] <= x <= xp[i + 1]:
            return fp[i] + (fp[i + 1] - fp[i]) * (x - xp[i]) / (xp[i + 1] - xp[i])
    raise AssertionError


class Py:
    """Plain-float copy of a MuscleParams."""

    def __init__(self, p):
        self.T = float(p.T_sp_s)
        self.a = float(p.a)
        self.fa_x = [float(v) for v in p.f_angle.angle_deg]
        self.fa_y = [float(v) for v in p.f_angle.torque_Nm]
        fv = p.f_velocity
        self.kind = fv.kind
        self.h1 = float(fv.h1)
        self.h2 = float(fv.h2_s_per_deg)
        self.h3 = float(fv.h3_s_per_deg) if fv.h3_s_per_deg is not None else None
        if self.kind == "dynamic":
            self.tau = float(fv.tau_s)
            self.thr = float(fv.thr_deg_per_s)
        self.Mp0 = float(p.passive.M_p0_Nm)
        self.Cp = float(p.passive.C_p_deg_per_Nm)

    def fangle(self, phi):
        return interp(phi, self.fa_x, self.fa_y)

    def fv(self, v, s_prev, dt):
        if self.kind == "two_line":
            if v <= 0:
                return 1.0, s_prev
            return max(1 - self.h3 * v, self.h1 - self.h2 * v, 0.0), s_prev
        if v > self.thr:
            return max(self.h1 - self.h2 * v, 0.0), 0.0
        s = s_prev + dt
        return 1 - (1 - self.h1) * (0.0 if math.isinf(s) else math.exp(-s / self.tau)), s


def discrete(p, u, angle=None, load=None):
    """Discrete model; `angle` given: imposed protocol; `load` = (l1, l2, l3, phi_nom)."""
    q = Py(p)
    N = len(u)
    if angle is not None:
        phi1 = phi2 = float(angle[0])
    else:
        l1, l2, l3, nom = load
        G = l3 / (1 - l1 - l2)
        phi1 = phi2 = (nom + G * q.Mp0) / (1 + G / q.Cp)
    A1 = A2 = 0.0
    u1 = 0.0
    M1 = q.Mp0 - phi1 / q.Cp
    s1 = math.inf
    phis, Ms, As = [], [], []
    for k in range(N):
        phi = float(angle[k]) if angle is not None else l1 * phi1 + l2 * phi2 + l3 * M1 + (1 - l1 - l2) * nom
        A = 2 * q.a * A1 - q.a**2 * A2 + (1 - q.a) ** 2 * u1
        v = (phi - phi1) / q.T
        fv, s = q.fv(v, s1, q.T)
        M = A * q.fangle(phi) * fv + q.Mp0 - phi / q.Cp
        phis.append(phi), Ms.append(M), As.append(A)
        A2, A1, u1, phi2, phi1, M1, s1 = A1, A, float(u[k]), phi1, phi, M, s
    return np.array(phis), np.array(Ms), np.array(As)


def continuous(p, u, I, B, C, nom, n_sub=10, record=None):
    """Continuous plant. Each substep's root of the monotone (h2 >= 0)
    g(v) = alpha*v + beta - K*fv(v) is located by bisection, then solved
    exactly on the linear piece the bisection found."""
    q = Py(p)
    h = q.T / n_sub
    phi = (nom + C * q.Mp0) / (1 + C / q.Cp)
    v, s = 0.0, math.inf
    A1 = A2 = 0.0
    u1 = 0.0
    phis, Ms = [], []
    fv_last = 1.0
    for k in range(len(u)):
        A = 2 * q.a * A1 - q.a**2 * A2 + (1 - q.a) ** 2 * u1
        M = A * q.fangle(phi) * fv_last + q.Mp0 - phi / q.Cp
        phis.append(phi), Ms.append(M)
        for _ in range(n_sub):
            alpha = I / h + B + h / C + h / q.Cp
            beta = -I * v / h + (phi - nom) / C - q.Mp0 + phi / q.Cp
            K = A * q.fangle(phi)

            def g(x, s=s, alpha=alpha, beta=beta, K=K):
                return alpha * x + beta - K * q.fv(x, s, h)[0]

            lo, hi = -1e6, 1e6
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                if g(mid) > 0:
                    hi = mid
                else:
                    lo = mid
            x = 0.5 * (lo + hi)
            # exact root on the located piece: fv is linear near x unless x is at a jump
            d = 1e-7 * (1 + abs(x))
            f_lo, f_hi = q.fv(x - d, s, h)[0], q.fv(x + d, s, h)[0]
            slope = (f_hi - f_lo) / (2 * d)
            c0 = q.fv(x, s, h)[0] - slope * x
            root = (K * c0 - beta) / (alpha - K * slope)
            if abs(root - x) < 1e-5 * (1 + abs(x)) and abs(g(root)) < 1e-9:
                x = root
            elif q.kind == "dynamic" and abs(x - q.thr) < 1e-6:
                x = q.thr  # the jump at thr: no root, v = thr (counted as v <= thr)
            fv_last, s = q.fv(x, s, h)
            v = x
            phi = phi + h * v
            if record is not None:
                record.append((alpha, beta, K, x, fv_last))
        A2, A1, u1 = A1, A, float(u[k])
    return np.array(phis), np.array(Ms)
