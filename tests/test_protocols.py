"""Synthetic protocols: shapes, closed-form torques, the teacher-forced load
trials, noise statistics and the `diffmuscle synth` command."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import FA_ANG, FA_TQ, RC_PW, RC_U, compiled_names, make_params

from diffmuscle import SecondOrderLoad, simulate_imposed, simulate_load
from diffmuscle.cli import main
from diffmuscle.experiment import load_from_spec
from diffmuscle.io import read_experiment, write_params
from diffmuscle.plant import ContinuousPlant
from diffmuscle.protocols import (
    DEFAULT_RAMP_VELOCITIES,
    DEFAULT_U_LEVELS,
    PAPER_LOADS,
    identification_experiment,
    isokinetic_ramp,
    loaded_train,
    max_isometric_torque_Nm,
)

T = 0.1
H1, H2, TAU, THR = 0.7, 0.002, 1.0, 8.0  # make_params("dynamic")
M_P0, C_P = 0.05, 1000.0


def f_angle(phi):
    return np.interp(phi, FA_ANG, FA_TQ)


def by_prefix(exp, prefix):
    return [t for t in exp.trials if t.name.startswith(prefix)]


def test_protocol_set_shapes(exp):
    trains, bursts = by_prefix(exp, "iso_train_"), by_prefix(exp, "iso_burst_")
    ramps, lbursts, ltrains = by_prefix(exp, "ramp_"), by_prefix(exp, "load_burst_"), by_prefix(exp, "load_train_")
    assert [float(t.pulse_width_us.max()) for t in trains] == pytest.approx(np.linspace(50.0, 200.0, 7), abs=1e-12)
    assert all(t.protocol == "isometric" and np.all(t.angle_deg == 90.0) for t in trains)
    assert [float(t.angle_deg[0]) for t in bursts] == [80.0, 90.0, 100.0, 110.0, 120.0, 130.0]
    assert all(float(t.pulse_width_us.max()) == 200.0 for t in bursts)
    assert len(ramps) == len(DEFAULT_RAMP_VELOCITIES) and len(lbursts) == len(PAPER_LOADS)
    assert len(ltrains) == len(DEFAULT_U_LEVELS)
    for t in exp.trials:
        np.testing.assert_array_equal(t.t_s, np.arange(t.n_samples) * T)
        assert t.pulse_width_us is not None and t.u is None
    # Trains and bursts: 1 s rest, 5 s stimulation, 1 s rest.
    for t in trains[1:] + bursts:
        assert t.n_samples == 70
        np.testing.assert_array_equal(np.nonzero(t.pulse_width_us > 0)[0], np.arange(10, 60))
    # Loaded bursts: 1 s rest, 5 s maximal stimulation, 1.5 s rest, on the continuous plant.
    for t in lbursts:
        assert t.n_samples == 75 and t.plant == ContinuousPlant(10)
        np.testing.assert_array_equal(t.pulse_width_us, np.r_[np.zeros(10), np.full(50, 200.0), np.zeros(15)])
    # Loaded trains: the truth's recruitment is the stated level during the train.
    u = np.array([np.interp(t.pulse_width_us[30], RC_PW, RC_U) for t in ltrains])
    np.testing.assert_allclose(u, DEFAULT_U_LEVELS, atol=1e-12)
    assert all(t.load == load_from_spec(PAPER_LOADS[0]) for t in ltrains)
    total = sum(t.n_samples for t in exp.trials)
    assert 2000 <= total <= 15000


def test_isometric_steady_torque_closed_form(exp):
    # At steady state A = u, fv = 1: M = u*f_angle(phi) + M_p0 - phi/C_p.
    for t in by_prefix(exp, "iso_"):
        pw = float(t.pulse_width_us.max())
        u = np.interp(pw, RC_PW, RC_U)
        phi = float(t.angle_deg[0])
        assert t.torque_Nm[59] == pytest.approx(u * f_angle(phi) + M_P0 - phi / C_P, abs=1e-12)
        np.testing.assert_allclose(t.torque_Nm[:11], M_P0 - phi / C_P, atol=1e-15)


def test_passive_sinusoid_closed_form(exp):
    t = exp.trial("passive_sine")
    assert t.protocol == "imposed" and t.n_samples == 100 and np.all(t.pulse_width_us == 0)
    tk = np.arange(100) * T
    np.testing.assert_allclose(t.angle_deg, 105.0 + 15.0 * np.sin(np.pi * tk), atol=1e-12)
    np.testing.assert_allclose(t.torque_Nm, M_P0 - t.angle_deg / C_P, atol=1e-15)


@pytest.mark.parametrize("v", [6.0, 20.0, -10.0])
def test_isokinetic_ramp_closed_form(truth, v):
    t = isokinetic_ramp(truth, v)
    vel = np.diff(t.angle_deg) / T
    ramp = np.nonzero(np.abs(vel - v) < 1e-9)[0] + 1
    n_r = int(round(30.0 / (abs(v) * T)))
    assert ramp.size == min(n_r, 30)
    assert ramp[0] == 25  # 0.5 s rest + 2 s isometric stimulation
    assert np.all(t.pulse_width_us[5 : ramp[-1] + 21] == 200.0)  # stimulated through the 2 s hold
    phi = t.angle_deg[ramp]
    assert phi.min() >= 90.0 - 1e-9 and phi.max() <= 90.0 + 30.0 + 1e-9
    fv = H1 - H2 * v if v > THR else 1.0  # lengthening and slow ramps: s = inf, fv = 1
    np.testing.assert_allclose(t.torque_Nm[ramp], f_angle(phi) * fv + M_P0 - phi / C_P, atol=1e-12)
    if v > THR:
        # The slow rise after the ramp: fv = 1 - (1-h1)*exp(-s/tau), s from the ramp's end.
        hold = np.arange(ramp[-1] + 1, ramp[-1] + 21)
        s = (hold - ramp[-1]) * T
        phi_end = t.angle_deg[ramp[-1]]
        expect = f_angle(phi_end) * (1 - (1 - H1) * np.exp(-s / TAU)) + M_P0 - phi_end / C_P
        np.testing.assert_allclose(t.torque_Nm[hold], expect, atol=1e-12)


def test_paper_loads_cover_table_IA(truth):
    C = [d["C_deg_per_Nm"] for d in PAPER_LOADS]
    assert min(C) == 100.0 and max(C) == 400.0
    assert {d["zeta"] for d in PAPER_LOADS} == {1.0, 2.0}
    assert min(d["f_n_hz"] for d in PAPER_LOADS) == 1.0 and max(d["f_n_hz"] for d in PAPER_LOADS) == 4.0
    # With cat_soleus_default's passive (M_p0 0.034, C_p 2000) the rest angle is 85 deg.
    for d in PAPER_LOADS:
        rest = (d["phi_nom_deg"] + d["C_deg_per_Nm"] * 0.034) / (1 + d["C_deg_per_Nm"] / 2000.0)
        assert rest == pytest.approx(85.0, abs=1e-9)
        assert FA_ANG[0] < rest < FA_ANG[-1]


def test_load_trials_teacher_forced(truth, exp):
    for t in by_prefix(exp, "load_"):
        load = t.load
        C = float(load.C_deg_per_Nm)
        # Starts at the continuous load's rest angle (gain C), closed form.
        rest = (float(load.phi_nom_deg) + C * M_P0) / (1 + C / C_P)
        np.testing.assert_allclose(t.angle_deg[:11], rest, atol=1e-12)
        assert t.angle_deg.max() > rest + 5.0
        u = truth.recruitment(t.pulse_width_us)
        # The recorded angle is the continuous plant's (unpadded run) ...
        plant = simulate_load(truth, load, u, ContinuousPlant(10))
        np.testing.assert_allclose(t.angle_deg, np.asarray(plant.angle_deg), atol=1e-12)
        # ... and the torque the model's, from that angle (imposed protocol).
        model = simulate_imposed(truth, t.angle_deg, u)
        np.testing.assert_allclose(t.torque_Nm, np.asarray(model.torque_Nm), atol=1e-12)


def test_torque_source_plant(truth):
    spec = PAPER_LOADS[1]
    tm = loaded_train(truth, spec, 0.5, torque_source="model")
    tp = loaded_train(truth, spec, 0.5, torque_source="plant")
    np.testing.assert_array_equal(tm.angle_deg, tp.angle_deg)
    load = SecondOrderLoad.from_natural(spec["C_deg_per_Nm"], spec["zeta"], spec["f_n_hz"], spec["phi_nom_deg"])
    plant = simulate_load(truth, load, truth.recruitment(tp.pulse_width_us), ContinuousPlant(10))
    np.testing.assert_allclose(tp.torque_Nm, np.asarray(plant.torque_Nm), atol=1e-12)
    # At the train's end the joint is still: both torques agree there, not during the rise.
    assert abs(tp.torque_Nm[59] - tm.torque_Nm[59]) < 1e-4
    assert np.max(np.abs(tp.torque_Nm - tm.torque_Nm)) > 1e-3
    with pytest.raises(ValueError, match="torque_source"):
        loaded_train(truth, spec, 0.5, torque_source="bogus")


def test_noise_statistics_at_a_seed(truth, exp):
    noisy = identification_experiment(truth, noise_angle_deg=0.05, noise_torque_frac=0.02, seed=7)
    again = identification_experiment(truth, noise_angle_deg=0.05, noise_torque_frac=0.02, seed=7)
    other = identification_experiment(truth, noise_angle_deg=0.05, noise_torque_frac=0.02, seed=8)
    sd_t = 0.02 * 0.25
    assert max_isometric_torque_Nm(truth) == 0.25
    rng = np.random.default_rng(7)
    da, dt = [], []
    for t0, t1, t2, t3 in zip(exp.trials, noisy.trials, again.trials, other.trials, strict=True):
        np.testing.assert_array_equal(t1.torque_Nm, t2.torque_Nm)
        assert not np.array_equal(t1.torque_Nm, t3.torque_Nm)
        # The documented order of draws: angle noise (load trials), then torque noise.
        if t0.protocol == "load":
            np.testing.assert_allclose(t1.angle_deg - t0.angle_deg, rng.normal(0, 0.05, t0.n_samples), atol=1e-12)
            da.append(t1.angle_deg - t0.angle_deg)
        else:
            np.testing.assert_array_equal(t1.angle_deg, t0.angle_deg)  # imposed angles are exact
        np.testing.assert_allclose(t1.torque_Nm - t0.torque_Nm, rng.normal(0, sd_t, t0.n_samples), atol=1e-12)
        dt.append(t1.torque_Nm - t0.torque_Nm)
    da, dt = np.concatenate(da), np.concatenate(dt)
    # ~900 and ~3000 draws: the sample sd is within 3 standard errors (sd/sqrt(2n)).
    assert np.std(da) == pytest.approx(0.05, rel=3 / np.sqrt(2 * da.size))
    assert np.std(dt) == pytest.approx(sd_t, rel=3 / np.sqrt(2 * dt.size))
    assert abs(np.mean(dt)) < 3 * sd_t / np.sqrt(dt.size)


def test_synth_cli_round_trip(tmp_path, truth, capsys):
    pfile = tmp_path / "truth.json"
    write_params(pfile, truth)
    out = tmp_path / "exp"
    rc = main(["synth", "--truth", str(pfile), "--out", str(out), "--noise-torque-frac", "0.01", "--seed", "3"])
    assert rc == 0
    assert "wrote 34 trials" in capsys.readouterr().err
    back = read_experiment(out, T_sp_s=0.1)
    ref = identification_experiment(truth, noise_torque_frac=0.01, seed=3)
    assert [t.name for t in back.trials] == [t.name for t in ref.trials]
    for b, r in zip(back.trials, ref.trials, strict=True):
        assert b.protocol == r.protocol and b.load == r.load and b.plant == r.plant
        assert b.u is None  # pulse widths, not u, in the CSVs
        np.testing.assert_array_equal(b.pulse_width_us, r.pulse_width_us)
        np.testing.assert_array_equal(b.angle_deg, r.angle_deg)
        np.testing.assert_array_equal(b.torque_Nm, r.torque_Nm)
    header = (out / "iso_train_050us.csv").read_text().splitlines()[0]
    assert header == "t_s,pulse_width_us,angle_deg,torque_Nm"


def test_synth_cli_bad_input(tmp_path, capsys):
    assert main(["synth", "--truth", "cat_soleus_default", "--out", str(tmp_path / "x"), "--noise-angle-deg", "-1"]) == 2
    assert "--noise-angle-deg" in capsys.readouterr().err
    assert main(["synth", "--truth", "no_such_set", "--out", str(tmp_path / "x")]) == 2
    assert "no_such_set" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_no_recompilation_for_new_values(exp):
    # Trials are padded to shared lengths and parameters are array leaves: a
    # truth with other values (same shapes) reuses every compiled scan.
    import logging

    import jax

    messages = []

    class Collect(logging.Handler):
        def emit(self, record):
            messages.append(record.getMessage())

    handler = Collect()
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles(True):
            other = identification_experiment(make_params("dynamic", a=0.3, h2=0.001))
    finally:
        logging.getLogger("jax").removeHandler(handler)
    assert [m for m in messages if m.startswith("Compiling")] == []
    assert len(other.trials) == len(exp.trials)
    ramp = other.trial("ramp_short_20dps")  # first ramp sample 25, at 92 deg, fv = h1 - h2*v with the new h2
    assert ramp.torque_Nm[25] == pytest.approx(f_angle(92.0) * (0.7 - 0.001 * 20.0) + M_P0 - 92.0 / C_P, abs=1e-9)


def test_the_protocol_compiles_only_its_own_programs():
    """Synthesising a family truth's identification experiment from empty
    caches compiles diffmuscle's jitted programs only: no eager JAX
    operation (indexing, arithmetic, ``jnp.asarray``'s ``stage``), each of
    which is a compilation of its own per shape (a first `reproduce` had
    some fifty). The loads' own arithmetic (`NaturalLoad`) is the one
    exception, two programs."""
    from diffmuscle.protocols import identification_experiment
    from diffmuscle.truths import truth_family

    truth = truth_family(5, seed=2)[1]
    with compiled_names() as names:
        exp = identification_experiment(truth)
    assert len(exp.trials) > 20
    own = {"_simulate_imposed", "_simulate_load", "_recruitment_u", "_recruitment_pw"}
    assert own & set(names) == own
    assert sorted(n for n in names if n not in own) == ["multiply", "true_divide"]
