"""diffmuscle.study: config validation, the factor table, the batched closed
loop against an independent NumPy closed loop, checkpoint/resume, sharding
over 4 forced CPU devices (a subprocess), the summary and the plots."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffmuscle import _xla_flags, study
from diffmuscle.bench.study import built_controller_arrays, numpy_closed_loop, numpy_inputs
from diffmuscle.io import InputError
from diffmuscle.plant import ContinuousPlant
from diffmuscle.study import batch
from diffmuscle.variants import perturb_plant

REPO = Path(__file__).resolve().parents[1]

# small and quick: a 40-sample step, 2 substeps, two controllers, random plant errors
SMALL = {
    "seeds": [0, 1],
    "draws": 3,
    "loads": {"C_deg_per_Nm": [150, 300], "zeta": 1.0, "f_n_hz": 1.5, "phi_nom_deg": 85},
    "errors": {
        "a": {"uniform": [-0.2, 0.2]},
        "C_p_deg_per_Nm": {"uniform": [-0.3, 0.3]},
        "f_angle_scale": [-0.1, 0.1],
        "load_f_n_hz": {"uniform": [-0.1, 0.1]},
    },
    "structure": {"plant": ["continuous"], "n_sub": [2]},
    "controllers": [{"name": "comp", "kind": "compensator"}, {"name": "pid", "kind": "pid", "K": 0.02}],
    "references": [{"kind": "step", "step_deg": 5, "k0": 5, "N": 40}],
}


def cfg(**over):
    d = json.loads(json.dumps(SMALL))
    d.update(over)
    return study.parse_config(d, "<test>")


@pytest.fixture(scope="module")
def small():
    config = cfg()
    table = study.build_table(config)
    result = study.run_study(config, table, None, progress=False)
    return config, table, result


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "over, needle",
    [
        ({"bogus": 1}, "config: unknown key(s) bogus"),
        ({"errors": {"a": {"uniform": [0.1, -0.1]}}}, "errors.a.uniform: empty range"),
        ({"loads": {"C_deg_per_Nm": {"linspace": [100, 200, 0]}}}, "loads.C_deg_per_Nm.linspace: empty range"),
        ({"loads": {"C_deg_per_Nm": []}}, "loads.C_deg_per_Nm.values: empty list"),
        ({"errors": {"a": 4.0}}, "errors.a: a relative error in [4.0, 4.0]"),
        ({"errors": {"C_p_deg_per_Nm": -1.0}}, "C_p_deg_per_Nm <= 0"),
        ({"errors": {"h2_s_per_deg": 0.5}}, "errors.h2_s_per_deg: the model's h2_s_per_deg is 0"),
        ({"errors": {"h3_s_per_deg": 0.1}}, "does not use h3"),
        ({"errors": {"f_angle_scale": -1.0}}, "f_angle <= 0"),
        ({"errors": {"recruitment_shift_us": -60.0}}, "below 0 us"),
        ({"errors": {"a": {"normal": [0, 3.0]}}}, "errors.a: a relative error"),
        ({"loads": {"zeta": 0}}, "loads.zeta: must be > 0"),
        ({"controllers": ["pid", "pid"]}, "duplicate controller name"),
        ({"controllers": [{"kind": "compensator", "K": 1.0}]}, "takes no K"),
        ({"structure": {"plant": ["analog"]}}, "structure.plant[0]: must be one of"),
        ({"references": [{"kind": "step", "k0": 50, "N": 40}]}, "references[0].k0"),
        ({"references": ["nope.csv"]}, "references[0]: must be paper, step, csv or an object"),  # quoted a dict before
        # absolute load errors that make the plant's load invalid ran, every trial "ok" (an audit, 2026-12-24)
        ({"errors": {"load_C_deg_per_Nm": {"uniform": [-1e6, -250], "absolute": True}}}, "makes the plant's C_deg_per_Nm <= 0"),
        ({"errors": {"load_f_n_hz": {"values": [-1e3], "absolute": True}}}, "makes the plant's f_n_hz <= 0"),
        ({"errors": {"load_zeta": {"uniform": [-1e3, -1.5], "absolute": True}}}, "makes the plant's zeta <= 0"),
        ({"references": [{"kind": "nope"}]}, "references[0].kind: must be paper, step or csv, got 'nope'"),
        ({"noise_deg": -0.1}, "noise_deg"),
        ({"model": "no_such_fit"}, "model: no shipped parameter set"),
        # a name that is not a string met set() unchecked: TypeError, a traceback (an audit, 2026-12-25)
        ({"references": [{"kind": "step", "N": 20, "name": ["x"]}]}, "references[0].name: must be a non-empty string"),
        ({"references": ["paper", {"kind": "paper", "name": {"a": 1}}]}, "references[1].name: must be a non-empty string"),
        ({"references": [{"kind": "step", "name": "a,b"}]}, "references[0].name: must be a non-empty string without commas"),
        # loads and noise beyond any muscle ran, every trial "ok" with rms 0 (the same audit): the limits of
        # an experiment file's load (io.validate_load), named by the config's field
        ({"loads": {"C_deg_per_Nm": 1e-300}}, "loads.C_deg_per_Nm: must be >= 0.001, got 1e-300"),
        ({"loads": {"f_n_hz": 1e300}}, "loads.f_n_hz: must be <= 1000.0, got 1e+300"),
        ({"loads": {"zeta": {"uniform": [1, 2e3]}}}, "loads.zeta: must be <= 1000.0, got 2000.0"),
        ({"loads": {"phi_nom_deg": [85, 1e300]}}, "loads.phi_nom_deg: must be <= 10000.0, got 1e+300"),
        ({"loads": {"phi_nom_deg": {"linspace": [-2e4, 85, 3]}}}, "loads.phi_nom_deg: must be >= -10000.0, got -20000.0"),
        ({"noise_deg": 1e300}, "noise_deg: must be at most 10000 deg (an sd of the angle), got 1e+300"),
        ({"noise_deg": {"uniform": [0, 2e4]}}, "noise_deg: must be at most 10000 deg (an sd of the angle), got 20000"),
        ({"errors": {"load_f_n_hz": [2000]}}, "errors.load_f_n_hz: must be <= 1000.0, got 3001.5 (the plant's f_n_hz"),
        (
            {"errors": {"load_phi_nom_deg": {"uniform": [0, 2e4]}}},
            "errors.load_phi_nom_deg: must be <= 10000.0, got 20085.0 (the plant's phi_nom_deg",
        ),
    ],
)
def test_bad_config_names_the_key(over, needle):
    with pytest.raises(InputError) as e:
        cfg(**over)
    assert needle in str(e.value)


def test_drawn_load_beyond_the_limits_is_refused_before_running():
    """A normal's bounds are infinite: its draws are checked one by one, by the same limits."""
    config = cfg(loads={"C_deg_per_Nm": 200, "phi_nom_deg": {"normal": [85, 1e5]}})
    with pytest.raises(InputError) as e:
        study.build_table(config)
    assert str(e.value).startswith("<test>: loads.phi_nom_deg: must be ")
    assert "(a draw of seed 0; narrow the distribution)" in str(e.value)


def test_loads_take_the_limits_of_an_experiment_files_load():
    """One rule: the study's limits are `io.validate_load`'s, which `control --load` uses too."""
    from diffmuscle.commands.control import parse_load

    for field, limit in [("C_deg_per_Nm", 1e-3), ("zeta", 1e3), ("f_n_hz", 1e3), ("phi_nom_deg", 1e4), ("phi_nom_deg", -1e4)]:
        cfg(loads={field: limit}, errors={})  # at the limit: allowed
        beyond = limit * 1.01 if field != "C_deg_per_Nm" else limit * 0.99
        with pytest.raises(InputError) as e:
            cfg(loads={field: beyond}, errors={})
        short = {"C_deg_per_Nm": "C", "zeta": "zeta", "f_n_hz": "f_n", "phi_nom_deg": "phi_nom"}
        load = {"C": 200, "zeta": 1, "f_n": 1, "phi_nom": 85, short[field]: beyond}
        with pytest.raises(InputError) as c:
            parse_load(",".join(f"{k}={v}" for k, v in load.items()))
        assert str(e.value).partition(": ")[2] == str(c.value).partition(": ")[2].replace("load.", "loads.")


def test_piecewise_model_file_is_named(tmp_path):
    """The controllers' model cannot be piecewise: the message blamed structure.model_velocity[0], which the
    config never wrote (an audit, 2026-12-25); it names the model file and its velocity field."""
    from diffmuscle.io import read_json, shipped_params_path

    d = read_json(shipped_params_path("cat_soleus_default"))
    d.pop("fit", None)
    d["f_velocity"] = {"kind": "piecewise", "velocity_deg_per_s": [0, 100], "factor": [1, 0]}
    (tmp_path / "pw.json").write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        study.parse_config(dict(SMALL, model="pw.json", errors={}), "<test>", tmp_path)
    msg = str(e.value)
    assert msg.startswith(f"<test>: model: {tmp_path / 'pw.json'}: f_velocity.kind: ")
    assert msg.endswith("needs a dynamic or two_line velocity factor, got piecewise")
    assert "structure" not in msg


def test_absolute_error_and_reference_csv(tmp_path):
    (tmp_path / "ref.csv").write_text("t_s,offset_deg\n" + "".join(f"{0.1 * k:.1f},{min(k, 10) * 0.5}\n" for k in range(30)))
    d = dict(
        SMALL,
        errors={"h2_s_per_deg": {"values": [-0.001, 0.001], "absolute": True}},
        references=[{"kind": "csv", "file": "ref.csv"}],
    )
    config = study.parse_config(d, "<test>", tmp_path)
    assert config.errors["h2_s_per_deg"].absolute and config.references[0].N == 30
    assert config.references[0].values[12] == 5.0 and not config.references[0].absolute
    (tmp_path / "bad.csv").write_text("t_s,offset_deg\n0.0,0\n0.2,1\n0.3,1\n")
    with pytest.raises(InputError, match=r"line 3 \(sample 1\): t_s = 0.2"):
        study.parse_config(dict(d, references=[{"kind": "csv", "file": "bad.csv"}]), "<test>", tmp_path)


# --------------------------------------------------------------------------- the factor table


def test_table_crosses_grids_and_shares_draws(small):
    config, table, _ = small
    c = table.columns
    # 2 controllers x (2 C x 2 f_angle_scale x 2 seeds x 3 draws)
    assert table.n_rows == 2 * 2 * 2 * 2 * 3
    assert [g.stop - g.start for g in table.groups] == [24, 24]
    # a random error depends on (seed, draw) only: the same for every controller and grid cell
    for s in (0, 1):
        for d in range(3):
            m = (c["seed"] == s) & (c["draw"] == d)
            assert np.unique(c["err_a"][m]).size == 1
    expect = config.errors["a"].draw(1, 3)
    assert np.array_equal(np.unique(c["err_a"][c["seed"] == 1]), np.sort(expect))
    assert np.all((c["err_a"] >= -0.2) & (c["err_a"] <= 0.2))
    assert sorted(np.unique(c["err_f_angle_scale"])) == [-0.1, 0.1]


def test_perturb_plant_matches_definitions():
    import jax.numpy as jnp

    from tests.helpers import make_params

    p = make_params()
    q = perturb_plant(
        p,
        {
            "a": jnp.asarray(0.1),
            "h2_s_per_deg": jnp.asarray(-0.001),
            "f_angle_scale": jnp.asarray(-0.2),
            "recruitment_shift_us": jnp.asarray(5.0),
        },
        {"h2_s_per_deg": True, "recruitment_shift_us": True},
    )
    assert float(q.a) == pytest.approx(0.22 * 1.1)
    assert float(q.f_velocity.h2_s_per_deg) == pytest.approx(0.002 - 0.001)
    np.testing.assert_allclose(q.f_angle.torque_Nm, 0.8 * np.asarray(p.f_angle.torque_Nm))
    np.testing.assert_allclose(q.recruitment.pulse_width_us, np.asarray(p.recruitment.pulse_width_us) + 5.0)


# --------------------------------------------------------------------------- numbers


def test_rms_matches_independent_numpy_closed_loop(small):
    import jax.numpy as jnp

    config, table, result = small
    ctrl = built_controller_arrays(config, table, ContinuousPlant(2), jnp.float64)
    rows = np.arange(table.n_rows)
    plant, load, c, ref = numpy_inputs(config, table, rows, ctrl)
    rms_np = numpy_closed_loop(plant, load, c, ref, np.zeros_like(ref), kind="continuous", n_sub=2)
    np.testing.assert_allclose(result.columns["rms_deg"], rms_np, rtol=1e-9, atol=1e-9)
    assert np.all(result.columns["rms_deg"] > 0.05)
    # K: the fixed PID gain for pid rows, NaN for the compensator
    pid = result.columns["controller"] == "pid"
    assert np.all(result.columns["K"][pid] == 0.02) and np.all(np.isnan(result.columns["K"][~pid]))


def test_summary_against_numpy(small):
    _, _, result = small
    s = study.summarise(result.columns)
    for e in s:
        r = result.columns["rms_deg"][result.columns["controller"] == e["controller"]]
        assert e["n"] == r.size == 24
        assert e["mean_deg"] == pytest.approx(r.mean()) and e["sd_deg"] == pytest.approx(r.std(ddof=1))
        assert e["median_deg"] == pytest.approx(np.median(r))
    text = study.format_summary(s)
    assert "comp" in text and f"{s[1]['mean_deg']:.3f}" in text


def test_noise_is_seeded_and_changes_rms():
    config = cfg(noise_deg=[0.0, 0.3], draws=1, seeds=[0], errors={}, controllers=["pid"])
    table = study.build_table(config)
    a = study.run_study(config, table, None, progress=False).columns
    b = study.run_study(config, table, None, progress=False, chunk_rows=1).columns
    np.testing.assert_array_equal(a["rms_deg"], b["rms_deg"])  # chunking does not change the draws
    quiet, noisy = a["rms_deg"][a["noise_deg"] == 0], a["rms_deg"][a["noise_deg"] == 0.3]
    assert np.all(noisy != quiet)


# --------------------------------------------------------------------------- checkpoints


def test_resume_after_interrupt_loses_nothing(small, tmp_path):
    config, table, full = small
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        study.run_study(config, table, out, chunk_rows=10, progress=False, stop_after_chunks=2)
    assert len(list((out / "chunks").glob("rows_*.npz"))) == 2
    # resume with another chunk size: only the missing rows run
    res = study.run_study(config, table, out, chunk_rows=7, progress=False)
    assert res.n_resumed == 20 and res.n_run == table.n_rows - 20
    np.testing.assert_allclose(res.columns["rms_deg"], full.columns["rms_deg"], rtol=1e-12)
    # a changed config is refused, and --restart starts over
    other = cfg(draws=4)
    with pytest.raises(InputError, match="different config.*--restart"):
        study.run_study(other, study.build_table(other), out, progress=False)
    summary = study.write_results(out, config, res, plots=True)
    assert summary["by_controller"][0]["n"] == 24
    with np.load(out / "results.npz") as z:  # closed here: an open file found later by the GC fails another test
        np.testing.assert_array_equal(z["rms_deg"], res.columns["rms_deg"])
    head = (out / "results.csv").read_text().splitlines()
    assert len(head) == table.n_rows + 1 and "rms_deg" in head[0].split(",")
    assert {p.name for p in (out / "plots").iterdir()} == {"rms_vs_errors.png", "rms_loads.png"}


def test_no_retrace_across_chunks(small, monkeypatch):
    config, table, _ = small
    traces = []
    impl = batch._run_chunk_impl

    def counting(*a):
        traces.append(1)  # runs only while tracing
        return impl(*a)

    monkeypatch.setattr(batch, "_run_chunk_impl", counting)
    monkeypatch.setattr(batch, "_RUN_CHUNK", None)
    one = dict(SMALL, controllers=[{"name": "comp", "kind": "compensator"}])
    c1 = study.parse_config(one, "<t>")
    study.run_study(c1, study.build_table(c1), None, chunk_rows=8, progress=False)  # 24 rows: 3 chunks
    assert len(traces) == 1


# --------------------------------------------------------------------------- plots


def test_plots_have_labelled_axes(small):
    from diffmuscle import plots

    _, _, result = small
    figs = plots.study_figures(
        result.columns, ["err_a", "err_f_angle_scale"], list(study.LOAD_KEYS), units={"err_a": "-"}, absolute={}
    )
    ax = figs["rms_vs_errors"].axes[0]
    assert ax.get_ylabel() == "rms error (deg)" and "relative error in $a$" in ax.get_xlabel()
    lines = [ln for ln in ax.get_lines() if ln.get_label() == "comp"]
    cc = result.columns
    m = cc["controller"] == "comp"
    x, y = lines[0].get_data()
    # the binned means of a grid-free random error: their average is the overall mean
    assert np.nanmin(y) >= cc["rms_deg"][m].min() - 1e-12 and np.nanmax(y) <= cc["rms_deg"][m].max() + 1e-12
    assert "rms error" in figs["rms_loads"].axes[0].get_ylabel()


# --------------------------------------------------------------------------- sharding and the CLI


def test_sharded_over_4_cpu_devices_equals_unsharded(small, tmp_path):
    """As the `study` command runs on a multi-core CPU: sharded, and with the
    multi-output fusion it asks XLA for (`_xla_flags.prefer_fast_execution`)."""
    config, _, result = small
    (tmp_path / "c.json").write_text(json.dumps(SMALL))
    code = (
        "import jax, sys, numpy as np; jax.config.update('jax_enable_x64', True);"
        "from diffmuscle import study; assert jax.device_count() == 4;"
        f"c = study.read_config({str(tmp_path / 'c.json')!r}); t = study.build_table(c);"
        "r = study.run_study(c, t, None, chunk_rows=8, progress=False);"
        f"np.save({str(tmp_path / 'rms.npy')!r}, r.columns['rms_deg'])"
    )
    flags = "--xla_force_host_platform_device_count=4"
    if _xla_flags._jaxlib_release() in _xla_flags._MEASURED_ON:
        flags += " " + _xla_flags.FAST_RUN_FLAG
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, check=True, timeout=300)
    np.testing.assert_allclose(np.load(tmp_path / "rms.npy"), result.columns["rms_deg"], rtol=1e-12, atol=1e-12)


def test_cli_bad_config_exits_2(tmp_path, capsys):
    from diffmuscle.cli import main

    (tmp_path / "c.json").write_text(json.dumps({"errors": {"a": {"uniform": [0.5, 0.1]}}}))
    assert main(["study", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]) == 2
    assert "errors.a.uniform: empty range" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "over, needle",
    [
        ({"references": [{"kind": "step", "N": 20, "name": ["x"]}]}, "references[0].name: must be a non-empty string"),
        ({"noise_deg": 1e300, "loads": {"f_n_hz": 1e300}}, "loads.f_n_hz: must be <= 1000.0, got 1e+300"),
    ],
)
def test_cli_hostile_config_exits_2_naming_the_field(tmp_path, capsys, over, needle):
    """A reference name written as a list was a TypeError traceback; loads of 1e300 ran, every row "ok"
    with rms 0 (an audit, 2026-12-25)."""
    from diffmuscle.cli import main

    config = tmp_path / "c.json"
    base = {"seeds": [0], "controllers": ["compensator"], "references": [{"kind": "step", "N": 20}]}
    config.write_text(json.dumps({**base, **over}))
    assert main(["study", str(config), "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{config}: {needle}" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json"]


def test_example_config_is_valid():
    config = study.read_config(REPO / "examples" / "study_small.json")
    assert study.build_table(config).n_rows == 4 * 3 * 2 * 4


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--distributed", "--coordinator", "notahost", "--num-processes", "1", "--process-id", "0"], "expected HOST:PORT"),
        (["--distributed", "--coordinator", "h:0", "--num-processes", "1", "--process-id", "0"], "a port 1-65535"),
        (["--distributed", "--coordinator", "::1:5000", "--num-processes", "1", "--process-id", "0"], "in brackets"),
        (["--cpu-devices", "0"], "--cpu-devices must be in 1 .."),
        (["--cpu-devices", "-1"], "--cpu-devices must be in 1 .."),
        (["--cpu-devices", "100000"], "--cpu-devices must be in 1 .."),
    ],
)
def test_bad_process_and_device_options_exit_2(tmp_path, capsys, flags, message):
    """A coordinator address without a port raised JAX's IndexError
    (a traceback), and --cpu-devices 0, -1 or 100000 ran or hung (an
    audit, 2026-12-24): both are checked before JAX starts."""
    from diffmuscle.cli import main

    config = Path(__file__).resolve().parents[1] / "examples" / "study_small.json"
    assert main(["study", str(config), "--out", str(tmp_path / "o"), "--no-plots", "--quiet", *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_a_trial_beyond_a_full_turn_is_diverged():
    """A closed loop that ran away to a huge but finite angle (rms up to
    2e19 deg, h2 < 0 on a light load: an audit, 2026-12-24) was "ok" and
    its rms poisoned the means: beyond `RUNAWAY_RMS_DEG` it is diverged, as
    a NaN or infinite rms is, and its rms missing."""
    from diffmuscle.control import RUNAWAY_RMS_DEG
    from diffmuscle.study.run import result_columns

    rms = np.array([0.0, 12.5, RUNAWAY_RMS_DEG, np.nextafter(RUNAWAY_RMS_DEG, np.inf), 2e19, np.inf, np.nan])
    out = result_columns({"rms_deg": rms})
    assert list(out["status"]) == ["ok", "ok", "ok", "diverged", "diverged", "diverged", "diverged"]
    np.testing.assert_array_equal(out["rms_deg"][:3], rms[:3])
    assert np.all(np.isnan(out["rms_deg"][3:]))
