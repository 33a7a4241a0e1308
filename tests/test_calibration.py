"""Calibration of the gradient fit's error bars over many noisy experiments
(20 fits of the full synthetic identification set: about 25 s, so it runs
by default and CI checks the calibration on every change).

With angle noise sd 0.02 deg and torque noise sd 1 % of the maximal torque,
the truth must lie within 2 standard errors for about 95 % (at least 85 %)
of the parameter estimates (thr excluded: it is reported as an interval)."""

from __future__ import annotations

import numpy as np

from diffmuscle.bench.fit import param_values
from diffmuscle.identify.fit import fit
from diffmuscle.io import shipped_params
from diffmuscle.protocols import identification_experiment


def coverage(noise_angle_deg: float, seeds, noise_torque_frac: float = 0.01, truth=None):
    """Fraction of (seed, parameter) pairs with |estimate - truth| <= 2 SE,
    the z-scores by parameter, and how often thr's interval holds the truth."""
    truth = shipped_params() if truth is None else truth
    ref = param_values(truth)
    z_all, thr_hits = {}, 0
    for seed in seeds:
        exp = identification_experiment(truth, noise_angle_deg=noise_angle_deg, noise_torque_frac=noise_torque_frac, seed=seed)
        res = fit(exp, quiet=True)
        got = param_values(res.params)
        se = res.standard_errors
        for name, val in got.items():
            if name == "thr_deg_per_s":
                lo, hi = res.thr_interval_deg_per_s
                thr_hits += lo <= float(truth.f_velocity.thr_deg_per_s) < (hi if hi is not None else np.inf)
                continue
            s = se[name]
            s = np.asarray(s[1:-1] if name == "recruitment.u" else s, float)
            z = np.abs(np.atleast_1d(val) - np.atleast_1d(ref[name])) / s
            z_all.setdefault(name, []).append(z)
    z = np.concatenate([np.concatenate(v) for v in z_all.values()])
    return float(np.mean(z <= 2.0)), {k: np.concatenate(v) for k, v in z_all.items()}, thr_hits / len(seeds)


def test_error_bars_calibrated_at_002_deg():
    frac, by_name, thr_frac = coverage(0.02, range(20))
    assert frac >= 0.85, (frac, {k: float(np.mean(v <= 2)) for k, v in by_name.items()})
