"""Parameter JSON and experiment folders: round trips, every bad input, atomic writes, the simulate CLI."""

import copy
import json
import os
import stat
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest
from helpers import make_params

from diffmuscle import io
from diffmuscle.cli import main
from diffmuscle.experiment import Experiment, Trial, simulate_experiment
from diffmuscle.load import DiscreteLoad, NaturalLoad, SecondOrderLoad
from diffmuscle.plant import ContinuousPlant, DiscretePlant

FITS = Path(__file__).resolve().parent.parent / "fits"
GOOD = json.loads((FITS / "paper_experiment_II.json").read_text())


def test_shipped_parameter_sets_round_trip(tmp_path):
    for path in sorted(FITS.glob("*.json")):
        params = io.read_params(path)
        io.write_params(tmp_path / path.name, params)
        assert json.loads((tmp_path / path.name).read_text()) == json.loads(path.read_text())
        # and reading what was written gives the same numbers
        again = io.read_params(tmp_path / path.name)
        assert io.params_to_dict(again) == io.params_to_dict(params)


def test_float32_parameters_are_written_as_the_float32_values_they_are(tmp_path):
    """A parameter set in float32 (a float32 session, or `study --float32`)
    is written as the shortest decimals of its float32 values: read back in
    float64 they are the intended numbers (T_sp 0.1, not 0.10000000149011612,
    which no experiment's 0.1 matches), and in float32 the same bits."""
    import jax
    import jax.numpy as jnp

    shipped = io.shipped_params("cat_soleus_default")
    p32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), shipped)
    io.write_params(tmp_path / "p.json", p32)
    d = json.loads((tmp_path / "p.json").read_text())
    assert d["T_sp_s"] == 0.1
    assert d == json.loads((FITS / "cat_soleus_default.json").read_text())  # its decimals are float32's shortest too
    back = io.read_params(tmp_path / "p.json")
    for got, want in zip(jax.tree.leaves(back), jax.tree.leaves(p32), strict=True):
        assert np.array_equal(np.asarray(got, np.float32), np.asarray(want))
    # a float32 value with no short decimal: its shortest float32 decimal, not float64's expansion
    odd = eqx.tree_at(lambda q: q.a, p32, jnp.asarray(1.0 / 3.0, jnp.float32))
    io.write_params(tmp_path / "q.json", odd)
    a = json.loads((tmp_path / "q.json").read_text())["a"]
    assert a == 0.33333334 and np.float32(a) == np.float32(1.0 / 3.0)


def test_fit_block_is_kept(tmp_path):
    fit = {"loss": 0.5, "iterations": 12, "converged": True, "standard_errors": {"a": 0.01}}
    io.write_params(tmp_path / "f.json", make_params(), fit=fit)
    p, got = io.read_param_file(tmp_path / "f.json")
    assert got == fit
    assert float(p.a) == 0.22


def _mutated(edit):
    d = copy.deepcopy(GOOD)
    edit(d)
    return d


BAD_PARAMS = [
    (lambda d: d.pop("a"), "missing field(s) a"),
    (lambda d: d.update(extra=1), "unknown field(s) extra"),
    (lambda d: d["passive"].update(C_p=3), "passive: unknown field(s) C_p"),
    (lambda d: d["f_velocity"].pop("tau_s"), "f_velocity: missing field(s) tau_s"),
    (
        lambda d: d["recruitment"]["pulse_width_us"].__setitem__(3, 90),
        "recruitment.pulse_width_us[3]: knots must be strictly increasing",
    ),
    (lambda d: d["recruitment"]["u"].__setitem__(2, 0.5), "recruitment.u[3]: knots must be strictly increasing"),
    (lambda d: d["recruitment"]["u"].__setitem__(6, 1.2), "recruitment.u[6]: must lie in [0, 1]"),
    (lambda d: d["f_angle"]["angle_deg"].__setitem__(1, 75), "f_angle.angle_deg[1]: knots must be strictly increasing"),
    (lambda d: d["f_angle"]["torque_Nm"].__setitem__(0, -0.1), "f_angle.torque_Nm[0]: must be >= 0"),
    (lambda d: d.update(a=0.0), "a: must be > 0"),
    (lambda d: d.update(a=1.0), "a: must be < 1"),
    (lambda d: d["passive"].update(C_p_deg_per_Nm=0), "passive.C_p_deg_per_Nm: must be > 0"),
    (lambda d: d["passive"].update(C_p_deg_per_Nm=-5), "passive.C_p_deg_per_Nm: must be > 0"),
    (lambda d: d["f_velocity"].update(h1=float("nan")), "f_velocity.h1: must be finite"),
    (lambda d: d["f_angle"]["torque_Nm"].__setitem__(2, float("inf")), "f_angle.torque_Nm[2]: must be a finite number"),
    (lambda d: d["f_velocity"].update(kind="three_line"), "f_velocity.kind: must be one of"),
    (lambda d: d["f_velocity"].update(tau_s=0), "f_velocity.tau_s: must be > 0"),
    (lambda d: d.update(a="0.2"), "a: must be a number"),
]


@pytest.mark.parametrize("edit,message", BAD_PARAMS)
def test_bad_parameter_files_are_refused_with_the_field_named(tmp_path, edit, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_mutated(edit)))
    with pytest.raises(io.InputError) as e:
        io.read_params(path)
    assert str(path) in str(e.value)
    assert message in str(e.value)


def test_invalid_json_names_line(tmp_path):
    path = tmp_path / "p.json"
    path.write_text('{"a": 0.2,\n "T_sp_s": }')
    with pytest.raises(io.InputError, match=r"p.json: invalid JSON at line 2"):
        io.read_params(path)


def _experiment(n=40):
    t = np.arange(n) * 0.1
    pw = np.where((t >= 1.0) & (t < 3.0), 150.0, 0.0)
    trials = (
        Trial("iso_90", "isometric", "iso_90.csv", t, np.full(n, 90.0), np.zeros(n), pulse_width_us=pw),
        Trial("sine", "imposed", "sine.csv", t, 90.0 + 15.0 * np.sin(np.pi * t), np.zeros(n), u=np.full(n, 0.3)),
        Trial(
            "burst1",
            "load",
            "burst1.csv",
            t,
            np.zeros(n),
            np.zeros(n),
            pulse_width_us=pw,
            load=NaturalLoad(200.0, 1.0, 1.0, 85.0),
            plant=ContinuousPlant(10),
        ),
        Trial(
            "burst2",
            "load",
            "burst2.csv",
            t,
            np.zeros(n),
            np.zeros(n),
            pulse_width_us=pw,
            load=DiscreteLoad(1.3, -0.45, 4.0, 85.0),
        ),
    )
    return simulate_experiment(make_params(), Experiment(0.1, trials))


def test_experiment_round_trip_is_exact(tmp_path):
    exp = _experiment()
    io.write_experiment(tmp_path / "a", exp)
    back = io.read_experiment(tmp_path / "a")
    io.write_experiment(tmp_path / "b", back)
    for name in ["experiment.json", "iso_90.csv", "sine.csv", "burst1.csv", "burst2.csv"]:
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    for t0, t1 in zip(exp.trials, back.trials, strict=False):
        np.testing.assert_array_equal(t0.angle_deg, t1.angle_deg)
        np.testing.assert_array_equal(t0.torque_Nm, t1.torque_Nm)
    assert back.trial("burst1").plant == ContinuousPlant(10)
    assert back.trial("sine").u is not None and back.trial("sine").pulse_width_us is None


# Every load form and plant of docs/model.md, with the experiment.json object
# each must be written as (fields in the documented order, floats).
TYPED_LOADS = [
    (NaturalLoad(200.0, 1.0, 2.0, 86.7), {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 86.7}),
    (
        NaturalLoad(123.456789012345, 0.7, 2.2, 85.1, "gain_matched"),
        {"C_deg_per_Nm": 123.456789012345, "zeta": 0.7, "f_n_hz": 2.2, "phi_nom_deg": 85.1, "transform": "gain_matched"},
    ),
    (
        SecondOrderLoad(0.0012, 0.01, 300.0, 86.0),
        {"I_Nm_s2_per_deg": 0.0012, "B_Nm_s_per_deg": 0.01, "C_deg_per_Nm": 300.0, "phi_nom_deg": 86.0},
    ),
    (
        SecondOrderLoad(0.0012, 0.01, 300.0, 86.0, "gain_matched"),
        {
            "I_Nm_s2_per_deg": 0.0012,
            "B_Nm_s_per_deg": 0.01,
            "C_deg_per_Nm": 300.0,
            "phi_nom_deg": 86.0,
            "transform": "gain_matched",
        },
    ),
    (DiscreteLoad(1.3, -0.45, 4.0, 85.0), {"l1": 1.3, "l2": -0.45, "l3": 4.0, "phi_nom_deg": 85.0}),
]
TYPED_PLANTS = [(None, None), (DiscretePlant(), {"kind": "discrete"}), (ContinuousPlant(3), {"kind": "continuous", "n_sub": 3})]


def test_typed_loads_and_plants_round_trip_through_the_file_format(tmp_path):
    n = 5
    t, zero = 0.1 * np.arange(n), np.zeros(n)
    cases = [(ld, ls, pl, ps) for ld, ls in TYPED_LOADS for pl, ps in TYPED_PLANTS]
    cases = [c for c in cases if not (isinstance(c[0], DiscreteLoad) and isinstance(c[2], ContinuousPlant))]
    trials = tuple(
        Trial(f"b{i}", "load", f"b{i}.csv", t, zero, zero, pulse_width_us=zero, load=ld, plant=pl)
        for i, (ld, _, pl, _) in enumerate(cases)
    )
    io.write_experiment(tmp_path / "a", Experiment(0.1, trials))
    text = (tmp_path / "a" / "experiment.json").read_text()
    written = json.loads(text)["trials"]
    back = io.read_experiment(tmp_path / "a")
    for entry, tr, (ld, ls, pl, ps) in zip(written, back.trials, cases, strict=True):
        assert list(entry["load"].items()) == list(ls.items())  # values and field order
        assert entry.get("plant") == ps
        assert type(tr.load) is type(ld) and eqx.tree_equal(tr.load, ld)
        assert tr.plant == pl
    io.write_experiment(tmp_path / "b", back)
    assert (tmp_path / "b" / "experiment.json").read_text() == text


MALFORMED_FIELDS = [
    (0, "load", {"C_deg_per_Nm": 200.0, "zeta": "one", "f_n_hz": 2.0, "phi_nom_deg": 85.0}, "load.zeta: must be a number"),
    (
        1,
        "load",
        {"I_Nm_s2_per_deg": -1.0, "B_Nm_s_per_deg": 0.01, "C_deg_per_Nm": 300.0, "phi_nom_deg": 85.0},
        "load.I_Nm_s2_per_deg",
    ),
    (
        0,
        "load",
        {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 85.0, "transform": "tustin"},
        "load.transform",
    ),
    (2, "load", {"l1": 1.3, "l2": -0.45, "l3": [4.0], "phi_nom_deg": 85.0}, "load.l3: must be a number"),
    (0, "plant", {"kind": "analog"}, "plant.kind: must be discrete or continuous"),
    (0, "plant", {"kind": "continuous", "n_sub": 0}, "plant.n_sub: must be an integer"),
    (0, "plant", {"kind": "discrete", "n_sub": 10}, "plant.n_sub: only the continuous plant"),
]


@pytest.mark.parametrize("i,key,value,field", MALFORMED_FIELDS)
def test_a_malformed_load_or_plant_names_file_trial_and_field(tmp_path, capsys, i, key, value, field):
    n = 5
    t, zero = 0.1 * np.arange(n), np.zeros(n)
    loads = [TYPED_LOADS[0][0], TYPED_LOADS[2][0], TYPED_LOADS[4][0]]
    trials = tuple(Trial(f"b{j}", "load", f"b{j}.csv", t, zero, zero, pulse_width_us=zero, load=ld) for j, ld in enumerate(loads))
    folder = tmp_path / "exp"
    io.write_experiment(folder, Experiment(0.1, trials))
    meta = json.loads((folder / "experiment.json").read_text())
    meta["trials"][i][key] = value
    (folder / "experiment.json").write_text(json.dumps(meta))
    with pytest.raises(io.InputError) as e:
        io.read_experiment(folder)
    assert str(e.value).startswith(f"{folder / 'experiment.json'}: trials[{i}] (b{i}).{field}")
    params = tmp_path / "p.json"
    io.write_params(params, make_params("two_line"))
    assert main(["simulate", "--params", str(params), "--experiment", str(folder), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"trials[{i}] (b{i}).{field}" in err and "Traceback" not in err


def _write(tmp_path, meta_edit=None, csv_edit=None):
    folder = tmp_path / "exp"
    io.write_experiment(folder, _experiment())
    if meta_edit:
        meta = json.loads((folder / "experiment.json").read_text())
        meta_edit(meta)
        (folder / "experiment.json").write_text(json.dumps(meta))
    if csv_edit:
        name, fn = csv_edit
        lines = (folder / name).read_text().splitlines()
        (folder / name).write_text("\n".join(fn(lines)) + "\n")
    return folder


def _set_row(i, col, value):
    def fn(lines):
        cells = lines[i].split(",")
        cells[col] = value
        lines[i] = ",".join(cells)
        return lines

    return fn


BAD_EXPERIMENTS = [
    (dict(meta_edit=lambda m: m["trials"][2].pop("load")), "trials[2] (burst1): a load trial needs a load"),
    (dict(meta_edit=lambda m: m["trials"][2]["load"].update(zeta=0)), "trials[2] (burst1).load.zeta: must be > 0"),
    (
        dict(meta_edit=lambda m: m["trials"][2]["load"].update(C_deg_per_Nm=-1)),
        "trials[2] (burst1).load.C_deg_per_Nm: must be > 0",
    ),
    (dict(meta_edit=lambda m: m["trials"][2]["load"].update(f_n_hz=0)), "trials[2] (burst1).load.f_n_hz: must be > 0"),
    (dict(meta_edit=lambda m: m["trials"][2]["load"].update(spring=1)), "trials[2] (burst1).load: unknown field(s) spring"),
    (dict(meta_edit=lambda m: m["trials"][0].update(protocol="isotonic")), "trials[0] (iso_90).protocol: must be one of"),
    (dict(meta_edit=lambda m: m["trials"][0].pop("file")), "trials[0] (iso_90): missing field(s) file"),
    (dict(meta_edit=lambda m: m.update(T_sp=0.1)), "unknown field(s) T_sp"),
    (dict(meta_edit=lambda m: m["trials"][3].update(plant={"kind": "continuous"})), "direct l1, l2, l3 load cannot drive"),
    (
        dict(csv_edit=("iso_90.csv", _set_row(5, 0, "0.45"))),
        "iso_90.csv (trial 'iso_90'): line 6 (sample 4): t_s = 0.45 but must be at k*T_sp = 0.4 s",
    ),
    (
        dict(csv_edit=("iso_90.csv", _set_row(7, 1, "-10"))),
        "iso_90.csv (trial 'iso_90'): line 8 (sample 6), column pulse_width_us: -10.0 < 0",
    ),
    (
        dict(csv_edit=("iso_90.csv", _set_row(9, 3, "nan"))),
        "iso_90.csv (trial 'iso_90'): line 10 (sample 8), column torque_Nm: nan (NaN or infinite)",
    ),
    (
        dict(csv_edit=("sine.csv", _set_row(4, 2, "abc"))),
        "sine.csv (trial 'sine'): line 5 (sample 3), column angle_deg: not a number",
    ),
    (
        dict(csv_edit=("sine.csv", lambda ls: [ls[0].replace("torque_Nm", "torque")] + ls[1:])),
        "sine.csv (trial 'sine'): missing column(s) torque_Nm",
    ),
    (
        dict(csv_edit=("sine.csv", _set_row(3, 1, "1.5"))),
        "sine.csv (trial 'sine'): line 4 (sample 2), column u: 1.5 outside [0, 1]",
    ),
]


@pytest.mark.parametrize("edits,message", BAD_EXPERIMENTS)
def test_bad_experiments_are_refused_with_the_place_named(tmp_path, edits, message):
    folder = _write(tmp_path, **edits)
    with pytest.raises(io.InputError) as e:
        io.read_experiment(folder)
    assert message in str(e.value)


def test_T_sp_disagreement_between_files(tmp_path):
    folder = _write(tmp_path)
    with pytest.raises(io.InputError, match=r"T_sp_s = 0.1 s disagrees with the parameters' T_sp_s = 0.05 s"):
        io.read_experiment(folder, T_sp_s=0.05)


def test_simulate_cli_writes_an_experiment_folder(tmp_path):
    folder = _write(tmp_path)
    params_path = tmp_path / "p.json"
    io.write_params(params_path, make_params("two_line"))
    out = tmp_path / "sim"
    assert (
        main(
            [
                "simulate",
                "--params",
                str(params_path),
                "--experiment",
                str(folder),
                "--out",
                str(out),
                "--plant",
                "continuous",
                "--n-sub",
                "20",
            ]
        )
        == 2
    )  # burst2 has a direct l1, l2, l3 load
    assert not out.exists()
    assert main(["simulate", "--params", str(params_path), "--experiment", str(folder), "--out", str(out)]) == 0
    sim = io.read_experiment(out)
    want = simulate_experiment(make_params("two_line"), io.read_experiment(folder))
    for a, b in zip(sim.trials, want.trials, strict=False):
        np.testing.assert_array_equal(a.torque_Nm, b.torque_Nm)
        np.testing.assert_array_equal(a.angle_deg, b.angle_deg)
    # imposed angles are kept, load angles are simulated
    np.testing.assert_array_equal(sim.trial("sine").angle_deg, io.read_experiment(folder).trial("sine").angle_deg)
    assert np.ptp(sim.trial("burst1").angle_deg) > 5


def test_failed_simulation_leaves_nothing(tmp_path, capsys):
    folder = _write(tmp_path, meta_edit=lambda m: m["trials"][2]["load"].update(zeta=-1))
    params_path = tmp_path / "p.json"
    io.write_params(params_path, make_params())
    out = tmp_path / "sim"
    assert main(["simulate", "--params", str(params_path), "--experiment", str(folder), "--out", str(out)]) == 2
    assert "zeta: must be > 0" in capsys.readouterr().err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_atomic_dir_keeps_old_output_when_writing_fails(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with io.atomic_dir(target) as tmp:
            (tmp / "half.txt").write_text("half")
            raise RuntimeError("crash mid-write")
    assert [p.name for p in target.iterdir()] == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_atomic_outputs_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        io.write_params(tmp_path / "p.json", make_params())
        io.write_experiment(tmp_path / "exp", _experiment())
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "p.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "exp").stat().st_mode) == 0o755


def test_continuous_load_trials_run_at_their_bucket_length_with_the_same_samples():
    # simulate_trial pads a continuous-plant load trial to its bucket (one program for every length);
    # the scan is causal, so the samples kept are simulate_load's at the trial's own length, to the bit
    import jax

    from diffmuscle.experiment import padded_length, simulate_trial, trial_plant
    from diffmuscle.simulate import simulate_load

    jax.config.update("jax_enable_x64", True)
    params = make_params()
    for n, stim in ((75, "pulse_width_us"), (70, "u"), (128, "pulse_width_us"), (3, "u")):
        t = np.arange(n) * 0.1
        on = np.where((np.arange(n) >= 2) & (np.arange(n) < n - 1 + (n % 2)), 1.0, 0.0)  # odd n: still on at the end
        kw = {"pulse_width_us": 180.0 * on} if stim == "pulse_width_us" else {"u": 0.7 * on}
        trial = Trial(
            "b",
            "load",
            "b.csv",
            t,
            np.zeros(n),
            np.zeros(n),
            load=NaturalLoad(150.0, 1.0, 2.0, 85.0),
            plant=ContinuousPlant(10),
            **kw,
        )
        got = simulate_trial(params, trial)
        want = simulate_load(params, trial.load, trial.recruitment(params), trial_plant(trial))
        assert padded_length(n) >= n and got.angle_deg.shape == (n,) and got.torque_Nm.shape == (n,)
        np.testing.assert_array_equal(got.angle_deg, np.asarray(want.angle_deg))
        np.testing.assert_array_equal(got.torque_Nm, np.asarray(want.torque_Nm))


@pytest.mark.parametrize("column, value", [("angle_deg", 1.0e4 + 1.0), ("torque_Nm", -np.inf), ("angle_deg", 1e300)])
def test_what_the_reader_refuses_is_never_written(tmp_path, column, value):
    """`synth --noise-angle-deg 1e300` wrote an experiment that every other
    command then refused (an audit, 2026-12-24): the writer checks the
    reader's bounds first, names the trial and sample, and writes nothing.
    A missing sample (NaN) is not out of range."""
    n = 4
    t, zero = 0.1 * np.arange(n), np.zeros(n)
    bad = np.full(n, 90.0 if column == "angle_deg" else 0.0)
    bad[2] = value
    angle, torque = (bad, zero) if column == "angle_deg" else (np.full(n, 90.0), bad)
    exp = Experiment(0.1, (Trial("ok", "isometric", "ok.csv", t, np.full(n, 90.0), zero, pulse_width_us=zero),
                           Trial("far", "isometric", "far.csv", t, angle, torque, pulse_width_us=zero)))  # fmt: skip
    with pytest.raises(io.InputError, match=rf"trial 'far', sample 2: {column} .* is beyond \+-10000"):
        io.write_experiment(tmp_path / "e", exp)
    assert not (tmp_path / "e").exists() and list(tmp_path.iterdir()) == []
    nan = np.full(n, 90.0)
    nan[1] = np.nan
    io.write_experiment(tmp_path / "e", Experiment(0.1, (Trial("gap", "isometric", "g.csv", t, nan, zero, pulse_width_us=zero),)))
    assert (tmp_path / "e" / "g.csv").is_file()


def test_a_diverged_simulation_names_the_parameters_the_experiment_and_the_trial(tmp_path, capsys):
    """The message named only the parameter file, though the load that
    diverged is the experiment's (an audit, 2026-12-24)."""
    from diffmuscle.load import SecondOrderLoad

    n = 20
    t, pw = 0.1 * np.arange(n), np.full(n, 150.0)
    load = SecondOrderLoad.from_natural(1e-3, 1000.0, 1000.0, 85.0)  # its discretisation overflows
    trial = Trial("stiff", "load", "stiff.csv", t, np.full(n, 85.0), np.zeros(n), pulse_width_us=pw, load=load)
    io.write_experiment(tmp_path / "exp", Experiment(0.1, (trial,)))
    params = tmp_path / "p.json"
    io.write_params(params, io.shipped_params())
    argv = ["simulate", "--params", str(params), "--experiment", str(tmp_path / "exp"), "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{params} on {tmp_path / 'exp'}: the simulation produced NaN" in err and "'stiff' (angle_deg, sample 0)" in err
    assert "--plant continuous" in err and not (tmp_path / "out").exists()
