"""`diffmuscle reproduce --quick`: the pipeline, its Table II ordering, its
files (results.json against results.csv) and their atomic writing.

One quick run (module-scoped) serves every test."""

import csv
import json
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle import cli
from diffmuscle.control import compensate, paper_reference
from diffmuscle.io import InputError, shipped_params
from diffmuscle.load import SecondOrderLoad
from diffmuscle.reproduce import (
    CONTROLLERS,
    PAPER_TABLE_II,
    TABLE_I_B_SPREADS,
    ReproduceConfig,
    output,
    perturb_truth,
    run_reproduce,
)


@pytest.fixture(scope="module")
def quick():
    return run_reproduce(ReproduceConfig.quick_config(seed=0))


@pytest.fixture(scope="module")
def out_dir(quick, tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "run"
    output.write_outputs(quick, out, figures=True, formats=("png", "pdf"))
    return out


def _csv_rows(out_dir):
    with open(out_dir / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_table_ii_ordering_as_in_the_paper(quick):
    """Issue 4's acceptance: D lowest, A highest, B and C between (means)."""
    m = {k: float(np.mean(quick.rms_deg[k])) for k in CONTROLLERS}
    assert all(np.all(np.isfinite(quick.rms_deg[k])) for k in CONTROLLERS)
    assert m["D"] < min(m["B"], m["C"]) and max(m["B"], m["C"]) < m["A"], m
    assert quick.ordering_holds()
    # the paired sign tests agree on the extremes: D beats every other, A loses to every other
    by_pair = {(t.a, t.b): t for t in quick.sign_tests}
    for other in ("A", "B", "C"):
        t = by_pair[(other, "D")]
        assert t.n_plus > t.n_minus
    for other in ("B", "C", "D"):
        t = by_pair[("A", other)]
        assert t.n_plus > t.n_minus


def test_rms_is_the_papers_score(quick):
    """Each trial's rms equals sqrt(mean_k>=2 (r_{k-2} - phi_k)^2) from its own arrays."""
    for name in CONTROLLERS:
        tr = quick.trials[name]
        r, phi = np.asarray(tr.reference_deg), np.asarray(tr.angle_deg)
        expected = np.sqrt(np.mean((r[:, :-2] - phi[:, 2:]) ** 2, axis=1))
        np.testing.assert_allclose(quick.rms_deg[name], expected, rtol=1e-12)
        np.testing.assert_allclose(r, quick.references_deg, rtol=0, atol=0)


def test_grid_and_perturbations(quick):
    cfg, g = quick.config, quick.grid
    n_loads = len(cfg.C_deg_per_Nm) * len(cfg.zeta) * len(cfg.f_n_hz)
    assert g.n_trials == n_loads * cfg.n_perturbations
    truth = quick.truth
    # the truth rests at rest_angle_deg on every load: (phi_nom + C*M_p0)/(1 + C/C_p)
    M_p0, C_p = float(truth.passive.M_p0_Nm), float(truth.passive.C_p_deg_per_Nm)
    np.testing.assert_allclose((g.phi_nom_deg + g.C_deg_per_Nm * M_p0) / (1 + g.C_deg_per_Nm / C_p), cfg.rest_angle_deg)
    # every plant within one s.d. of the truth (uniform draws), its own rest angle used by the reference
    for p, plant in enumerate(g.plants):
        assert abs(float(plant.f_an_hz) - float(truth.f_an_hz)) <= TABLE_I_B_SPREADS["f_an_hz"] + 1e-12
        assert abs(float(plant.passive.C_p_deg_per_Nm) - C_p) <= TABLE_I_B_SPREADS["C_p_deg_per_Nm"] + 1e-9
        assert float(plant.f_velocity.h2_s_per_deg) >= 0.0
        rows = g.perturbation == p
        mp, cp = float(plant.passive.M_p0_Nm), float(plant.passive.C_p_deg_per_Nm)
        rest = (g.phi_nom_deg[rows] + g.C_deg_per_Nm[rows] * mp) / (1 + g.C_deg_per_Nm[rows] / cp)
        np.testing.assert_allclose(quick.references_deg[rows, 0], rest, rtol=1e-12)


def test_perturb_truth_closed_form():
    truth = shipped_params()
    s = TABLE_I_B_SPREADS
    p = perturb_truth(
        truth, {"C_p_deg_per_Nm": 1.0, "f_an_hz": -0.5, "h2_s_per_deg": -1.0, "tau_s": 1.0}, s, passive_pivot_deg=100.0
    )
    assert float(p.passive.C_p_deg_per_Nm) == pytest.approx(2800.0)
    # the passive line turns about 100 deg: the torque there is unchanged
    assert float(p.passive(100.0)) == pytest.approx(float(truth.passive(100.0)), abs=1e-15)
    f_an = float(truth.f_an_hz) - 0.1
    assert float(p.a) == pytest.approx(math.exp(-2 * math.pi * f_an * 0.1), rel=1e-12)
    assert float(p.f_velocity.h2_s_per_deg) == 0.0  # 0 - 0.002 clipped at 0
    assert float(p.f_velocity.tau_s) == pytest.approx(1.09 + 0.05)
    q = perturb_truth(truth, {"M_p0_Nm": 1.0, "C_p_deg_per_Nm": -1.0}, s, passive_pivot_deg=None)
    assert float(q.passive.M_p0_Nm) == pytest.approx(0.04) and float(q.passive.C_p_deg_per_Nm) == pytest.approx(1200.0)
    with pytest.raises(InputError, match="invalid"):
        perturb_truth(truth, {"C_p_deg_per_Nm": -3.0}, s)


def test_paper_reference_with_a_chosen_excursion():
    r10 = np.asarray(paper_reference(90.0, 0.1, 150, jnp.asarray(10.0)))
    t = np.arange(150) * 0.1
    # hold 1 s, up 10 deg/s for 1 s, hold 4 s, down 10 deg/s, hold
    closed = 90.0 + np.clip(10.0 * (t - 1.0), 0, 10) - np.clip(10.0 * (t - 6.0), 0, 10)
    np.testing.assert_allclose(r10, closed, rtol=0, atol=1e-12)
    r25 = np.asarray(paper_reference(91.5, 0.1, 150))
    assert r25.max() == pytest.approx(116.5) and r25[0] == 91.5 and r25[-1] == pytest.approx(91.5)


def test_excursions_keep_the_feedforward_below_its_limit(quick):
    """The chosen excursion is the largest candidate whose compensator input
    (on the dynamic fit) stays <= max_u_feedforward; checked with an unbatched compensate."""
    cfg, g = quick.config, quick.grid
    model = quick.identification.dynamic.params
    for i in (int(np.argmin(quick.excursion_deg)), int(np.argmax(quick.excursion_deg))):
        load = SecondOrderLoad.from_natural(g.C_deg_per_Nm[i], g.zeta[i], g.f_n_hz[i], g.phi_nom_deg[i], cfg.model_transform)
        E = float(quick.excursion_deg[i])
        u = compensate(model, load, paper_reference(cfg.rest_angle_deg, 0.1, 150, E), 0).u_raw
        assert float(jnp.max(u)) <= cfg.max_u_feedforward
        if E < cfg.excursion_deg:
            u_next = compensate(model, load, paper_reference(cfg.rest_angle_deg, 0.1, 150, E + cfg.excursion_step_deg), 0).u_raw
            assert float(jnp.max(u_next)) > cfg.max_u_feedforward
    assert np.min(quick.excursion_deg) < cfg.excursion_deg  # C = 100 cannot follow 25 deg with this truth


def test_results_json_schema_and_csv_agree(out_dir, quick):
    res = json.loads((out_dir / "results.json").read_text())
    assert set(res) >= {"controllers", "paper", "sign_tests", "identified", "config", "trials", "timings_s"}
    assert res["paper"] == {k: dict(v) for k, v in PAPER_TABLE_II.items()}
    assert res["paper"]["D"]["mean_deg"] == 1.0 and res["paper"]["A"]["sd_deg"] == 1.0
    rows = _csv_rows(out_dir)
    assert len(rows) == len(CONTROLLERS) * quick.grid.n_trials
    for name in CONTROLLERS:
        c = res["controllers"][name]
        assert set(c) >= {"rms_deg", "mean_deg", "sd_deg"}
        mine = [r for r in rows if r["controller"] == name]
        assert [int(r["trial"]) for r in mine] == list(range(quick.grid.n_trials))
        rms_csv = np.array([float(r["rms_deg"]) for r in mine])
        assert c["rms_deg"] == rms_csv.tolist()  # the same numbers, bit for bit
        assert c["mean_deg"] == pytest.approx(float(np.mean(rms_csv)), rel=1e-12)
        assert c["sd_deg"] == pytest.approx(float(np.std(rms_csv, ddof=1)), rel=1e-12)
        assert c["n"] == rms_csv.size
        for r, C, z, f, p in zip(
            mine, quick.grid.C_deg_per_Nm, quick.grid.zeta, quick.grid.f_n_hz, quick.grid.perturbation, strict=True
        ):
            assert (float(r["C_deg_per_Nm"]), float(r["zeta"]), float(r["f_n_hz"]), int(r["perturbation"])) == (C, z, f, p)
    # the sign tests, recomputed from the CSV by hand: counts and 2*sum C(n,k)/2^n
    by_ctrl = {k: np.array([float(r["rms_deg"]) for r in rows if r["controller"] == k]) for k in CONTROLLERS}
    pairs = [(a, b) for i, a in enumerate(CONTROLLERS) for b in CONTROLLERS[i + 1 :]]
    assert [(t["a"], t["b"]) for t in res["sign_tests"]] == pairs
    for t in res["sign_tests"]:
        x, y = by_ctrl[t["a"]], by_ctrl[t["b"]]
        n_plus, n_minus = int(np.sum(x > y)), int(np.sum(x < y))
        assert (t["n_plus"], t["n_minus"]) == (n_plus, n_minus)
        n = n_plus + n_minus
        p = min(1.0, 2 * sum(math.comb(n, k) for k in range(min(n_plus, n_minus) + 1)) / 2**n)
        assert t["p_value"] == pytest.approx(p, rel=1e-12)
        assert t["significant"] == (p < 0.05)
    # the identified parameters and the config are there, readable as MODEL.md parameter objects
    assert res["identified"]["gradient_dynamic"]["params"]["f_velocity"]["kind"] == "dynamic"
    assert res["identified"]["gradient_two_line"]["params"]["f_velocity"]["kind"] == "two_line"
    assert res["config"]["quick"] is True and res["config"]["seed"] == 0


def test_identification_is_close_to_the_truth(quick):
    truth, dyn = quick.truth, quick.identification.dynamic.params
    assert float(dyn.a) == pytest.approx(float(truth.a), rel=0.02)
    assert float(dyn.f_velocity.h1) == pytest.approx(float(truth.f_velocity.h1), abs=0.01)
    assert float(dyn.f_velocity.tau_s) == pytest.approx(float(truth.f_velocity.tau_s), rel=0.1)


def test_files_and_figures_written(out_dir):
    names = {p.name for p in out_dir.iterdir()}
    figs = {"fig07_burst_responses.png", "fig10_velocity_torque.png"} | {
        f"fig{n}_controller_{k}.png" for k, n in output.FIGURE_NUMBERS.items()
    }
    assert figs <= names
    assert {"results.json", "results.csv", "table.txt", "truth.json", "fit_dynamic.json", "fit_two_line.json"} <= names
    for f in figs:
        assert (out_dir / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out_dir / f).with_suffix(".pdf").read_bytes()[:5] == b"%PDF-"  # --format pdf: next to the PNG
    assert not any(p.suffix == ".svg" for p in out_dir.iterdir())
    assert not [p for p in out_dir.parent.iterdir() if p.name.startswith(".")]  # no temporary folders left


def test_failure_leaves_no_folder(quick, tmp_path, monkeypatch):
    def broken(result):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(output, "make_figures", broken)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="figure failed"):
        output.write_outputs(quick, out, figures=True)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # nor a temporary one
    # an existing folder survives a failed rewrite untouched
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(RuntimeError):
        output.write_outputs(quick, out, figures=True)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_cli_quick_is_deterministic(quick, tmp_path, capsys):
    """The command (compiled functions reused from the fixture's run) gives the same numbers."""
    out = tmp_path / "cli"
    assert cli.main(["reproduce", "--quick", "--no-figures", "--seed", "0", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "Table II" in printed.out and "sign tests" in printed.out
    assert "gradient fits" in printed.err  # the progress display
    res = json.loads((out / "results.json").read_text())
    for name in CONTROLLERS:
        np.testing.assert_allclose(res["controllers"][name]["rms_deg"], quick.rms_deg[name], rtol=1e-9)
    assert not any(p.suffix == ".png" for p in out.iterdir())


def test_cli_figures_drawn_beside_the_run_are_the_same_bytes(quick, out_dir, tmp_path, capsys):
    """The command draws its figures in a background thread (Figs. 7 and 10
    from when the identification is known): the same files, byte for byte,
    as `write_outputs` drawing them all at the end, and no thread left."""
    out = tmp_path / "cli"
    assert cli.main(["reproduce", "--quick", "--seed", "0", "--format", "png,pdf", "--out", str(out)]) == 0
    capsys.readouterr()
    figures = sorted(p.name for p in out_dir.iterdir() if p.suffix in (".png", ".pdf"))
    assert len(figures) == 12
    assert sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".pdf")) == figures
    for name in figures:
        assert (out / name).read_bytes() == (out_dir / name).read_bytes(), name
    assert not [t for t in threading.enumerate() if t.name.startswith("diffmuscle-figures")]


def test_figure_drawing_queues_in_one_thread_and_raises_in_the_caller(quick, tmp_path):
    drawn_in = []

    def figs():
        drawn_in.append(threading.current_thread().name)
        return output.identification_figures(quick.truth, quick.config, quick.identification)

    with output.FigureDrawing(("png",)) as drawing:
        drawing.submit(figs)
        drawing.submit(lambda: output.controller_figures(quick))
        encoded = drawing.encoded()
    assert drawn_in[0].startswith("diffmuscle-figures")
    assert list(encoded) == ["fig07_burst_responses", "fig10_velocity_torque"] + [
        f"fig{n}_controller_{k}" for k, n in output.FIGURE_NUMBERS.items()
    ]
    # an error of a figure is raised by `encoded`, in the caller's thread, and writes no folder
    out = tmp_path / "run"
    with output.FigureDrawing(("png",)) as drawing:
        drawing.submit(lambda: (_ for _ in ()).throw(RuntimeError("figure failed")))
        with pytest.raises(RuntimeError, match="figure failed"):
            output.write_outputs(quick, out, figures=True, drawing=drawing)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with output.FigureDrawing(("png",)) as drawing, pytest.raises(ValueError, match="drawing encodes"):
        output.write_outputs(quick, out, figures=True, formats=("svg",), drawing=drawing)
    assert not out.exists()


def test_stage_totals_count_from_the_run_s_start():
    """`write_outputs`' figures stage reports the run's total, not its own
    (it printed "figures: 1.9 s (total 1.9 s)" after an 18 s run)."""
    import re
    import time

    from diffmuscle.reproduce.pipeline import Stages

    said = []
    Stages(said.append, t0=time.perf_counter() - 100.0).run("figures", lambda: None)
    assert said[0] == "figures ..."
    dt, total = (float(x) for x in re.fullmatch(r"figures: ([0-9.]+) s \(total ([0-9.]+) s\)", said[-1]).groups())
    assert 100.0 <= total <= 100.0 + dt + 1.0
    said.clear()
    Stages(said.append).run("figures", lambda: None)
    dt, total = (float(x) for x in re.fullmatch(r"figures: ([0-9.]+) s \(total ([0-9.]+) s\)", said[-1]).groups())
    assert total <= dt + 1.0


def test_config_errors():
    with pytest.raises(InputError, match="n_perturbations"):
        ReproduceConfig(n_perturbations=0)
    with pytest.raises(InputError, match="spreads"):
        ReproduceConfig(spreads=(("nonsense", 1.0),))
    with pytest.raises(InputError, match="model_transform"):
        ReproduceConfig(model_transform="bilinear")
    with pytest.raises(InputError, match="C_deg_per_Nm"):
        ReproduceConfig(C_deg_per_Nm=(-1.0,))


def test_needs_x64():
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(InputError, match="float64"):
            run_reproduce(ReproduceConfig.quick_config())
    finally:
        jax.config.update("jax_enable_x64", True)


def test_non_finite_results_are_empty_cells_and_null():
    """Issue 12: results.csv wrote ``nan``/``inf`` for a diverged trial; it
    now has a ``status`` of ``diverged`` and an empty rms cell, and
    results.json writes null for every NaN or infinite number."""
    from types import SimpleNamespace

    n = 2
    grid = SimpleNamespace(
        n_trials=n,
        perturbation=np.array([0, 1]),
        C_deg_per_Nm=np.array([100.0, 200.0]),
        zeta=np.ones(n),
        f_n_hz=np.ones(n),
        phi_nom_deg=np.full(n, 85.0),
        rest_angle_deg=np.array([84.0, np.nan]),
    )
    trials = {k: SimpleNamespace(n_saturated_low=np.zeros(n, int), n_saturated_high=np.zeros(n, int)) for k in CONTROLLERS}
    rms = {k: np.array([1.5, np.inf if k == "A" else np.nan]) for k in CONTROLLERS}
    result = SimpleNamespace(grid=grid, trials=trials, rms_deg=rms, excursion_deg=np.array([25.0, -np.inf]))
    rows = list(csv.DictReader(output.results_csv(result).splitlines()))
    assert [r["status"] for r in rows] == ["ok", "diverged"] * len(CONTROLLERS)
    assert {r["rms_deg"] for r in rows[1::2]} == {""} and {r["rest_angle_deg"] for r in rows[1::2]} == {""}
    assert float(rows[0]["rms_deg"]) == 1.5
    for r in rows:
        for cell in r.values():
            try:
                assert math.isfinite(float(cell)), cell
            except ValueError:
                pass  # text or empty
    doc = output._finite_or_none({"mean_deg": math.nan, "xs": [1.0, math.inf, (2.0, -math.inf)], "n": 3, "ok": True})
    assert doc == {"mean_deg": None, "xs": [1.0, None, [2.0, None]], "n": 3, "ok": True}
    json.dumps(doc, allow_nan=False)


def test_cli_bad_format_exits_2(tmp_path, capsys):
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        cli.main(["reproduce", "--quick", "--format", "pdf,jpg", "--out", str(out)])
    assert e.value.code == 2
    assert "unknown figure format 'jpg'" in capsys.readouterr().err
    assert not out.exists()
