"""`diffmuscle control`: the printed figures equal the library's closed loop; bad input exits 2 and writes nothing."""

import csv
import json

import numpy as np
import pytest

from diffmuscle import ContinuousPlant, SecondOrderLoad, io
from diffmuscle.cli import main
from diffmuscle.control import build_controller, closed_loop, paper_reference

LOAD = "C=200,zeta=2,f_n=1,phi_nom=95"


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("control") / "model.json"
    io.write_params(path, io.shipped_params())
    return path


def _run_pid(model_path, load, out):
    """`diffmuscle control` with a fixed-gain PID; returns the exit status."""
    args = ["control", "--model", str(model_path), "--load", load, "--controller", "pid", "--K", "0.02", "--out", str(out)]
    return main(args)


def test_control_cli_matches_the_library(model_path, tmp_path, capsys):
    out = tmp_path / "trial"
    assert _run_pid(model_path, LOAD, out) == 0
    summary = json.loads(capsys.readouterr().out)
    params = io.shipped_params()
    load = SecondOrderLoad.from_natural(200.0, 2.0, 1.0, 95.0)
    r = paper_reference(float(ContinuousPlant().rest_angle_deg(params, load)))
    want = closed_loop(build_controller("pid", params, load, r, K=0.02), params, load, r)
    assert summary["rms_deg"] == pytest.approx(float(want.rms_deg), rel=1e-12)
    assert summary["K"] == pytest.approx(0.02)
    with open(out / "trial.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == r.shape[0]
    np.testing.assert_allclose([float(row["angle_deg"]) for row in rows], np.asarray(want.angle_deg), rtol=0, atol=1e-12)
    np.testing.assert_allclose([float(row["reference_deg"]) for row in rows], np.asarray(r), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "load, message",
    [
        ("C=200,zeta=0,f_n=1,phi_nom=95", "zeta"),
        ("C=-5,zeta=1,f_n=1,phi_nom=95", "C"),
        ("C=200,zeta=1", "phi_nom"),
    ],
)
def test_control_cli_refuses_bad_loads(model_path, tmp_path, capsys, load, message):
    out = tmp_path / "trial"
    assert _run_pid(model_path, load, out) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "load, message",
    [
        ("C=200,C=300,zeta=2,f_n=3,phi_nom=85", "--load: C is given twice"),
        ("C=200,zeta=2,f_n=3,phi_nom=85,transform=impulse,transform=gain_matched", "--load: transform is given twice"),
    ],
)
def test_a_repeated_load_key_is_refused(tmp_path, capsys, load, message):
    """A key given twice in --load was taken at its last value, exit 0 (an audit, 2026-12-24)."""
    from diffmuscle.commands.control import parse_load

    with pytest.raises(io.InputError, match=message):
        parse_load(load)
    model = tmp_path / "m.json"
    io.write_params(model, io.shipped_params())
    assert main(["control", "--model", str(model), "--load", load, "--controller", "pid", "--K", "0.02"]) == 2
    assert message in capsys.readouterr().err


def test_a_load_the_discrete_plant_cannot_rest_with_is_named(tmp_path, capsys):
    """A load so stiff and fast that its discretisation overflows gave the
    discrete plant a NaN rest angle, reported as "reference: contains NaN"
    though no reference was given (an audit, 2026-12-24); the continuous
    plant runs it."""
    model = tmp_path / "m.json"
    io.write_params(model, io.shipped_params())
    load = "C=1e-3,zeta=1000,f_n=1000,phi_nom=85"
    argv = ["control", "--model", str(model), "--load", load, "--controller", "pid", "--K", "0.02"]
    assert main([*argv, "--plant-kind", "discrete"]) == 2
    err = capsys.readouterr().err
    assert f"--load {load}: the discrete plant has no finite rest angle" in err and "reference" not in err
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["rms_deg"] >= 0


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_a_reference_outside_f_angle_is_warned_once(model_path, capsys):
    """The range warning came twice, checked for the model and again for the plant, with the same text
    (an audit, 2026-12-25): the CLI prints a warning's line once."""
    load = "C=200,zeta=2,f_n=3,phi_nom=9999"
    assert main(["control", "--model", str(model_path), "--load", load, "--controller", "compensator"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "outside f_angle's knots" in line]
    assert len(lines) == 1 and lines[0].startswith("diffmuscle control: warning: reference: spans ")
