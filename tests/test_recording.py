"""Raw rig recordings (`diffmuscle.recording`, `io.read_recording`,
`diffmuscle import`): recordings synthesised at 1 kHz from the continuous
plant (its angle at every substep), sampled back at the pulses and compared
with the ideal experiment; every refusal and warning; the command's exit
codes and output rule."""

from __future__ import annotations

import json
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import ContinuousPlant, DiscretePlant, simulate_imposed, simulate_load
from diffmuscle.cli import main
from diffmuscle.experiment import Experiment, load_from_spec, load_to_spec
from diffmuscle.identify.fit import fit
from diffmuscle.io import MAX_TRIAL_SAMPLES, InputError, read_experiment, read_recording, write_experiment
from diffmuscle.outputs import MANIFEST_NAME
from diffmuscle.protocols import PAPER_LOADS, loaded_burst, loaded_train
from diffmuscle.recording import (
    RawTrial,
    RecordingWarning,
    filter_cutoff_hz,
    import_recording,
    import_trial,
    local_polynomial,
)
from diffmuscle.simulate import simulate_load_substeps

T = 0.1
N_SUB = 100  # substeps per period: the plant's own trajectory at 1 kHz
OFFSET_S = 0.5  # the rig's clock reads 0.5 s at the trial's t = 0


# --------------------------------------------------------------------------- synthetic rig recordings


def _catmull_rom(t_k: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A C1 cubic through ``(t_k, values)`` (uniform t_k), constant outside:
    a smooth torque signal whose value at each t_k is the ideal torque."""
    padded = np.concatenate([values[:1], values, values[-1:]])
    slope = (padded[2:] - padded[:-2]) / 2
    x = np.clip((t - t_k[0]) / (t_k[1] - t_k[0]), 0, values.shape[0] - 1 - 1e-12)
    k = np.floor(x).astype(int)
    s = x - k
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * values[k] + h10 * slope[k] + h01 * values[k + 1] + h11 * slope[k + 1]


def synth_raw(truth, ideal, *, noise_angle_deg=0.0, noise_torque_Nm=0.0, jitter_s=0.0, seed=0) -> RawTrial:
    """A recording of `ideal` (a load trial simulated on ContinuousPlant(n_sub))
    at n_sub/T_sp (1 kHz for N_SUB): the plant's angle after every substep, a smooth torque through the ideal
    (teacher-forced) torques, white sensor noise, and the pulses logged with
    uniform jitter of +-`jitter_s`. Two periods of rest are recorded after
    the trial, so that its last sample has a whole window."""
    n_sub = ideal.plant.n_sub  # the rig's rate: n_sub/T_sp
    pw = np.concatenate([ideal.pulse_width_us, np.zeros(2)])
    u = truth.recruitment(jnp.asarray(pw))
    out, dense = simulate_load_substeps(truth, ideal.load, u, ideal.plant)
    torque_k = np.asarray(simulate_imposed(truth, out.angle_deg, u).torque_Nm)
    n = pw.shape[0]
    t = ((np.arange(n)[:, None] - 1) + (np.arange(n_sub)[None, :] + 1) / n_sub).ravel() * T
    rng = np.random.default_rng(seed)
    angle = np.asarray(dense).ravel() + noise_angle_deg * rng.standard_normal(t.shape)
    torque = _catmull_rom(np.arange(n) * T, torque_k, t) + noise_torque_Nm * rng.standard_normal(t.shape)
    k = np.flatnonzero(pw > 0)
    return RawTrial(
        name=ideal.name,
        protocol="load",
        file=f"{ideal.name}.csv",
        time_s=t + OFFSET_S,
        angle_deg=angle,
        torque_Nm=torque,
        pulse_time_s=k * T + OFFSET_S + rng.uniform(-jitter_s, jitter_s, k.shape),
        pulse_width_us=pw[k],
        pulse_row=np.arange(k.size) + 1,
        pulse_file=f"{ideal.name}_pulses.csv",
        load=ideal.load,
        plant=ideal.plant,
    )


@pytest.fixture(scope="module")
def truth():
    return make_params("dynamic")


@pytest.fixture(scope="module")
def ideal(truth):
    return loaded_burst(truth, PAPER_LOADS[0], n_sub=N_SUB)


def test_substep_angles_are_the_plant_between_samples(truth):
    load = load_from_spec(PAPER_LOADS[0])
    u = np.r_[np.ones(6), np.zeros(6)]
    plant = ContinuousPlant(10)
    out, dense = simulate_load_substeps(truth, load, u, plant)
    ref = simulate_load(truth, load, u, plant)
    assert dense.shape == (12, 10)
    np.testing.assert_array_equal(dense[:, -1], ref.angle_deg)
    np.testing.assert_array_equal(out.torque_Nm, ref.torque_Nm)

    @jax.jit
    def replay(params):
        """Row 3 is the period from sample 2 to 3: the plant's steps to
        sample 2, then its substeps one by one."""
        params = params.with_hinges()
        state = plant.init(params, load)
        for k in range(3):
            state, _ = plant.step(params, load, state, u[k - 1] if k else 0.0)
        phi, v, fv_state, angles = state.phi_deg, state.v_deg_per_s, state.fv_state, []
        for _ in range(10):
            phi, v, fv_state, _ = plant.substep(params, load, state.A1, phi, v, fv_state)
            angles.append(phi)
        return jnp.stack(angles)

    np.testing.assert_allclose(dense[3], replay(truth), rtol=0, atol=1e-12)
    assert float(np.ptp(dense[3])) > 0.1  # the muscle is moving the load there
    with pytest.raises(ValueError, match="ContinuousPlant"):
        simulate_load_substeps(truth, load, u, DiscretePlant())


# --------------------------------------------------------------------------- the local fit


def test_local_polynomial_matches_polyfit():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 1, 400))
    y = np.stack([np.sin(7 * t) + 0.01 * rng.standard_normal(400), t**3])
    at = np.array([0.2, 0.5, 0.77])
    value, rss, dof, g = local_polynomial(t, y, at, 0.05)
    for i, c in enumerate(at):
        sel = np.abs(t - c) <= 0.05
        for ch in range(2):
            coef, res, *_ = np.polyfit(t[sel] - c, y[ch, sel], 2, full=True)
            assert value[ch, i] == pytest.approx(coef[-1], abs=1e-12)
            assert rss[ch, i] == pytest.approx(float(res[0]) if res.size else 0.0, abs=1e-12)
        assert dof[i] == sel.sum() - 3
        X = np.vander((t[sel] - c) / 0.05, 3, increasing=True)
        assert g[i] == pytest.approx(np.linalg.inv(X.T @ X)[0, 0], rel=1e-10)


def test_cutoff_is_the_half_power_frequency():
    fc = filter_cutoff_hz(1000.0, 0.01)
    t = np.arange(0, 2, 1e-3)
    centres = t[100:-100:7]
    gains = []
    for f in (0.5 * fc, fc, 2 * fc):
        value, *_ = local_polynomial(t, np.cos(2 * np.pi * f * t)[None], centres, 0.01)
        # centres on the sample clock: the fit is one FIR filter, a cosine in gives a cosine out
        gains.append(np.max(np.abs(value)))
    assert gains[1] == pytest.approx(1 / np.sqrt(2), abs=0.01)
    assert gains[0] > 0.9 and gains[2] < 0.5


# --------------------------------------------------------------------------- sampling against the ideal experiment


def test_noise_free_recording_samples_the_ideal_experiment(truth, ideal):
    trial, report = import_trial(synth_raw(truth, ideal), T)
    n = ideal.n_samples
    assert trial.n_samples == n + 1  # plus the first rest sample after the trial
    np.testing.assert_array_equal(trial.pulse_width_us[:n], ideal.pulse_width_us)
    np.testing.assert_allclose(trial.t_s, np.arange(n + 1) * T)
    np.testing.assert_allclose(report.sample_time_s, np.arange(n + 1) * T + OFFSET_S, atol=1e-12)
    # what is left is the quadratic's bias over +-10 ms of the physical trajectory
    assert np.max(np.abs(trial.angle_deg[:n] - ideal.angle_deg)) < 5e-3
    assert np.sqrt(np.mean((trial.angle_deg[:n] - ideal.angle_deg) ** 2)) < 1e-3
    assert np.max(np.abs(trial.torque_Nm[:n] - ideal.torque_Nm)) < 2e-5
    assert (report.method, report.samples_per_window) == ("fit", 21)
    assert report.rate_hz == pytest.approx(1000.0)


def test_local_fit_shrinks_the_noise_by_root_n(truth, ideal):
    sigma_a, sigma_m = 0.05, 0.0025
    raw = synth_raw(truth, ideal, noise_angle_deg=sigma_a, noise_torque_Nm=sigma_m, jitter_s=5e-5, seed=3)
    n = ideal.n_samples
    fitted, report = import_trial(raw, T)
    single, one = import_trial(raw, T, half_window_s=2e-4)  # too few samples: interpolated
    assert one.method == "interpolate" and one.angle_noise_deg is None
    assert report.max_jitter_s < 1e-4
    # the residuals give back the rig's noise, and the imported samples' noise
    # is it times sqrt(g) of a 21-sample quadratic (2.26/21, in closed form)
    g = 3 * (3 * 21**2 - 7) / (4 * 21 * (21**2 - 4))
    assert report.angle_noise_raw_deg == pytest.approx(sigma_a, rel=0.05)
    assert report.torque_noise_raw_Nm == pytest.approx(sigma_m, rel=0.05)
    assert report.angle_noise_deg == pytest.approx(sigma_a * np.sqrt(g), rel=0.05)

    def rms(x):
        return float(np.sqrt(np.mean(x**2)))

    err_fit = fitted.angle_deg[:n] - ideal.angle_deg
    err_one = single.angle_deg[:n] - ideal.angle_deg
    assert rms(err_fit) == pytest.approx(sigma_a * np.sqrt(g), rel=0.25)
    assert rms(err_one) == pytest.approx(sigma_a, rel=0.25)
    gain = rms(err_one) / rms(err_fit)
    assert 2.2 < gain < 4.0  # sqrt(1/g) = 3.05
    # the velocity (4) gains the same
    v_ideal = np.diff(ideal.angle_deg) / T
    gain_v = rms(np.diff(single.angle_deg[:n]) / T - v_ideal) / rms(np.diff(fitted.angle_deg[:n]) / T - v_ideal)
    assert 2.2 < gain_v < 4.0
    err_m = fitted.torque_Nm[:n] - ideal.torque_Nm
    assert rms(err_m) == pytest.approx(sigma_m * np.sqrt(g), rel=0.25)


@pytest.mark.slow
@pytest.mark.parametrize("n_sub", [100, 1000], ids=["1 kHz", "10 kHz"])
def test_gain_over_seeds(truth, n_sub):
    """The README's figures: the local fit's gain over the single sample at
    each pulse, 10 seeds, against the closed form ``sqrt(1/g)``."""
    ideal = loaded_burst(truth, PAPER_LOADS[0], n_sub=n_sub)
    n, sigma = ideal.n_samples, 0.05
    gains, fitted_rms = [], []
    for seed in range(10):
        raw = synth_raw(truth, ideal, noise_angle_deg=sigma, noise_torque_Nm=0.0025, jitter_s=5e-5, seed=seed)
        fitted, report = import_trial(raw, T)
        single, _ = import_trial(raw, T, half_window_s=0.04 * T / n_sub)
        err_f = fitted.angle_deg[:n] - ideal.angle_deg
        err_s = single.angle_deg[:n] - ideal.angle_deg
        gains.append(np.sqrt(np.mean(err_s**2) / np.mean(err_f**2)))
        fitted_rms.append(np.sqrt(np.mean(err_f**2)))
    w = report.samples_per_window
    g = 3 * (3 * w**2 - 7) / (4 * w * (w**2 - 4))
    assert np.mean(fitted_rms) == pytest.approx(sigma * np.sqrt(g), rel=0.1)
    assert np.mean(gains) > (2.5 if n_sub == 100 else 6.0)


def _first(experiment: Experiment, n: int) -> Experiment:
    """The first `n` samples of every trial (the import adds a rest sample)."""
    cut = [
        t.replace(t_s=t.t_s[:n], angle_deg=t.angle_deg[:n], torque_Nm=t.torque_Nm[:n], pulse_width_us=t.pulse_width_us[:n])
        for t in experiment.trials
    ]
    return Experiment(experiment.T_sp_s, tuple(cut), experiment.angle_noise_deg)


def _sampled_once(ideals, sigma_a, sigma_m, seed) -> Experiment:
    """The ideal trials as a rig sampling once per pulse would record them."""
    rng = np.random.default_rng(seed)
    noisy = [
        t.replace(
            angle_deg=t.angle_deg + sigma_a * rng.standard_normal(t.n_samples),
            torque_Nm=t.torque_Nm + sigma_m * rng.standard_normal(t.n_samples),
        )
        for t in ideals
    ]
    return Experiment(T, tuple(noisy))


def _compare_fits(truth, ideals, free, get, start, sigma_a, sigma_m, **kw):
    """Fit the 1 kHz import and the once-per-pulse recording of `ideals`;
    check both against the truth and the import's smaller error bars."""
    raws = [
        synth_raw(truth, t, noise_angle_deg=sigma_a, noise_torque_Nm=sigma_m, jitter_s=5e-5, seed=i) for i, t in enumerate(ideals)
    ]
    imported, reports = import_recording(raws, T)
    g = 3 * (3 * 21**2 - 7) / (4 * 21 * (21**2 - 4))
    assert imported.angle_noise_deg == pytest.approx(sigma_a * np.sqrt(g), rel=0.05)
    imported = _first(imported, ideals[0].n_samples)  # one shape: one compiled fit for both
    once = _sampled_once(ideals, sigma_a, sigma_m, seed=11)
    r_imp = fit(imported, start, free=free, quiet=True, **kw)
    r_once = fit(once, start, free=free, quiet=True, angle_noise_deg=sigma_a, **kw)
    assert r_imp.converged and r_once.converged
    for name, x, x_imp, x_once in zip(free, get(truth), get(r_imp.params), get(r_once.params), strict=True):
        se_imp, se_once = r_imp.standard_errors[name], r_once.standard_errors[name]
        assert abs(float(x_imp) - float(x)) < 4 * se_imp, name
        assert abs(float(x_once) - float(x)) < 4 * se_once, name
        assert se_imp < 0.6 * se_once, name  # sqrt(g) = 0.33 on the noise
    return imported, r_imp, start


def test_fit_of_the_imported_folder_recovers_the_truth():
    """Two load trials at 1 kHz, imported, against the same trials sampled
    once per pulse by the same sensors: both fits lie within 4 standard
    errors of the truth, the import's error bars are smaller, and the fit
    takes the import's recorded angle noise. (The two_line factor: with thr
    fixed, a sample whose velocity the jitter moves across thr would take
    the other branch; the slow test fits thr by errors in variables.)"""
    truth = make_params("two_line")
    ideals = [
        loaded_burst(truth, PAPER_LOADS[0], n_sub=N_SUB),
        loaded_train(truth, PAPER_LOADS[1], 0.5, n_sub=N_SUB, rest_after_s=1.5),
    ]
    free = ["a", "h1", "h2_s_per_deg", "M_p0_Nm", "C_p_deg_per_Nm"]

    def get(p):
        return p.a, p.f_velocity.h1, p.f_velocity.h2_s_per_deg, p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm

    start = eqx.tree_at(get, truth, tuple(jnp.asarray(x) for x in (0.25, 0.65, 0.001, 0.055, 1100.0)))
    kw = dict(velocity="two_line", anneal=())
    imported, r_imp, start = _compare_fits(truth, ideals, free, get, start, 0.05, 0.0025, **kw)
    explicit = fit(imported, start, free=free, quiet=True, angle_noise_deg=imported.angle_noise_deg, **kw)
    assert explicit.standard_errors == pytest.approx(r_imp.standard_errors, rel=1e-9)


@pytest.mark.slow
def test_fit_of_a_larger_import_recovers_the_truth():
    """Five load trials (three loaded bursts, two trains), six parameters
    free, the two_line factor's usual annealed fit: as above."""
    truth = make_params("two_line")
    ideals = [loaded_burst(truth, spec, n_sub=N_SUB) for spec in PAPER_LOADS[:3]]
    ideals += [loaded_train(truth, PAPER_LOADS[0], u, n_sub=N_SUB, rest_after_s=1.5) for u in (0.3, 0.7)]
    free = ["a", "h1", "h2_s_per_deg", "h3_s_per_deg", "M_p0_Nm", "C_p_deg_per_Nm"]

    def get(p):
        fv = p.f_velocity
        return p.a, fv.h1, fv.h2_s_per_deg, fv.h3_s_per_deg, p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm

    start = eqx.tree_at(get, truth, tuple(jnp.asarray(x) for x in (0.25, 0.65, 0.001, 0.035, 0.055, 1100.0)))
    _compare_fits(truth, ideals, free, get, start, 0.05, 0.0025, velocity="two_line")


# --------------------------------------------------------------------------- refusals and warnings


def simple_raw(rate_hz=1000.0, protocol="load", seed=0, **changes) -> RawTrial:
    """4 s at `rate_hz` of a smooth noisy angle and torque, pulses of 150 us
    every 0.1 s from 1.0 to 2.9 s (no plant: for the checks)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 4, 1 / rate_hz)
    pulses = 1.0 + 0.1 * np.arange(20)
    raw = RawTrial(
        name="burst",
        protocol=protocol,
        file="burst.csv",
        time_s=t,
        angle_deg=90 + 5 * np.sin(np.pi * t) + 0.01 * rng.standard_normal(t.shape),
        torque_Nm=0.1 + 0.05 * np.sin(np.pi * t) + 0.001 * rng.standard_normal(t.shape),
        pulse_time_s=pulses,
        pulse_width_us=np.full(20, 150.0),
        pulse_row=np.arange(20) + 1,
        pulse_file="burst_pulses.csv",
        load=load_from_spec(PAPER_LOADS[0]) if protocol == "load" else None,
    )
    return raw.replace(**changes)


def test_a_clean_recording_imports_on_its_pulses():
    trial, report = import_trial(simple_raw(), T)
    # back from 1.0 s by whole periods while a window fits (from 0.1 s), on to 3.9 s
    np.testing.assert_allclose(report.sample_time_s, 0.1 * np.arange(1, 40), atol=1e-12)
    np.testing.assert_array_equal(trial.pulse_width_us, np.r_[np.zeros(9), np.full(20, 150.0), np.zeros(10)])
    t = report.sample_time_s
    np.testing.assert_allclose(trial.angle_deg, 90 + 5 * np.sin(np.pi * t), atol=0.02)  # 6 sd of the imported noise
    assert report.warnings == ()


def _edit(x, at, value):
    x = np.array(x, dtype=float)
    x[at] = value
    return x


def _refusals():
    raw = simple_raw()
    t = raw.time_s
    yield "nan", dict(angle_deg=_edit(raw.angle_deg, 1500, np.nan)), r"row 1501 \(t = 1\.5 s\): column angle_deg is NaN"
    yield "backwards", dict(time_s=_edit(t, 2000, t[1998])), r"row 2001 \(t = 1\.998 s\): time does not increase"
    gap = np.r_[t[:2000], t[2010:]]
    yield (
        "gap",
        dict(
            time_s=gap,
            angle_deg=np.r_[raw.angle_deg[:2000], raw.angle_deg[2010:]],
            torque_Nm=np.r_[raw.torque_Nm[:2000], raw.torque_Nm[2010:]],
        ),
        r"row 2001 \(t = 2\.01 s\): a gap of 0\.011 s after row 2000",
    )
    yield (
        "period",
        dict(pulse_time_s=1.0 + 0.12 * np.arange(20)),
        r"burst_pulses\.csv: trial 'burst': the pulse period is 0\.12 s .* row 1, t = 1 s\), not T_sp_s = 0\.1 s",
    )
    yield (
        "jitter",
        dict(pulse_time_s=_edit(raw.pulse_time_s, 7, 1.705)),
        r"burst_pulses\.csv: row 8 \(t = 1\.705 s\): a pulse 0\.105 s after the one at row 7, 5 ms off .* jittered",
    )
    none = dict(pulse_time_s=np.zeros(0), pulse_width_us=np.zeros(0), pulse_row=np.zeros(0, int))
    yield "no stimulation", none, r"burst\.csv: trial 'burst' has no stimulation .* t0_s"
    early = dict(pulse_time_s=0.005 + 0.1 * np.arange(20))
    yield "first pulse at the start", early, r"row 1 \(t = 0\.005 s\): the first pulse is within 0\.01 s of the recording's start"
    # past the end: it said "within 0.01 s of the recording's end"
    late = dict(pulse_time_s=np.r_[1.0 + 0.1 * np.arange(19), 10.0])
    yield (
        "last pulse past the end",
        late,
        r"burst_pulses\.csv: row 20 \(t = 10 s\): the last pulse lies 6\.001 s beyond the recording's end \(burst\.csv, "
        r"t = 3\.999 s\)$",
    )
    flat = _edit(raw.angle_deg, slice(1990, 2010), 100.0)
    yield (
        "saturation",
        dict(angle_deg=flat),
        r"rows 1991-2010 \(t = 1\.99 s to 2\.009 s\): column angle_deg is flat at its maximum 100 for 20 samples.*"
        r"sample 19 \(t = 2 s\) of trial 'burst' would use it",
    )


@pytest.mark.parametrize("case", list(_refusals()), ids=lambda c: c[0])
def test_refusals_name_the_file_row_and_time(case):
    _, changes, message = case
    with pytest.raises(InputError, match=message):
        import_trial(simple_raw(**changes), T)


def test_warnings_name_the_file_row_and_time():
    raw = simple_raw()
    missing = raw.replace(
        pulse_time_s=np.delete(raw.pulse_time_s, 5), pulse_width_us=np.delete(raw.pulse_width_us, 5), pulse_row=np.arange(19) + 1
    )
    with pytest.warns(RecordingWarning, match=r"1 pulse\(s\) missing between row 5 \(t = 1\.4 s\) and row 6 \(t = 1\.6 s\)"):
        trial, report = import_trial(missing, T)
    assert trial.pulse_width_us[14] == 0 and trial.pulse_width_us[13] == trial.pulse_width_us[15] == 150
    assert len(report.warnings) == 1
    # a saturated run between samples' windows is only worth a warning
    flat = raw.replace(angle_deg=_edit(raw.angle_deg, slice(2040, 2060), 100.0))
    with pytest.warns(RecordingWarning, match=r"rows 2041-2060 \(t = 2\.04 s to 2\.059 s\).*no sample uses these rows"):
        import_trial(flat, T)
    # no pulses with a t0_s: a passive trial; only a stimulated protocol is warned about
    none = dict(pulse_time_s=np.zeros(0), pulse_width_us=np.zeros(0), pulse_row=np.zeros(0, int), t0_s=0.5)
    with pytest.warns(RecordingWarning, match=r"burst\.csv: trial 'burst' \(load\) has no stimulation"):
        trial, _ = import_trial(simple_raw(**none), T)
    assert trial.n_samples == 35 and not trial.pulse_width_us.any()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        trial, report = import_trial(simple_raw(protocol="imposed", **none), T)
    np.testing.assert_allclose(report.sample_time_s, 0.5 + 0.1 * np.arange(35))


def test_t0_must_lie_on_the_pulse_lattice():
    trial, report = import_trial(simple_raw(t0_s=0.7), T)
    assert report.sample_time_s[0] == pytest.approx(0.7) and trial.pulse_width_us[3] == 150
    with pytest.raises(InputError, match=r"t0_s = 0\.75 s is not a whole number of stimulus periods before the first pulse"):
        import_trial(simple_raw(t0_s=0.75), T)


def test_low_rate_recordings_are_interpolated():
    trial, report = import_trial(simple_raw(rate_hz=100.0), T)
    assert report.method == "interpolate" and report.cutoff_hz is None and report.angle_noise_deg is None
    np.testing.assert_allclose(trial.angle_deg, 90 + 5 * np.sin(np.pi * report.sample_time_s), atol=0.05)


# --------------------------------------------------------------------------- files and the command


def write_raw(folder, raws, *, events: bool) -> None:
    """A raw recording folder: recording.json and one CSV per trial, with a
    pulse_width_us column (`events` False) or a pulse-event file."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for r in raws:
        entry = {"name": r.name, "protocol": r.protocol, "file": f"{r.name}.csv"}
        if r.load is not None:
            entry["load"] = load_to_spec(r.load)
        cols = {"time_s": r.time_s, "angle_deg": r.angle_deg, "torque_Nm": r.torque_Nm}
        if events:
            entry["pulses"] = f"{r.name}_pulses.csv"
            lines = ["time_s,pulse_width_us"] + [
                f"{float(t)!r},{float(w)!r}" for t, w in zip(r.pulse_time_s, r.pulse_width_us, strict=True)
            ]
            (folder / entry["pulses"]).write_text("\n".join(lines) + "\n")
        else:  # each pulse on the row nearest its time
            pw = np.zeros(r.time_s.shape)
            pw[np.searchsorted(r.time_s, r.pulse_time_s - 5e-4)] = r.pulse_width_us
            cols["pulse_width_us"] = pw
        names = list(cols)
        lines = [",".join(names)] + [",".join(repr(float(cols[c][i])) for c in names) for i in range(r.time_s.shape[0])]
        (folder / entry["file"]).write_text("\n".join(lines) + "\n")
        entries.append(entry)
    (folder / "recording.json").write_text(json.dumps({"T_sp_s": T, "trials": entries}))


@pytest.mark.parametrize("events", [False, True], ids=["pulse column", "pulse events"])
def test_read_recording_reads_both_layouts(tmp_path, events):
    raw = simple_raw()
    write_raw(tmp_path / "raw", [raw, simple_raw(protocol="imposed", seed=1).replace(name="sine")], events=events)
    T_sp, raws = read_recording(tmp_path / "raw")
    assert T_sp == T and [r.name for r in raws] == ["burst", "sine"]
    np.testing.assert_allclose(raws[0].pulse_time_s, raw.pulse_time_s, atol=1e-12)
    np.testing.assert_array_equal(raws[0].angle_deg, raw.angle_deg)
    assert raws[0].load == load_from_spec(PAPER_LOADS[0]) and raws[1].load is None
    if events:
        assert raws[0].pulse_file.endswith("burst_pulses.csv") and list(raws[0].pulse_row) == list(range(1, 21))
    else:
        assert raws[0].pulse_file.endswith("burst.csv") and raws[0].pulse_row[0] == 1001  # t = 1.0 s


def test_read_recording_refuses_bad_files(tmp_path):
    folder = tmp_path / "raw"
    write_raw(folder, [simple_raw()], events=False)
    csv = folder / "burst.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:11] + ["0.01,90,,0"] + lines[12:]) + "\n")
    with pytest.raises(InputError, match=r"burst\.csv: row 11, column torque_Nm: empty or not a number"):
        read_recording(folder)
    csv.write_text("time_s,angle_deg,torque_Nm,pulse_width_us,emg\n0,1,2,3,4\n")
    with pytest.raises(InputError, match=r"unknown or repeated column\(s\) at position 5"):
        read_recording(folder)
    csv.write_text("\n".join(lines[:5] + ["0.004,90,0.1,-3"] + lines[6:]) + "\n")
    with pytest.raises(InputError, match=r"row 5 \(t = 0\.004 s\), column pulse_width_us: -3 is not a pulse width"):
        read_recording(folder)
    meta = json.loads((folder / "recording.json").read_text())
    meta["trials"][0]["t0_s"] = "soon"
    (folder / "recording.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"recording\.json: trials\[0\] \(burst\)\.t0_s: must be a number"):
        read_recording(folder)


def test_angle_noise_round_trips_through_the_experiment_folder(tmp_path):
    experiment, _ = import_recording([simple_raw()], T)
    assert experiment.angle_noise_deg == pytest.approx(0.01 * 0.328, rel=0.1)
    write_experiment(tmp_path / "exp", experiment)
    back = read_experiment(tmp_path / "exp")
    assert back.angle_noise_deg == experiment.angle_noise_deg
    np.testing.assert_array_equal(back.trials[0].angle_deg, experiment.trials[0].angle_deg)
    meta = json.loads((tmp_path / "exp" / "experiment.json").read_text())
    meta["angle_noise_deg"] = -1
    (tmp_path / "exp" / "experiment.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"experiment\.json: angle_noise_deg: must be >= 0"):
        read_experiment(tmp_path / "exp")


def test_import_command(tmp_path, capsys):
    raw_dir, out = tmp_path / "raw", tmp_path / "out"
    write_raw(raw_dir, [simple_raw()], events=False)
    assert main(["import", str(raw_dir), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "trial 'burst': 39 samples; local quadratic over +-10 ms (21 samples at 1000 Hz" in err
    experiment = read_experiment(out)
    assert json.loads((out / MANIFEST_NAME).read_text())["command"] == "import"
    direct, _ = import_recording(read_recording(raw_dir)[1], T)
    np.testing.assert_array_equal(experiment.trials[0].angle_deg, direct.trials[0].angle_deg)
    assert experiment.angle_noise_deg == direct.angle_noise_deg
    # its own earlier output is replaced; a folder it did not write is not
    assert main(["import", str(raw_dir), "--out", str(out), "--window-ms", "5", "--quiet"]) == 0
    assert read_experiment(out).angle_noise_deg > experiment.angle_noise_deg  # half the samples per window
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["import", str(raw_dir), "--out", str(mine)]) == 2
    assert "never replaces what it did not create" in capsys.readouterr().err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    # the input folder itself is never an output, not even with --force
    files = sorted(p.name for p in raw_dir.iterdir())
    assert main(["import", str(raw_dir), "--out", str(raw_dir), "--force"]) == 2
    assert "is the input" in capsys.readouterr().err and sorted(p.name for p in raw_dir.iterdir()) == files
    # bad options exit 2 with one line
    assert main(["import", str(raw_dir), "--out", str(tmp_path / "x"), "--window-ms", "-1"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("diffmuscle import: error: --window-ms")
    assert main(["import", str(raw_dir), "--out", str(tmp_path / "x"), "--tolerance-ms", "50"]) == 2
    assert "--tolerance-ms must be below half the stimulus period (50 ms), got 50" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_import_command_refuses_a_bad_recording_and_writes_nothing(tmp_path, capsys):
    raw_dir, out = tmp_path / "raw", tmp_path / "out"
    raw = simple_raw()
    write_raw(raw_dir, [raw.replace(pulse_time_s=_edit(raw.pulse_time_s, 7, 1.705))], events=True)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["import", str(raw_dir), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "burst_pulses.csv: row 8 (t = 1.705 s)" in err[0] and "Traceback" not in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing half-written
    write_raw(raw_dir, [raw.replace(pulse_time_s=np.delete(raw.pulse_time_s, 5), pulse_width_us=np.full(19, 150.0))], events=True)
    assert main(["import", str(raw_dir), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "diffmuscle import: warning: " in err and "1 pulse(s) missing between row 5 (t = 1.4 s)" in err


def test_a_trial_of_more_samples_than_allowed_is_refused_before_its_grid_is_built():
    # a day at 1 Hz, pulses at 10 s and 90000 s: the last is sample 899,990 (the fit's window does not fit:
    # interpolated), more than MAX_TRIAL_SAMPLES; named at the pulse that passes it
    t = np.arange(0.0, 1e5 + 1, 1.0)
    rng = np.random.default_rng(0)
    raw = simple_raw(
        time_s=t, angle_deg=90 + rng.standard_normal(t.size), torque_Nm=rng.standard_normal(t.size),
        pulse_time_s=np.array([10.0, 10.1, 90000.0]), pulse_width_us=np.full(3, 150.0), pulse_row=np.arange(3) + 1,
    )  # fmt: skip
    message = r"burst_pulses\.csv: row 3 \(t = 90000 s\): this pulse is sample 899990 of trial 'burst', more than the 500000"
    with pytest.raises(InputError, match=message):
        import_trial(raw, T)
    # without pulses, from t0_s: named at the recording's last row
    sparse = simple_raw(
        protocol="imposed", time_s=1e7 * np.arange(101), angle_deg=np.full(101, 90.0), torque_Nm=np.full(101, 0.1),
        pulse_time_s=np.zeros(0), pulse_width_us=np.zeros(0), pulse_row=np.zeros(0, int), t0_s=1e7,
    )  # fmt: skip
    message = r"burst\.csv: row 101 \(t = 1e\+09 s\): from t0_s = 1e\+07 s to the recording's end, trial 'burst' has 9800000001"
    with pytest.raises(InputError, match=message):
        import_trial(sparse, T)
    # at the limit itself, a trial imports: (MAX - 0.5) periods between t0_s and the end, less a row either side
    # (the window's reach when interpolating)
    span_s = (MAX_TRIAL_SAMPLES - 0.5) * T * 50 / 49
    trial, _ = import_trial(sparse.replace(time_s=np.linspace(0.0, span_s, 101), t0_s=span_s / 100), T)
    assert trial.n_samples == MAX_TRIAL_SAMPLES


def test_import_refuses_a_pulse_far_past_the_recording_and_writes_nothing(tmp_path, capsys):
    # pulses at 0.5, 0.6 and 5e8 s in a 4 s recording: a MemoryError built the grid before the end was checked
    raw_dir, out = tmp_path / "raw", tmp_path / "out"
    write_raw(raw_dir, [simple_raw(pulse_time_s=np.array([0.5, 0.6, 5e8]), pulse_width_us=np.full(3, 150.0))], events=True)
    assert main(["import", str(raw_dir), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    expected = (
        f"diffmuscle import: error: {raw_dir}: {raw_dir / 'burst_pulses.csv'}: row 3 (t = 5e+08 s): the last pulse lies 5e+08 s "
        f"beyond the recording's end ({raw_dir / 'burst.csv'}, t = 3.999 s)"
    )
    assert err.strip().splitlines() == [expected] and not out.exists()


def test_a_recording_too_short_for_one_sample_is_named(tmp_path):
    """A passive trial of 3 rows (3 ms) holds no sample with its window
    inside it: the grid's length came out negative and NumPy raised
    "negative dimensions are not allowed", naming nothing (an audit,
    2026-12-24)."""
    raw = simple_raw(protocol="imposed")
    short = raw.replace(
        time_s=raw.time_s[:3], angle_deg=raw.angle_deg[:3], torque_Nm=raw.torque_Nm[:3],
        pulse_time_s=np.zeros(0), pulse_width_us=np.zeros(0), pulse_row=np.zeros(0, int), t0_s=0.05,
    )  # fmt: skip
    with pytest.raises(InputError, match=r"trial 'burst': the recording \(0 \.\. 0\.002 s\) holds no sample .* too short"):
        import_recording([short], T)
