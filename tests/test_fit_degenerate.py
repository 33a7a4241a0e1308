"""`diffmuscle fit` on degenerate experiments (the audit of degenerate
inputs): a clear refusal (exit 2, nothing written, no traceback) or a
parameter file its own readers accept, never a file that `simulate`,
`control` or `fit --init` refuse."""

from __future__ import annotations

import dataclasses
import types
import warnings

import numpy as np
import pytest

from diffmuscle import cli
from diffmuscle.identify import classical as C
from diffmuscle.identify import fit as F
from diffmuscle.io import InputError, params_from_dict, params_to_dict, shipped_params, write_experiment
from diffmuscle.params import Dynamic
from diffmuscle.protocols import identification_experiment


@pytest.fixture(scope="module")
def cat():
    return shipped_params("cat_soleus_default")


@pytest.fixture(scope="module")
def base(cat):
    """The identification experiment of the audit's base (cat_soleus_default, 0.05 deg and 1 % noise)."""
    return identification_experiment(cat, noise_angle_deg=0.05, noise_torque_frac=0.01)


def _torque(ex, fn):
    """`ex` with every trial's torque replaced by ``fn(torque, trial_index)``."""
    return dataclasses.replace(ex, trials=tuple(t.replace(torque_Nm=fn(t.torque_Nm, i)) for i, t in enumerate(ex.trials)))


def _negative(ex):
    return _torque(ex, lambda tq, i: -np.abs(tq) - 0.5)


def _noise(ex):
    return _torque(ex, lambda tq, i: np.random.default_rng(i).normal(0.0, 1.0, tq.shape))


def _readable(params):
    """The parameter set through the parameter-file reader's own validation."""
    return params_from_dict(params_to_dict(params), "test")


# --------------------------------------------------------------------------- step 1: recruitment


@pytest.mark.parametrize("mutate", [_negative, _noise], ids=["torque_negative", "torque_noise"])
def test_trains_without_a_torque_rise_are_refused_naming_them(base, mutate):
    # torque_negative: a monotone fit pools every train below 0 (was an IndexError on the empty
    # saturated set); torque_noise: the rise is within the noise (were decreasing knots 200, 50 us)
    with pytest.raises(InputError, match=r"isometric trains 'iso_train_\d+us'.*no train produces torque above"):
        C.classical_fit(mutate(base), allow_missing=True)


def test_recruitment_knots_increase_when_one_train_falls_out_of_order(base):
    # the widest train weaker than the one before it: pooled, the curve still reaches u = 1
    names = [t.name for t in base.trials if t.name.startswith("iso_train")]
    widest = names[-1]
    ex = dataclasses.replace(
        base,
        trials=tuple(
            t.replace(torque_Nm=t.torque_Nm[0] + 0.8 * (t.torque_Nm - t.torque_Nm[0])) if t.name == widest else t
            for t in base.trials
        ),
    )
    trains = [t for t in ex.trials if t.name in names]
    rec, _ = C.recruitment_from_trains(trains, ex.T_sp_s)
    assert np.all(np.diff(np.asarray(rec.pulse_width_us)) > 0)
    assert float(rec.u[-1]) == 1.0


@pytest.mark.parametrize("method", ["classical", "gradient"])
def test_cli_torque_negative_exits_2_and_writes_nothing(base, tmp_path, capsys, method):
    folder = tmp_path / "torque_negative"
    write_experiment(folder, _negative(base))
    out = tmp_path / "f.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--method", method, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "no train produces torque above its rest torque" in err
    assert "'iso_train_050us'" in err or "iso_train_" in err
    assert not out.exists()


# --------------------------------------------------------------------------- h2, h3 beyond the readers' limits


def _with_two_line_regression(monkeypatch, h3):
    real = C.two_line_regression

    def fake(v, Ma, D):
        h1, h2, _, brk = real(v, Ma, D)
        return h1, h2, h3, brk

    monkeypatch.setattr(C, "two_line_regression", fake)


def test_dynamic_start_leaves_out_an_h3_the_readers_refuse(base, monkeypatch):
    # one load trial gave h3 = -149 s/deg, "kept for reference", and a file simulate refused
    _with_two_line_regression(monkeypatch, -149.3)
    res = C.classical_fit(base, velocity="dynamic", allow_missing=True)
    assert res.params.f_velocity.h3_s_per_deg is None
    assert any("h3: the two-line regression gave -149.3" in n for n in res.notes)
    _readable(res.params)


def test_two_line_start_refuses_an_h3_beyond_the_limit_naming_the_trials(base, monkeypatch):
    _with_two_line_regression(monkeypatch, 280.0)
    with pytest.raises(InputError, match=r"f_velocity\.h3_s_per_deg: .*'ramp_short_\w+'.*280 s/deg, beyond the \+-10"):
        C.classical_fit(base, velocity="two_line", allow_missing=True)


# --------------------------------------------------------------------------- the guard before writing


@pytest.fixture(scope="module")
def folder(base, tmp_path_factory):
    d = tmp_path_factory.mktemp("deg") / "exp"
    write_experiment(d, base)
    return d


def _bad_h3(cat):
    fv = cat.f_velocity
    return dataclasses.replace(cat, f_velocity=Dynamic(fv.h1, fv.h2_s_per_deg, fv.tau_s, fv.thr_deg_per_s, -149.3))


def test_guard_refuses_a_gradient_result_its_readers_refuse(cat, folder, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(F, "fit_many", lambda experiments, *a, **k: [types.SimpleNamespace(params=_bad_h3(cat))])
    out = tmp_path / "f.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "f_velocity.h3_s_per_deg" in err and "-149.3" in err and "do not identify" in err and "--free" in err
    assert "Traceback" not in err
    assert not out.exists()


def test_guard_refuses_a_classical_result_its_readers_refuse(cat, folder, tmp_path, capsys, monkeypatch):
    real = C.classical_fit

    def bad(*a, **k):
        return dataclasses.replace(real(*a, **k), params=_bad_h3(cat))

    monkeypatch.setattr(C, "classical_fit", bad)
    out = tmp_path / "f.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--method", "classical", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "f_velocity.h3_s_per_deg" in err and "-149.3" in err and "nothing written" in err
    assert not out.exists()


# --------------------------------------------------------------------------- an unconverged fit says so


def test_unconverged_stop_on_ftol_prints_not_converged(cat, folder, tmp_path, capsys, monkeypatch):
    # a two-line fit stopped on ftol with a large gradient: converged False, exit 1, and a message
    # that read like a converged run's
    msg = "stopped: relative loss decrease below ftol 1e-13 (gradient norm 4.76e-05)"
    result = types.SimpleNamespace(
        params=cat,
        converged=False,
        message=msg,
        standard_errors={},
        thr_interval_deg_per_s=None,
        angle_noise_deg=None,
        loss=0.05,
        iterations=468,
        warnings=(),
        fit_block=lambda: {"method": "gradient", "converged": False, "message": msg},
    )
    monkeypatch.setattr(F, "fit_many", lambda experiments, *a, **k: [result])
    out = tmp_path / "f.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--quiet"]) == 1
    stdout = capsys.readouterr().out
    assert f"not converged: {msg}" in stdout and "gradient still far above" in stdout
    assert out.exists()


# --------------------------------------------------------------------------- the passive step names every trial it used


def test_passive_refusal_names_the_rest_trials_it_pooled(base):
    # ramps reversed in time: their rest samples, pooled with the sinusoid's, made the slope
    # positive, and the message blamed only the untouched 'passive_sine'
    ex = dataclasses.replace(
        base,
        trials=tuple(
            t.replace(angle_deg=t.angle_deg[::-1].copy(), torque_Nm=t.torque_Nm[::-1].copy()) if t.name.startswith("ramp") else t
            for t in base.trials
        ),
    )
    with pytest.raises(InputError, match=r"passive sinusoid 'passive_sine' and the rest samples .*'ramp_short_3dps'") as e:
        C.classical_fit(ex, allow_missing=True)
    assert "the sinusoid alone gives -" in str(e.value)


# --------------------------------------------------------------------------- one pulse width for every trial


def _one_width(ex, width=120.0):
    return dataclasses.replace(
        ex,
        trials=tuple(
            t if t.pulse_width_us is None else t.replace(pulse_width_us=np.where(t.pulse_width_us > 0, width, 0.0))
            for t in ex.trials
        ),
    )


def test_one_shared_pulse_width_is_said_not_missing_trains(base, tmp_path, capsys):
    # the warning said the experiment "lacks ... isometric trains, loaded trains" though they were there at 120 us
    res = C.classical_fit(_one_width(base), allow_missing=True)
    assert "trains" not in res.missing and "loaded_trains" not in res.missing
    assert any("shares one pulse width (120 us), so the recruitment curve is not identified" in n for n in res.notes)
    folder = tmp_path / "pw_equal"
    write_experiment(folder, _one_width(base))
    with warnings.catch_warnings():
        warnings.simplefilter("default")  # printed by the command, not raised (pytest's filter is "error")
        assert cli.main(["fit", str(folder), "--out", str(tmp_path / "f.json"), "--method", "classical", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "shares one pulse width (120 us)" in err and "lacks" not in err
    # with the notes printed, the sentence is said once (it was a warning and a note)
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        assert cli.main(["fit", str(folder), "--out", str(tmp_path / "g.json"), "--method", "classical"]) == 0
    err = capsys.readouterr().err
    assert err.count("shares one pulse width (120 us)") == 1, err
    assert "note: recruitment: no isometric trains; linear from 30 us (u = 0) to 120 us (u = 1)" in err  # other notes stay


def test_a_trial_copied_under_new_names_is_warned(base, tmp_path, capsys):
    # two exact copies of a load trial counted its samples three times, without a word
    from diffmuscle.identify.checks import duplicated_trials_problem

    assert duplicated_trials_problem(base) is None
    load = next(i for i, t in enumerate(base.trials) if t.protocol == "load")
    copies = tuple(dataclasses.replace(base.trials[load], name=f"copy{k}", file=f"copy{k}.csv") for k in (1, 2))
    doubled = dataclasses.replace(base, trials=base.trials + copies)
    said = duplicated_trials_problem(doubled)
    name = base.trials[load].name
    assert said.startswith("2 trial(s) are exact copies") and f"'copy1' of {name!r}, 'copy2' of {name!r}" in said
    # noise-free trials can coincide (the first samples of an isometric burst and train): not checked
    clean = identification_experiment(shipped_params("cat_soleus_default"))
    assert (
        duplicated_trials_problem(
            dataclasses.replace(clean, trials=clean.trials + (clean.trials[load].replace(name="c", file="c.csv"),))
        )
        is None
    )
    # a repetition with its own noise is not a copy
    noisy = base.trials[load].replace(angle_deg=base.trials[load].angle_deg + 1e-12)
    assert (
        duplicated_trials_problem(dataclasses.replace(base, trials=(*base.trials, noisy.replace(name="rep", file="rep.csv"))))
        is None
    )
    folder = tmp_path / "dup"
    write_experiment(folder, doubled)
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        assert cli.main(["fit", str(folder), "--out", str(tmp_path / "f.json"), "--method", "classical", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "exact copies of an earlier one" in err
