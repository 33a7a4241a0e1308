"""Hostile and unusual input (issue 12, "No NaN, no inf, no traceback"): every
case exits 2 with a message naming the file, trial, field or key, or reads
cleanly; nothing non-finite is written. Library readers are called directly
where no command is needed; a few commands run in-process (`cli.main`), and
two in a subprocess, for the traceback-free exit and `--version`."""

import json
import os
import subprocess
import sys
import warnings
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

from diffmuscle import cli, io
from diffmuscle.experiment import non_finite_samples, simulate_trial
from diffmuscle.identify.checks import recruitment_knots_problem

FITS = Path(__file__).resolve().parent.parent / "fits"
PARAMS = {k: v for k, v in json.loads((FITS / "cat_soleus_default.json").read_text()).items() if k != "fit"}
T = 0.1
N = 100  # samples per trial: enough for the discrete model with C_p at its floor to overflow
LOAD = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 86.7}


def _csv(pw, angle) -> str:
    lines = ["t_s,pulse_width_us,angle_deg,torque_Nm"]
    lines += [f"{k * T!r},{float(p)!r},{float(a)!r},0.0" for k, (p, a) in enumerate(zip(pw, angle, strict=True))]
    return "\n".join(lines) + "\n"


def _trials():
    return [
        {"name": "iso", "protocol": "isometric", "file": "iso.csv"},
        {"name": "load1", "protocol": "load", "file": "load1.csv", "load": dict(LOAD)},
    ]


@pytest.fixture
def folder(tmp_path) -> Path:
    """An experiment: an isometric staircase of pulse widths 50 .. 200 us and
    a loaded burst (discrete plant, the default), N samples each."""
    d = tmp_path / "exp"
    d.mkdir()
    iso_pw = np.repeat([0.0, 50.0, 100.0, 150.0, 200.0], N // 5)
    (d / "iso.csv").write_text(_csv(iso_pw, np.full(N, 100.0)))
    burst = np.where((np.arange(N) >= 5) & (np.arange(N) < 20), 150.0, 0.0)
    (d / "load1.csv").write_text(_csv(burst, np.full(N, 86.0)))
    (d / "experiment.json").write_text(json.dumps({"T_sp_s": T, "trials": _trials()}))
    return d


def _params_file(tmp_path, edit=None, name="p.json") -> Path:
    d = json.loads(json.dumps(PARAMS))
    if edit:
        edit(d)
    path = tmp_path / name
    path.write_text(json.dumps(d))
    return path


def _refused(fn, *args, **kw) -> str:
    with pytest.raises(io.InputError) as e:
        fn(*args, **kw)
    return str(e.value)


def _set_trials(folder, edit):
    d = json.loads((folder / "experiment.json").read_text())
    edit(d["trials"])
    (folder / "experiment.json").write_text(json.dumps(d))


# --------------------------------------------------------------------------- absurd values


@pytest.mark.parametrize(
    "edit,field",
    [
        (lambda d: d["passive"].update(C_p_deg_per_Nm=1e-310), "passive.C_p_deg_per_Nm: must be >= 0.001"),
        (lambda d: d["f_angle"]["torque_Nm"].__setitem__(2, 1e308), "f_angle.torque_Nm[2]: must be <= 10000"),
        (lambda d: d["f_angle"]["angle_deg"].__setitem__(0, -1e300), "f_angle.angle_deg[0]: must lie in [-10000, 10000]"),
        (lambda d: d["recruitment"]["pulse_width_us"].__setitem__(6, 1e9), "recruitment.pulse_width_us[6]: must be <= 100000"),
        (lambda d: d["passive"].update(M_p0_Nm=10**400), "passive.M_p0_Nm: must be finite"),
        (lambda d: d["f_velocity"].update(h2_s_per_deg=-1e308), "f_velocity.h2_s_per_deg: must be >= -10"),
        (lambda d: d.update(T_sp_s=1e-9), "T_sp_s: must be >= 0.0001"),
    ],
)
def test_absurd_parameter_values_are_refused_on_reading(tmp_path, edit, field):
    path = _params_file(tmp_path, edit)
    msg = _refused(io.read_params, path)
    assert str(path) in msg and field in msg


def test_absurd_trial_values_and_loads_are_refused_naming_trial_and_row(folder):
    lines = (folder / "iso.csv").read_text().splitlines()
    lines[3] = "0.2,50.0,1e308,0.0"
    (folder / "iso.csv").write_text("\n".join(lines) + "\n")
    msg = _refused(io.read_experiment, folder)
    assert "trial 'iso'" in msg and "line 4" in msg and "angle_deg" in msg
    (folder / "iso.csv").write_text("\n".join(lines[:3] + ["0.2,50.0,100.0,0.0"] + lines[4:]) + "\n")
    _set_trials(folder, lambda ts: ts[1]["load"].update(C_deg_per_Nm=1e-310))
    msg = _refused(io.read_experiment, folder)
    assert "trials[1] (load1).load.C_deg_per_Nm: must be >= 0.001" in msg


def test_too_many_knots_are_refused(tmp_path):
    def edit(d):
        d["f_angle"] = {"angle_deg": list(range(io.MAX_KNOTS + 1)), "torque_Nm": [0.2] * (io.MAX_KNOTS + 1)}

    path = _params_file(tmp_path, edit)
    msg = _refused(io.read_params, path)
    assert "f_angle.angle_deg" in msg and f"{io.MAX_KNOTS + 1} knots, more than the {io.MAX_KNOTS}" in msg


def test_files_beyond_the_size_limits_are_refused_before_parsing(tmp_path, folder):
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(io.MAX_JSON_BYTES + 1)  # sparse: nothing is written, and nothing should be read
    msg = _refused(io.read_params, big)
    assert str(big) in msg and f"more than the {io.MAX_JSON_BYTES} bytes" in msg
    with open(folder / "iso.csv", "wb") as f:
        f.truncate(io.MAX_CSV_BYTES + 1)
    msg = _refused(io.read_experiment, folder)
    assert "trials[0] (iso)" in msg and f"more than the {io.MAX_CSV_BYTES} bytes" in msg


# --------------------------------------------------------------------------- encodings and JSON structure


def test_a_utf8_bom_is_accepted_in_json_and_csv(tmp_path, folder):
    path = _params_file(tmp_path)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert float(io.read_params(path).a) == PARAMS["a"]
    for name in ("experiment.json", "iso.csv"):
        (folder / name).write_bytes(b"\xef\xbb\xbf" + (folder / name).read_bytes())
    exp = io.read_experiment(folder)
    assert exp.trials[0].pulse_width_us is not None and exp.trials[0].n_samples == N


def test_non_utf8_bytes_are_refused_naming_the_file(tmp_path, folder):
    path = tmp_path / "latin1.json"
    path.write_bytes(json.dumps(PARAMS).replace('"a"', '"\xe4"').encode("latin-1"))
    msg = _refused(io.read_params, path)
    assert str(path) in msg and "not UTF-8" in msg
    (folder / "iso.csv").write_bytes((folder / "iso.csv").read_bytes().replace(b"angle_deg", b"angle_\xb0"))
    msg = _refused(io.read_experiment, folder)
    assert "trials[0] (iso)" in msg and "not UTF-8" in msg and "line 1" in msg


def test_duplicate_json_keys_are_refused_naming_key_and_file(tmp_path):
    path = tmp_path / "dup.json"
    path.write_text(json.dumps(PARAMS)[:-1] + ', "a": 0.5}')
    msg = _refused(io.read_params, path)
    assert str(path) in msg and "duplicate key 'a'" in msg


def test_deeply_nested_json_is_refused(tmp_path):
    for depth in (100_000, io.MAX_JSON_DEPTH + 1):  # past the recursion limit; past the documented depth
        path = tmp_path / f"deep{depth}.json"
        path.write_text('{"a": ' + "[" * depth + "]" * depth + "}")
        msg = _refused(io.read_params, path)
        assert str(path) in msg and "nested too deeply" in msg


def test_a_csv_field_beyond_the_csv_modules_limit_is_refused(folder):
    (folder / "iso.csv").write_text('t_s,pulse_width_us,angle_deg,torque_Nm\n"' + "1" * 200_000 + '",0,100,0\n')
    msg = _refused(io.read_experiment, folder)
    assert "trials[0] (iso)" in msg and "not valid CSV" in msg


@pytest.mark.parametrize(
    "edit,expected",
    [
        (lambda ts: ts[0].update(file=123), ["trials[0] (iso).file: must be a string"]),
        (lambda ts: ts[1].update(name=["load1"]), ["trials[1].name: must be a non-empty string"]),
        (lambda ts: ts[0].update(file="."), ["trials[0] (iso)", "must be a plain file name"]),
        (lambda ts: ts[0].update(file="iso\x00.csv"), ["trials[0] (iso)"]),
        (lambda ts: ts[1].update(plant={"kind": "continuous", "n_sub": 10**9}), ["trials[1] (load1).plant.n_sub"]),
    ],
)
def test_wrong_types_in_experiment_json_are_refused_naming_the_trial(folder, edit, expected):
    _set_trials(folder, edit)
    msg = _refused(io.read_experiment, folder)
    assert str(folder / "experiment.json") in msg and all(part in msg for part in expected)


# --------------------------------------------------------------------------- non-finite results and warnings


def test_non_finite_samples_name_the_trial_and_column(folder):
    exp = io.read_experiment(folder)
    assert non_finite_samples(exp) == []
    bad = exp.trials[1].replace(torque_Nm=np.where(np.arange(N) == 7, np.inf, 0.0))
    assert non_finite_samples(type(exp)(exp.T_sp_s, (exp.trials[0], bad))) == [("load1", "torque_Nm", 7)]


def test_simulation_warnings_name_their_trial(folder):
    params = io.read_params(_params_file(folder.parent))
    trial = io.read_experiment(folder).trial("load1")
    with pytest.warns(UserWarning, match=r"^trial 'load1': discrete model in load mode"):
        simulate_trial(params, trial)


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_simulate_refuses_a_diverged_trial_and_writes_nothing(tmp_path, folder, capsys):
    # C_p at its floor is read, but the explicit discrete model then runs away on the load
    params = _params_file(tmp_path, lambda d: d["passive"].update(C_p_deg_per_Nm=1e-3))
    out = tmp_path / "out"
    rc = cli.main(["simulate", "--params", str(params), "--experiment", str(folder), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "'load1'" in err and "NaN or infinite" in err and "--plant continuous" in err and "'iso'" not in err.split("error:")[1]


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_simulate_warnings_are_one_line_each_naming_the_trial(tmp_path, folder, capsys):
    params = _params_file(tmp_path)
    out = tmp_path / "out"
    assert cli.main(["simulate", "--params", str(params), "--experiment", str(folder), "--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    warned = [line for line in err if "warning:" in line]
    assert len(warned) == 1 and warned[0].startswith("diffmuscle simulate: warning: trial 'load1': discrete model")
    assert not any("experiment.py" in line or "simulate_load(" in line for line in err)
    written = io.read_experiment(out)  # what was written reads back, all finite
    assert non_finite_samples(written) == []


def test_simulate_refuses_n_sub_without_the_continuous_plant(tmp_path, folder, capsys):
    args = ["simulate", "--params", str(_params_file(tmp_path)), "--experiment", str(folder), "--out", str(tmp_path / "o")]
    assert cli.main(args + ["--n-sub", "3"]) == 2
    assert "--n-sub applies to --plant continuous" in capsys.readouterr().err
    assert cli.main(args + ["--n-sub", "3", "--plant", "discrete"]) == 2
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- command-line numbers


@pytest.mark.parametrize("value", ["nan", "inf", "-5", "0"])
def test_study_max_memory_must_be_a_finite_positive_number(tmp_path, capsys, value):
    rc = cli.main(["study", str(tmp_path / "none.json"), "--max-memory-mb", value, "--quiet"])
    assert rc == 2 and "--max-memory-mb must be a finite number > 0" in capsys.readouterr().err


def test_nan_noise_tiny_loads_and_stray_n_sub_on_the_command_line_are_refused(tmp_path, capsys):
    assert cli.main(["synth", "--truth", "cat_soleus_default", "--out", str(tmp_path / "s"), "--noise-angle-deg", "nan"]) == 2
    assert "--noise-angle-deg must be a finite number >= 0" in capsys.readouterr().err
    model = str(_params_file(tmp_path))
    load = "C=1e-310,zeta=1,f_n=2,phi_nom=85"
    assert cli.main(["control", "--model", model, "--load", load, "--controller", "compensator"]) == 2
    assert "--load: load.C_deg_per_Nm: must be >= 0.001" in capsys.readouterr().err
    load = "C=200,zeta=1,f_n=2,phi_nom=85"
    argv = ["control", "--model", model, "--load", load, "--controller", "compensator", "--plant-kind", "discrete"]
    assert cli.main([*argv, "--n-sub", "3"]) == 2
    assert "--n-sub applies to --plant-kind continuous" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------- fit --init knots


def _scaled_knots(tmp_path, factor):
    def edit(d):
        d["recruitment"]["pulse_width_us"] = [x * factor for x in d["recruitment"]["pulse_width_us"]]

    return _params_file(tmp_path, edit, name=f"knots_x{factor}.json")


def test_fit_init_knots_are_checked_against_the_recorded_widths(tmp_path, folder):
    exp = io.read_experiment(folder)  # recorded 50 .. 200 us
    assert recruitment_knots_problem(io.read_params(_params_file(tmp_path)).recruitment, exp) is None  # knots 50 .. 200
    severity, sentence = recruitment_knots_problem(io.read_params(_scaled_knots(tmp_path, 0.5)).recruitment, exp)
    assert severity == "far" and "25 .. 100 us" in sentence and "50 .. 200 us" in sentence and "get u = 1" in sentence
    severity, sentence = recruitment_knots_problem(io.read_params(_scaled_knots(tmp_path, 2.0)).recruitment, exp)
    assert severity == "outside" and "get u = 0" in sentence  # 50 us reaches 1/6 of the span below 100 us
    assert recruitment_knots_problem(io.read_params(_scaled_knots(tmp_path, 0.9)).recruitment, exp)[0] == "outside"


def test_fit_refuses_a_start_with_halved_knots_before_fitting(tmp_path, folder, capsys):
    halved, out = _scaled_knots(tmp_path, 0.5), tmp_path / "fit.json"
    assert cli.main(["fit", str(folder), "--out", str(out), "--init", str(halved), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"--init {halved}" in err and "recruitment.pulse_width_us" in err and "nothing fitted" in err
    assert not out.exists()


# --------------------------------------------------------------------------- the last-resort handler


def test_library_errors_reach_the_command_line_as_one_line(monkeypatch, capsys):
    from diffmuscle.commands import simulate

    def boom(args):
        raise RuntimeError("XLA said no\nsecond line")

    monkeypatch.setattr(simulate, "run", boom)
    argv = ["simulate", "--params", "p", "--experiment", "e", "--out", "o"]
    monkeypatch.delenv("DIFFMUSCLE_DEBUG", raising=False)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: RuntimeError: XLA said no second line" in err and "Traceback" not in err
    monkeypatch.setenv("DIFFMUSCLE_DEBUG", "1")
    assert cli.main(argv) == 2
    assert "Traceback" in capsys.readouterr().err

    def bug(args):
        raise TypeError("a real bug")

    monkeypatch.setattr(simulate, "run", bug)
    with pytest.raises(TypeError):  # bugs keep their traceback
        cli.main(argv)


def test_main_restores_the_warning_printer():
    before = warnings.showwarning
    cli.main(["--version"])
    assert warnings.showwarning is before


# --------------------------------------------------------------------------- subprocesses


def _run(*args, **env):
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, env={**os.environ, **env}, timeout=120, check=False
    )


def test_version_without_importing_jax():
    r = _run("-c", "import sys; from diffmuscle import cli; cli.main(['--version']); print('jax' in sys.modules)")
    assert r.returncode == 0 and r.stdout.split() == ["diffmuscle", version("diffmuscle"), "False"]


def test_hostile_files_exit_2_without_a_traceback(tmp_path, folder):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000)
    r = _run("-m", "diffmuscle", "simulate", "--params", str(deep), "--experiment", str(folder), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and str(deep) in r.stderr
    assert r.stderr.count("\n") == 1 and not (tmp_path / "o").exists()
