"""`control` on degenerate models (an audit, 2026-12-25): a K tuning whose step
test runs away at every K is said to be so and refused, not reported as an
overshoot of NaN with an rms; a stimulus period at which the default
reference never moves is refused, not scored rms 0."""

from __future__ import annotations

import json
import warnings

import equinox as eqx
import numpy as np
import pytest

from diffmuscle import SecondOrderLoad, io
from diffmuscle.cli import main
from diffmuscle.control import TuningWarning, tune

LOAD = "C=200,zeta=2,f_n=3,phi_nom=85"


def _strong(s: float = 1e4):
    """The shipped muscle with every torque `s` times larger (f_angle, M_p0,
    and C_p / s): on the same load its loop gain is `s` times larger."""
    p = io.shipped_params()
    return eqx.tree_at(
        lambda q: (q.f_angle.torque_Nm, q.passive.M_p0_Nm, q.passive.C_p_deg_per_Nm),
        p,
        (p.f_angle.torque_Nm * s, p.passive.M_p0_Nm * s, p.passive.C_p_deg_per_Nm / s),
    )


def test_a_step_test_that_diverges_at_every_K_is_not_an_overshoot():
    load = SecondOrderLoad.from_natural(200.0, 2.0, 3.0, 85.0)
    with pytest.warns(TuningWarning) as said:
        out = tune(_strong(), load, 0.10)
    assert bool(out.diverged) and not bool(out.reached)
    (w,) = said
    text = str(w.message)
    assert "diverges (its peak not finite or beyond a full turn) already at the smallest K" in text and "not tuned" in text
    assert "overshoots by nan" not in text
    with warnings.catch_warnings():
        warnings.simplefilter("error", TuningWarning)  # the unscaled muscle tunes
        base = tune(io.shipped_params(), load, 0.10)
    assert not bool(base.diverged) and np.isfinite(float(base.overshoot))


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_control_refuses_an_untuned_K(tmp_path, capsys):
    model = tmp_path / "strong.json"
    io.write_params(model, _strong())
    argv = ["control", "--model", str(model), "--load", LOAD, "--controller", "combined"]
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "Traceback" not in cap.err
    assert "diverged at every K" in cap.err and str(model) in cap.err and "--K" in cap.err
    assert "warning: K tuning: the 5 deg step test diverges" in cap.err
    # with a gain of the user's own it runs, and says K was not tuned
    assert main([*argv, "--K", "1e-6"]) == 0
    assert json.loads(capsys.readouterr().out)["K_bracketed"] is None


def test_control_says_whether_K_was_bracketed(tmp_path, capsys):
    model = tmp_path / "model.json"
    io.write_params(model, io.shipped_params())
    assert main(["control", "--model", str(model), "--load", LOAD, "--controller", "pid"]) == 0
    assert json.loads(capsys.readouterr().out)["K_bracketed"] is True


@pytest.mark.filterwarnings("default")
def test_control_refuses_a_default_reference_that_never_moves(tmp_path, capsys):
    """At T_sp = 10 s the paper-like reference (its ramps 2.5 s) is sampled
    at rest only: it scored rms 2e-11 beside a tuning that never reached."""
    model = tmp_path / "slow.json"
    io.write_params(model, eqx.tree_at(lambda q: q.T_sp_s, io.shipped_params(), np.float64(10.0)))
    assert main(["control", "--model", str(model), "--load", LOAD, "--controller", "combined"]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "Traceback" not in cap.err
    assert "T_sp_s = 10 s" in cap.err and "never leaves the rest angle" in cap.err and "--reference" in cap.err
