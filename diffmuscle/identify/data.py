"""Recorded trials as padded arrays for the fit (teacher forcing and output
error), and the recorded velocities (4) they imply."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._dtypes import as_array
from ..errors import InputError
from ..experiment import Experiment
from ..load import AbstractSecondOrderLoad, SecondOrderLoad
from ..model import velocity_deg_per_s
from ..plant import ContinuousPlant

MIN_SAMPLES = 3  # a trial needs two velocities (4) and a torque to say anything


class FitData(eqx.Module):
    """The trials of an experiment as padded arrays (teacher forcing).

    **Fields** (B trials, padded to N samples):
    - `angle_deg`, `torque_Nm`, `stim`: shape `(B, N)`; `stim` is the pulse
      width (us) where `stim_is_pw`, else the recruitment u.
    - `stim_is_pw`: shape `(B,)` bool.
    - `mask`: shape `(B, N)`, 1 for samples that enter the loss.
    - `torque_scale_Nm`: scalar, the residuals' divisor.
    """

    angle_deg: Array
    torque_Nm: Array
    stim: Array
    stim_is_pw: Array
    mask: Array
    torque_scale_Nm: Array

    @property
    def n_valid(self) -> Array:
        return jnp.sum(self.mask)


class LoadData(eqx.Module):
    """Load trials for output-error fitting: as `FitData` plus the stacked
    loads (a `SecondOrderLoad` with leaves of shape `(L,)`), the torque
    residuals' divisor `torque_scale_Nm` (the whole experiment's) and the
    angle residuals' `angle_scale_deg`. `n_sub` (static) is the plant's."""

    angle_deg: Array
    torque_Nm: Array
    stim: Array
    stim_is_pw: Array
    mask: Array
    loads: SecondOrderLoad
    torque_scale_Nm: Array
    angle_scale_deg: Array
    n_sub: int = eqx.field(static=True, default=10)


def _fill_nan(x: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(x)
    if not bad.any():
        return x
    k = np.arange(x.size)
    if bad.all():
        return np.zeros_like(x)
    return np.interp(k, k[~bad], x[~bad])


def _trial_arrays(trial, drop_nan: bool, source: str):
    angle = np.asarray(trial.angle_deg, float)
    torque = np.asarray(trial.torque_Nm, float)
    is_pw = trial.pulse_width_us is not None
    stim = np.asarray(trial.pulse_width_us if is_pw else trial.u, float)
    n = angle.shape[0]
    if n < MIN_SAMPLES:
        raise InputError(f"{source}trial {trial.name!r}: {n} samples; the fit needs at least {MIN_SAMPLES}")
    mask = np.ones(n)
    cols = (("angle_deg", angle), ("torque_Nm", torque), ("pulse_width_us" if is_pw else "u", stim))
    for col, x in cols:
        bad = np.nonzero(~np.isfinite(x))[0]
        if bad.size and not drop_nan:
            raise InputError(
                f"{source}trial {trial.name!r}: row {int(bad[0]) + 2} (sample {int(bad[0])}), column {col}: "
                f"{x[bad[0]]} (NaN or missing); use --drop-nan (drop_nan=True) to mask such samples"
            )
        if bad.size:
            mask[bad] = 0.0
            if col == "angle_deg":
                mask[np.minimum(bad + 1, n - 1)] = 0.0  # the velocity (4) there used the bad sample
            elif col != "torque_Nm":
                # the stimulation reaches the torque from the next sample on (A_{k+1}); its
                # effect decays as a^j, so three samples cover it to a^3 ~ 1 %
                for j in (1, 2, 3):
                    mask[np.minimum(bad + j, n - 1)] = 0.0
    angle, torque, stim = _fill_nan(angle), np.where(np.isfinite(torque), torque, 0.0), _fill_nan(stim)
    if mask.sum() < 1:
        raise InputError(f"{source}trial {trial.name!r}: no valid samples left after masking NaN")
    return angle, torque, stim, is_pw, mask


def _pad(rows, n, value=0.0):
    out = np.full((len(rows), n), value)
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
    return out


def _pad_edge(rows, n):
    # Padding repeats the last value: the padded samples are masked, and a
    # constant angle keeps the padded velocities at 0 (no spurious switches).
    out = np.empty((len(rows), n))
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
        out[i, r.shape[0] :] = r[-1]
    return out


def check_x64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError("the fit needs float64: call jax.config.update('jax_enable_x64', True) first")


def pack_experiment(experiment: Experiment, *, drop_nan: bool = False, trials=None, source: str = "") -> FitData:
    """Pad the trials of an experiment into one [`FitData`][] (teacher forcing).

    **Arguments:**
    - `experiment`: an `Experiment`.
    - `drop_nan`: mask NaN samples instead of raising `InputError` (an angle
      NaN also masks the next sample, whose velocity used it; a stimulation
      NaN the next three).
    - `trials`: optionally a subset of the trials (default all).

    Raises `InputError` for NaN samples (naming trial, row and column) and
    for trials shorter than `MIN_SAMPLES`.
    """
    check_x64()
    trials = experiment.trials if trials is None else trials
    if not trials:
        raise InputError(f"{source}no trials to fit")
    packed = [_trial_arrays(t, drop_nan, source) for t in trials]
    n = max(p[0].shape[0] for p in packed)
    angle = _pad_edge([p[0] for p in packed], n)
    torque = _pad([p[1] for p in packed], n)
    stim = _pad_edge([p[2] for p in packed], n)
    mask = _pad([p[4] for p in packed], n)
    valid_torque = np.abs(torque[mask > 0])
    scale = float(valid_torque.max()) if valid_torque.size else 1.0
    if not scale > 0:
        scale = 1.0
    return FitData(
        as_array(angle),
        as_array(torque),
        as_array(stim),
        as_array(np.asarray([p[3] for p in packed])),
        as_array(mask),
        as_array(scale),
    )


def pack_load_trials(
    experiment: Experiment, *, drop_nan: bool = False, torque_scale_Nm=None, source: str = ""
) -> LoadData | None:
    """The load trials of an experiment as [`LoadData`][] (output error), or None."""
    check_x64()
    trials = experiment.by_protocol("load")
    if not trials:
        return None
    loads, n_subs = [], set()
    for t in trials:
        load = t.load
        if not isinstance(load, AbstractSecondOrderLoad):
            raise InputError(
                f"{source}trial {t.name!r}: output-error fitting needs a continuous load "
                "(C, zeta, f_n or I, B, C), not l1, l2, l3"
            )
        loads.append(SecondOrderLoad(load.I_Nm_s2_per_deg, load.B_Nm_s_per_deg, load.C_deg_per_Nm, load.phi_nom_deg))
        # the output-error fit runs every load trial on the continuous plant
        n_subs.add(t.plant.n_sub if isinstance(t.plant, ContinuousPlant) else ContinuousPlant().n_sub)
    if len(n_subs) > 1:
        raise InputError(f"{source}load trials use different n_sub {sorted(n_subs)}; output-error fitting needs one")
    data = pack_experiment(experiment, drop_nan=drop_nan, trials=trials, source=source)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *loads)
    ang = np.asarray(data.angle_deg)[np.asarray(data.mask) > 0]
    angle_scale = float(np.std(ang)) if ang.size > 1 and np.std(ang) > 0 else 1.0
    scale = data.torque_scale_Nm if torque_scale_Nm is None else jnp.asarray(torque_scale_Nm)
    return LoadData(
        data.angle_deg,
        data.torque_Nm,
        data.stim,
        data.stim_is_pw,
        data.mask,
        stacked,
        scale,
        jnp.asarray(angle_scale),
        n_subs.pop(),
    )


def pad_fit_data(datas: list[FitData]) -> list[FitData]:
    """The same data, each padded to the longest `N` among them (angle and
    stimulation repeat their last value, torque and mask 0), so experiments
    of one layout stack into one batch. Raises `InputError` if their numbers
    of trials differ."""
    counts = sorted({d.angle_deg.shape[0] for d in datas})
    if len(counts) > 1:
        raise InputError(f"experiments with different numbers of trials ({counts}) cannot be fitted together")
    n = max(d.angle_deg.shape[1] for d in datas)

    def pad(d: FitData) -> FitData:
        k = n - d.angle_deg.shape[1]
        if k == 0:
            return d
        width = ((0, 0), (0, k))
        edge = lambda x: jnp.pad(x, width, mode="edge")  # noqa: E731
        zero = lambda x: jnp.pad(x, width)  # noqa: E731
        return FitData(edge(d.angle_deg), zero(d.torque_Nm), edge(d.stim), d.stim_is_pw, zero(d.mask), d.torque_scale_Nm)

    return [pad(d) for d in datas]


def trial_velocities(data: FitData, T_sp_s: float) -> np.ndarray:
    """The velocities (4) ``(phi_k - phi_{k-1})/T_sp`` (deg/s) of every
    sample, ``v_0 = 0`` (docs/model.md's initial state), shape `(B, N)`."""
    angle = np.asarray(data.angle_deg)
    # the model's own quotient (eq. (4)), so that a candidate gap splits the samples as the model's step does
    return np.concatenate([np.zeros_like(angle[:, :1]), velocity_deg_per_s(angle[:, 1:], angle[:, :-1], float(T_sp_s))], axis=1)


def recorded_velocities(data: FitData, T_sp_s: float, trials: np.ndarray | None = None) -> np.ndarray:
    """[`trial_velocities`][] of the samples in the loss of every trial that
    is stimulated at all (and among `trials`, a `(B,)` bool, if given),
    flattened: shape `(n,)`, ``n <= n_valid``. A trial
    without stimulation (a passive sinusoid: zero pulse width or u
    throughout) has no activation whatever the parameters, so where its
    velocities lie against thr changes nothing: a gap between two of them
    is no place for thr's search or interval (the noise-free interval was
    such a gap, 1e-13 deg/s wide, beside the truth: an audit, 2026-12-24)."""
    stimulated = np.any(np.asarray(data.stim) != 0, axis=1)
    if trials is not None:
        stimulated = stimulated & np.asarray(trials, bool)
    keep = (np.asarray(data.mask) > 0) & stimulated[:, None]
    return trial_velocities(data, T_sp_s)[keep]


def velocity_gap(velocities: np.ndarray, thr: float) -> tuple[float, float | None]:
    """The gap ``[lo, hi)`` of recorded velocities that holds `thr`: ``lo`` the
    largest velocity <= thr, ``hi`` the smallest > thr (None if none)."""
    v = np.asarray(velocities, float)
    below, above = v[v <= thr], v[v > thr]
    lo = float(below.max()) if below.size else -math.inf
    hi = float(above.min()) if above.size else None
    return lo, hi
