"""Input checks shared by the controllers: run on concrete values only (under
jit or vmap the values are tracers and the checks are skipped; batched code
uses the returned flags instead)."""

from __future__ import annotations

import warnings

import numpy as np

from .._concrete import is_concrete
from ..errors import InputError, ReferenceRangeWarning
from ..load import AbstractSecondOrderLoad, AnyLoad, DiscreteLoad
from ..params import MuscleParams

__all__ = ["ReferenceRangeWarning", "is_concrete", "check_load", "check_reference"]

MIN_SAMPLES = 3  # the controllers' delay is two samples; the score needs k >= 2


def check_load(load: AnyLoad, what: str = "load") -> None:
    """Refuse a nonsensical or unstable load (concrete values only)."""
    if not is_concrete(load):
        return
    if isinstance(load, AbstractSecondOrderLoad):
        C = np.asarray(load.C_deg_per_Nm)
        I = np.asarray(load.I_Nm_s2_per_deg)
        B = np.asarray(load.B_Nm_s_per_deg)
        if np.any(~np.isfinite(C)) or np.any(C <= 0):
            raise InputError(f"{what}: compliance C_deg_per_Nm must be > 0, got {C}")
        if np.any(~np.isfinite(I)) or np.any(I <= 0):
            raise InputError(f"{what}: inertia I must be > 0 (f_n_hz > 0), got {I}")
        if np.any(~np.isfinite(B)) or np.any(B <= 0):
            raise InputError(f"{what}: damping must be > 0 (zeta > 0), got B = {B}")
    elif isinstance(load, DiscreteLoad):
        l1, l2, l3 = (np.asarray(x) for x in (load.l1, load.l2, load.l3))
        if np.any(l3 == 0):
            raise InputError(f"{what}: l3 = 0: the torque does not move the load")
        # both roots of z^2 - l1 z - l2 inside the unit circle (Jury's test)
        stable = (np.abs(l2) < 1) & (1 - l1 - l2 > 0) & (1 + l1 - l2 > 0)
        if not np.all(stable):
            raise InputError(f"{what}: the discrete load (l1={l1}, l2={l2}) is unstable (a pole on or outside the unit circle)")
    else:
        raise TypeError(f"{what}: expected a second-order or discrete load, got {type(load).__name__}")


def check_reference(params: MuscleParams, reference_deg, what: str = "reference") -> None:
    """Length (static) always; the f_angle range warning on concrete values."""
    n = reference_deg.shape[-1] if reference_deg.ndim else 0
    if reference_deg.ndim < 1 or n < MIN_SAMPLES:
        raise InputError(f"{what}: needs at least {MIN_SAMPLES} samples (the controllers act two samples late), got {n}")
    if not is_concrete(reference_deg, params.f_angle):
        return
    r = np.asarray(reference_deg)
    if not np.all(np.isfinite(r)):
        raise InputError(f"{what}: contains NaN or infinite values")
    lo, hi = float(np.min(params.f_angle.angle_deg)), float(np.max(params.f_angle.angle_deg))
    if r.min() < lo or r.max() > hi:
        warnings.warn(
            f"{what}: spans {r.min():.4g} .. {r.max():.4g} deg, outside f_angle's knots {lo:g} .. {hi:g} deg "
            "(f_angle is held constant there)",
            ReferenceRangeWarning,
            stacklevel=3,
        )
