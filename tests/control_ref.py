"""Plain NumPy re-implementations of the controllers (MODEL.md formulas,
written independently of diffmuscle.control) for the control tests."""

from __future__ import annotations

import numpy as np


def interp(x, xp, fp):
    return np.interp(x, np.asarray(xp), np.asarray(fp))


def fv_two_line(v, h1, h2, h3):
    return 1.0 if v <= 0 else max(1 - h3 * v, h1 - h2 * v, 0.0)


def compensator_u(params, l1, l2, l3, phi_nom, r, preview):
    """u_k (unclipped) of eqs. (9)-(13) by explicit loops."""
    r = np.asarray(r, float)
    if preview == 0:
        r = np.concatenate([r[:1], r[:1], r[:-2]])
    N = len(r)
    T = float(params.T_sp_s)
    a = float(params.a)

    def ref(i):
        return r[min(max(i, 0), N - 1)]

    fvel = params.f_velocity
    kind = type(fvel).__name__
    s = np.inf
    A = {}
    for i in range(-1, N + 1):
        vr = (ref(i) - ref(i - 1)) / T
        if kind == "TwoLine":
            fv = fv_two_line(vr, float(fvel.h1), float(fvel.h2_s_per_deg), float(fvel.h3_s_per_deg))
        else:
            if vr > float(fvel.thr_deg_per_s):
                fv = max(float(fvel.h1) - float(fvel.h2_s_per_deg) * vr, 0.0)
                s = 0.0
            else:
                s = s + T
                fv = 1 - (1 - float(fvel.h1)) * np.exp(-s / float(fvel.tau_s))
        Mr = (ref(i + 1) - l1 * ref(i) - l2 * ref(i - 1) - (1 - l1 - l2) * phi_nom) / l3
        Mp = float(params.passive.M_p0_Nm) - ref(i) / float(params.passive.C_p_deg_per_Nm)
        fa = interp(ref(i), params.f_angle.angle_deg, params.f_angle.torque_Nm)
        A[i] = (Mr - Mp) / (fa * fv)
    return np.array([(A[k + 1] - 2 * a * A[k] + a * a * A[k - 1]) / (1 - a) ** 2 for k in range(N)])


def feedback_u(K, z1, z2, r_e, phi_seen, c=None):
    """The PID / combined law of MODEL.md "Conventions" from the angles seen."""
    N = len(r_e)
    c = np.zeros(N) if c is None else np.clip(np.asarray(c, float), 0, 1)
    w1 = e1 = e2 = 0.0
    u = np.empty(N)
    for k in range(N):
        e = r_e[k] - phi_seen[k]
        u[k] = min(max(c[k] + w1 + K * (e - (z1 + z2) * e1 + z1 * z2 * e2), 0.0), 1.0)
        w1, e2, e1 = u[k] - c[k], e1, e
    return u
