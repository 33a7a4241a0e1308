"""The experiment design: its information against finite differences of an
independent simulation, the criterion, the budget and bounds, the command."""

from __future__ import annotations

import json
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle import design, io, protocols
from diffmuscle.cli import main
from diffmuscle.simulate import simulate_imposed

# A small rig grid: few candidates, so a design takes seconds.
SMALL = design.RigLimits(
    pulse_width_us=(50.0, 200.0),
    angle_deg=(80.0, 120.0),
    ramp_speed_deg_per_s=(5.0, 40.0),
    C_deg_per_Nm=(150.0, 300.0),
    zeta=(1.0, 1.0),
    f_n_hz=(2.0, 3.0),
    n_pulse_widths=4,
    n_angles=3,
    n_speeds=2,
    n_C=2,
    n_zeta=1,
    n_f_n=2,
    n_load_levels=1,
    durations_s=(2.0,),
)


def _leaf_getters(p):
    """(getter, index) per designed scalar, in `parameter_labels` order (independent of design.py)."""
    out = [(lambda q: q.a, None), (lambda q: q.f_velocity.tau_s, None), (lambda q: q.f_velocity.h1, None)]
    out += [(lambda q: q.f_velocity.h2_s_per_deg, None), (lambda q: q.passive.M_p0_Nm, None)]
    out += [(lambda q: q.passive.C_p_deg_per_Nm, None)]
    out += [(lambda q: q.f_angle.torque_Nm, i) for i in range(p.f_angle.torque_Nm.shape[0])]
    out += [(lambda q: q.recruitment.u, i) for i in range(1, p.recruitment.u.shape[0] - 1)]
    return out


def _bumped(p, getter, i, h):
    x = getter(p)
    return eqx.tree_at(getter, p, x + h if i is None else x.at[i].add(h))


def test_information_matches_finite_differences(truth):
    # between them the trials inform every knot: u[1..2] (90 us), u[3..4] (135 us), u[5] (185 us)
    trials = [
        protocols.isometric_train(truth, 90.0, 85.0, duration_s=1.0, rest_after_s=0.5),
        protocols.isometric_train(truth, 135.0, 125.0, duration_s=1.0, rest_after_s=0.5),
        protocols.isokinetic_ramp(truth, 20.0, isometric_s=1.0, hold_s=1.0),
        protocols.loaded_burst(truth, protocols.PAPER_LOADS[0], pulse_width_us=185.0, duration_s=1.5),
    ]
    sigma = 0.003
    info = design.trial_information(truth, trials, design.DESIGN_NAMES, sigma)
    labels = design.parameter_labels(truth, design.DESIGN_NAMES)
    assert info.shape == (4, len(labels), len(labels))
    # central differences of the imposed simulator, all bumped parameter sets in one vmap per trial
    getters = _leaf_getters(truth)
    steps = [1e-6 * max(abs(float(g(truth) if i is None else g(truth)[i])), 1e-3) for g, i in getters]
    bumped = [_bumped(truth, g, i, sgn * h) for (g, i), h in zip(getters, steps, strict=True) for sgn in (1.0, -1.0)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *bumped)
    expected = []
    for trial in trials:
        angle, pw = jnp.asarray(trial.angle_deg), jnp.asarray(trial.pulse_width_us)
        torque = np.asarray(jax.vmap(lambda q, a=angle, w=pw: simulate_imposed(q, a, q.recruitment(w)).torque_Nm)(stacked))
        J = (torque[0::2] - torque[1::2]).T / (2.0 * np.asarray(steps))
        expected.append(J.T @ J / sigma**2)
    expected = np.stack(expected)
    # each parameter in units of its whole information over the trials
    s = 1.0 / np.sqrt(np.diagonal(expected.sum(axis=0)))
    assert np.all(np.isfinite(s))
    np.testing.assert_allclose(info * s[:, None] * s[None, :], expected * s[:, None] * s[None, :], atol=1e-7)
    # an isometric train at 125 deg says nothing about f_angle at 80 deg nor about tau
    assert info[1][6, 6] * s[6] ** 2 < 1e-20 and info[1][1, 1] == 0.0


def test_information_does_not_retrace_for_new_values(truth, monkeypatch):
    trials = [protocols.isometric_train(truth, 120.0, 100.0, duration_s=1.0), protocols.isokinetic_ramp(truth, 30.0)]
    calls = []
    real = design.residuals

    def counted(*args, **kwargs):
        calls.append(1)  # runs only while `_information` is traced
        return real(*args, **kwargs)

    monkeypatch.setattr(design, "residuals", counted)
    first = design.trial_information(truth, trials, ("a", "h1", "f_angle"), 0.002)
    traced = len(calls)
    other = eqx.tree_at(lambda p: (p.a, p.f_velocity.h1), truth, (jnp.asarray(0.3), jnp.asarray(0.75)))
    second = design.trial_information(other, trials, ("a", "h1", "f_angle"), 0.003)
    assert traced >= 1 and len(calls) == traced
    assert not np.allclose(first, second)


def test_criterion_closed_form():
    d = np.array([4.0, 9.0, 25.0])
    s = np.array([0.5, 2.0, 1.0])
    info = jnp.asarray(np.diag(d))[None]
    D = float(design.criterion(info, jnp.asarray(s)[None], "D"))
    A = float(design.criterion(info, jnp.asarray(s)[None], "A"))
    np.testing.assert_allclose(D, np.sum(np.log(d * s**2)), rtol=1e-8)
    np.testing.assert_allclose(A, -np.sum(1.0 / (d * s**2)), rtol=1e-6)
    np.testing.assert_allclose(design.predicted_standard_errors(np.diag(d)), 1.0 / np.sqrt(d))
    m = np.array([[4.0, 1.0], [1.0, 3.0]])
    np.testing.assert_allclose(design.predicted_standard_errors(m), np.sqrt(np.diag(np.linalg.inv(m))))
    # a parameter the information does not fix has no SE; the others keep theirs
    singular = np.array([[4.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 9.0]])
    se = design.predicted_standard_errors(singular)
    assert np.isnan(se[0]) and np.isnan(se[1]) and se[2] == pytest.approx(1.0 / 3.0)


def _spd(rng, G, p):
    A = rng.normal(size=(G, p + 3, p))
    return np.einsum("gnp,gnq->gpq", A, A)


def test_criterion_R_against_numpy():
    rng = np.random.default_rng(4)
    G, p = 2, 4
    info, ref = _spd(rng, G, p), 0.5 * _spd(rng, G, p)
    se_ref = np.sqrt(np.diagonal(np.linalg.inv(ref), axis1=-2, axis2=-1))  # the reference's standard errors
    log_ratio = np.log(np.diagonal(np.linalg.inv(info), axis1=-2, axis2=-1) / se_ref**2)
    got = np.asarray(design.log_variance_ratios(jnp.asarray(info), jnp.asarray(se_ref)))
    np.testing.assert_allclose(got, log_ratio, rtol=1e-6, atol=1e-8)
    for b in (1.0, 30.0):
        m = np.max(b * log_ratio)
        expected = -(m + np.log(np.sum(np.exp(b * log_ratio - m)))) / b
        R = float(design.criterion(jnp.asarray(info), jnp.asarray(se_ref), "R", b))
        np.testing.assert_allclose(R, expected, rtol=1e-6)
        # a smooth maximum: above the hard one by at most log(G*p)/b
        assert log_ratio.max() <= -R <= log_ratio.max() + np.log(G * p) / b + 1e-9
    # the reference itself scores log 1 on every ratio; twice its information, log 1/2
    R_ref = float(design.criterion(jnp.asarray(2.0 * ref), jnp.asarray(se_ref), "R", 1e4))
    np.testing.assert_allclose(R_ref, np.log(2.0), atol=1e-3)
    with pytest.raises(ValueError, match="D, A or R"):
        design.criterion(jnp.asarray(info), jnp.asarray(se_ref), "E")


def test_exchanges_and_coverage_in_rounding():
    rng = np.random.default_rng(1)
    C, p = 8, 3
    A = rng.normal(size=(C, 4, p)) * rng.uniform(0.2, 2.0, size=(C, 1, 1))
    infos = np.einsum("cnp,cnq->cpq", A, A)[None]
    scales = np.ones((1, p))
    n = np.array([20, 30, 40, 50, 20, 30, 40, 50])
    w = np.zeros(C)
    budget = 160
    plain = design.round_design(w, infos, scales, n, budget, kind="R", max_exchanges=0)
    better = design.round_design(w, infos, scales, n, budget, kind="R")

    def R(reps):
        return float(design.criterion(jnp.asarray(np.einsum("c,gcpq->gpq", reps.astype(float), infos)), jnp.asarray(scales), "R"))

    assert np.sum(better * n) <= budget and np.sum(plain * n) <= budget
    assert R(better) >= R(plain) - 1e-12
    # no single exchange improves the result further (within the budget)
    for r in np.flatnonzero(better > 0):
        for c in range(C):
            trial = better.copy()
            trial[r] -= 1
            trial[c] += 1
            if c != r and np.sum(trial * n) <= budget:
                assert R(trial) <= R(better) + 1e-9 * abs(R(better))
    # coverage: candidates 0-3 are trains at 60, 100, 140, 180 us that inform little, so that
    # unforced the design leaves a gap; forced, no gap over 45 us in [40, 200]
    weak = infos * np.where(np.arange(C) < 4, 1e-4, 1.0)[None, :, None, None]
    pw = np.array([60.0, 100.0, 140.0, 180.0, np.nan, np.nan, np.nan, np.nan])

    def widest(reps):
        x = np.sort(np.concatenate([[40.0, 200.0], pw[(reps > 0) & np.isfinite(pw)]]))
        return np.max(np.diff(x))

    free_design = design.round_design(w, weak, scales, n, budget, kind="R")
    covered = design.round_design(w, weak, scales, n, budget, kind="R", cover=(pw, 40.0, 200.0, 45.0))
    assert widest(free_design) > 45.0 and widest(covered) <= 45.0 and np.sum(covered * n) <= budget


@pytest.fixture(scope="module")
def small_design(truth):
    return design.design_protocol([truth], 600, limits=SMALL, steps=300, refine_rounds=0)


@pytest.fixture(scope="module")
def small_design_R(truth):
    return design.design_protocol([truth], 600, limits=SMALL, steps=300, kind="R", refine_rounds=1)


def test_minimax_design_ratios_against_methods_b(truth, small_design, small_design_R):
    r = small_design_R
    assert r.kind == "R" and r.criterion["rounded"] > r.criterion["relaxed_start"] + 0.1
    # the ratios, from the information of the simulated design and of Methods B
    sigma = 0.01 * protocols.max_isometric_torque_Nm(truth)
    se = design.predicted_standard_errors(
        design.trial_information(truth, design.design_experiment(r, truth).trials, design.DESIGN_NAMES, sigma).sum(axis=0)
    )
    mb = protocols.identification_experiment(truth)
    se_b = design.predicted_standard_errors(design.trial_information(truth, mb.trials, design.DESIGN_NAMES, sigma).sum(axis=0))
    np.testing.assert_allclose([r.se_ratio[k] for k in r.labels], se / se_b, rtol=1e-6)
    np.testing.assert_allclose(r.criterion["max_se_ratio"], np.max(se / se_b), rtol=1e-6)
    # the rounded criterion is the smooth maximum of the log variance ratios (sharpness 100), to
    # the criterion's ridge (1e-10 on the scaled information) and the eigensolver's rounding
    worst = np.log(np.max(se / se_b) ** 2)
    assert worst - 1e-6 <= -r.criterion["rounded"] <= worst + np.log(se.size) / 100 + 1e-6
    # at the same budget R's worst ratio is no worse than the D design's
    assert r.criterion["max_se_ratio"] <= max(small_design.se_ratio.values()) + 1e-9


@pytest.mark.parametrize("which", ["small_design", "small_design_R"])
def test_design_improves_respects_budget_and_bounds(truth, which, request):
    r = request.getfixturevalue(which)
    assert r.criterion["relaxed"] > r.criterion["relaxed_start"] + (1.0 if r.kind == "D" else 0.1)
    assert r.history[-1] >= r.history[0]
    assert 0 < r.n_samples <= 600
    exp = design.design_experiment(r, truth)
    assert (
        sum(t.n_samples for t in exp.trials)
        == r.n_samples
        == sum(
            rep * spec_n
            for rep, spec_n in zip(r.repetitions, [design.spec_trial(s, truth).n_samples for s in r.specs], strict=True)
        )
    )
    assert len({t.name for t in exp.trials}) == len(exp.trials)
    lo_pw, hi_pw = SMALL.pulse_width_us
    for t in exp.trials:
        pw = t.pulse_width_us[t.pulse_width_us > 0]
        assert np.all((pw >= lo_pw - 1e-9) & (pw <= hi_pw + 1e-9)), t.name
        lo, hi = SMALL.angle_deg if t.protocol != "load" else SMALL.load_angle_deg
        assert lo - 1e-9 <= t.angle_deg.min() and t.angle_deg.max() <= hi + 1e-9, t.name
        if t.protocol == "imposed" and np.any(t.pulse_width_us > 0):
            speed = np.abs(np.diff(t.angle_deg)) / 0.1
            if t.name.startswith("ramp_"):  # the ramps' speeds are on the grid; shaped sequences may move slower
                assert np.all(speed[speed > 1e-9] >= SMALL.ramp_speed_deg_per_s[0] - 1e-9), t.name
            assert np.all(speed <= SMALL.ramp_speed_deg_per_s[1] + 1e-9), t.name
    for s in r.specs:
        if s.kind == "loaded_burst":
            load = s.settings["load_spec"]
            assert SMALL.C_deg_per_Nm[0] <= load["C_deg_per_Nm"] <= SMALL.C_deg_per_Nm[1]
            assert SMALL.f_n_hz[0] <= load["f_n_hz"] <= SMALL.f_n_hz[1]
    assert sum(rep for s, rep in zip(r.specs, r.repetitions, strict=True) if s.kind == "loaded_burst") >= 2
    # the predicted SEs are those of the information of the simulated design
    sigma = 0.01 * protocols.max_isometric_torque_Nm(truth)
    se = design.predicted_standard_errors(design.trial_information(truth, exp.trials, design.DESIGN_NAMES, sigma).sum(axis=0))
    np.testing.assert_allclose(se, [r.predicted_se[k] for k in r.labels], rtol=1e-8)


def test_grown_design_round_trips_through_design_json(truth, small_design_R):
    r = small_design_R  # grown by one round of shaped sequences
    ref = r.refinement
    assert ref["rounds"] >= 1 and ref["added"] >= 1
    assert any(s.kind == "imposed_sequence" for s in r.specs)
    # the grown library's relaxed optimum is at least the grid's (Adam's tolerance)
    assert ref["relaxed"] >= ref["relaxed_library"] - 1e-3
    assert ref["relaxed_max_se_ratio"] == pytest.approx(np.exp(-ref["relaxed"] / 2), rel=0.05)
    assert ref["budget_for_ratio_1_samples"] == pytest.approx(600 * ref["relaxed_max_se_ratio"] ** 2, rel=1e-9)
    d = json.loads(json.dumps(r.to_dict()))
    pairs = design.specs_from_dict(d)
    assert [s.to_dict() for s, _ in pairs] == [s.to_dict() for s in r.specs]
    exp = design.design_experiment(d, truth)
    assert sum(t.n_samples for t in exp.trials) == r.n_samples


def test_rounding_keeps_whole_repetitions_and_fills_the_budget(truth, small_design):
    rng = np.random.default_rng(0)
    C, p = 5, 3
    A = rng.normal(size=(C, 4, p))
    infos = np.einsum("cnp,cnq->cpq", A, A)[None]
    n = np.array([30, 50, 70, 40, 60])
    w = np.array([2.0, 1.0, 0.0, 3.0, 0.0])
    reps = design.round_design(w, infos, np.ones((1, p)), n, 500, max_exchanges=0)
    assert np.all(reps >= w) and np.sum(reps * n) <= 500
    assert 500 - np.sum(reps * n) < n.min()  # nothing more fits
    swapped = design.round_design(w, infos, np.ones((1, p)), n, 500)
    assert np.sum(swapped * n) <= 500 and 500 - np.sum(swapped * n) < n.min()


def test_design_refuses_bad_input(truth):
    with pytest.raises(ValueError, match="thr_deg_per_s"):
        design.design_protocol([truth], 600, free=["thr_deg_per_s"])
    with pytest.raises(ValueError, match="lo <= hi"):
        design.RigLimits(angle_deg=(120.0, 80.0))
    with pytest.raises(ValueError, match="budget"):
        design.design_protocol([truth], 5, limits=SMALL, steps=10)


def _run(argv):
    return main(["--no-cache", *argv])


def test_cli_writes_an_experiment_and_keeps_foreign_paths(tmp_path, capsys):
    assert _run(["design", "--budget-samples", "0", "--out", str(tmp_path / "a")]) == 2
    assert _run(["design", "--budget-samples", "500", "--free", "thr_deg_per_s", "--out", str(tmp_path / "a")]) == 2
    assert _run(["design", "--budget-samples", "500", "--angle-deg", "130,80", "--out", str(tmp_path / "a")]) == 2
    assert _run(["design", "--budget-samples", "500", "--refine-rounds", "-1", "--out", str(tmp_path / "a")]) == 2
    assert _run(["design", "--budget-samples", "500", "--guess", str(tmp_path / "none.json"), "--out", str(tmp_path / "a")]) == 2
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    assert _run(["design", "--budget-samples", "500", "--out", str(foreign)]) == 2
    assert (foreign / "keep.txt").read_text() == "mine" and sorted(p.name for p in foreign.iterdir()) == ["keep.txt"]
    assert not (tmp_path / "a").exists()
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 6

    out = tmp_path / "d"
    args = ["design", "--budget-samples", "600", "--steps", "200", "--refine-rounds", "1", "--quiet", "--out", str(out)]
    # a narrow rig: few candidates, so the design takes seconds
    args += ["--angle-deg", "85,115", "--ramp-speed-deg-per-s", "10,10", "--C-deg-per-Nm", "200,200", "--zeta", "1,1"]
    args += ["--f-n-hz", "2,2"]
    # 85-115 deg: f_angle's last knot (130 deg) is out of reach, and the design says so
    with warnings.catch_warnings():
        warnings.simplefilter("always", UserWarning)  # shown by the command's one-line printer
        assert _run(args) == 0
    assert "diffmuscle design: warning: within these rig limits the design carries no information on f_angle.torque_Nm[5]" in (
        capsys.readouterr().err
    )
    summary = json.loads((out / "design.json").read_text())
    assert summary["unidentified"] == ["f_angle.torque_Nm[5]"]
    assert summary["predicted_standard_errors"]["f_angle.torque_Nm[5]"] is None
    exp = io.read_experiment(out / "experiment")
    assert sum(t.n_samples for t in exp.trials) == summary["n_samples"] <= 600
    assert set(summary["predicted_standard_errors"]) == set(summary["methods_b"]["predicted_standard_errors"])

    synth = ["synth", "--truth", "cat_soleus_default", "--design", str(out), "--noise-torque-frac", "0.01", "--quiet"]
    assert _run([*synth, "--out", str(tmp_path / "s")]) == 0
    noisy = io.read_experiment(tmp_path / "s")
    assert [t.name for t in noisy.trials] == [t.name for t in exp.trials]
    assert not np.allclose(noisy.trials[0].torque_Nm, exp.trials[0].torque_Nm)
    summary["trials"][0]["kind"] = "teleport"
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "design.json").write_text(json.dumps(summary))
    capsys.readouterr()
    assert _run(["synth", "--truth", "cat_soleus_default", "--design", str(bad), "--out", str(tmp_path / "s3")]) == 2
    assert "trials[0].kind" in capsys.readouterr().err and not (tmp_path / "s3").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        # its own earlier output may be replaced (unrefined: the option was checked above with synth, and refining costs seconds)
        assert _run([*args, "--refine-rounds", "0"]) == 0
        assert json.loads((out / "design.json").read_text())["n_samples"] <= 600


# held-out members with h2 < 0 warn that a light load could run away; their trials stay in range
@pytest.mark.filterwarnings("ignore::diffmuscle.errors.StabilityWarning")
def test_family_design_is_well_conditioned_on_held_out_draws():
    from diffmuscle import truths

    rig = design.RigLimits(
        pulse_width_us=(40.0, 230.0), angle_deg=(80.0, 130.0), ramp_speed_deg_per_s=(5.0, 40.0), C_deg_per_Nm=(150.0, 300.0),
        zeta=(1.0, 1.0), f_n_hz=(2.0, 3.0), n_pulse_widths=9, n_angles=2, n_speeds=2, n_C=2, n_zeta=1, n_f_n=2,
        n_load_levels=1, durations_s=(1.0,),
    )  # fmt: skip
    reference = io.shipped_params()
    # the grid's coverage of the knots is what is checked here: no shaped sequences
    r = design.design_protocol(
        truths.truth_family(2, seed=3), 700, kind="R", limits=rig, reference=reference, steps=200, refine_rounds=0
    )
    assert r.n_samples <= 700
    pw = sorted({s.settings["pulse_width_us"] for s in r.specs if s.settings.get("pulse_width_us", 230.0) < 230.0})
    assert np.max(np.diff([40.0, *pw, 230.0])) <= 30.0
    for held_out in truths.truth_family(2, seed=11):
        sigma = 0.01 * protocols.max_isometric_torque_Nm(held_out)
        info = design.trial_information(held_out, design.design_experiment(r, held_out).trials, design.DESIGN_NAMES, sigma)
        info = info.sum(axis=0)
        assert np.all(np.isfinite(design.predicted_standard_errors(info)))
        d = np.sqrt(np.diag(info))
        assert np.linalg.cond(info / np.outer(d, d)) < 1e6


def test_bench_pools_each_members_spread():
    from diffmuscle.bench.design import _rows

    rng = np.random.default_rng(2)
    # two members with different truths (offsets) and spreads; the last column a thr found in one gap
    err = {k: [rng.normal(0.0, s, size=(6, 2)) + 5.0 * m for m, s in enumerate((1.0, 2.0))] for k in ("design", "methods_b")}
    for m in err["methods_b"]:
        m[:, 1] = 0.25
    pred = {k: [np.array([1.0]), np.array([2.0])] for k in ("design", "methods_b")}
    rows = _rows(["a", "thr_deg_per_s"], 1, err, pred)
    for key in ("design", "methods_b"):
        e = [m[:, 0] for m in err[key]]
        sd = np.sqrt((np.var(e[0], ddof=1) + np.var(e[1], ddof=1)) / 2)  # the offsets are not spread
        assert rows[0][f"{key}_sd_error"] == pytest.approx(sd)
        z = np.sqrt((np.var(e[0], ddof=1) + np.var(e[1] / 2.0, ddof=1)) / 2)
        assert rows[0][f"{key}_measured_over_predicted"] == pytest.approx(z)
        assert rows[0][f"{key}_predicted_se"] == pytest.approx(np.sqrt(2.5))
    assert rows[0]["design_over_methods_b"] == pytest.approx(rows[0]["design_sd_error"] / rows[0]["methods_b_sd_error"])
    assert rows[1]["methods_b_sd_error"] == 0.0 and rows[1]["design_over_methods_b"] is None
    # one value from every seed has sd 0 whatever its error: "no worse" also compares the rms errors
    err["design"] = [np.column_stack([m[:, 0], np.full(6, 0.5)]) for m in err["design"]]
    err["methods_b"] = [np.column_stack([m[:, 0], rng.normal(0.0, 0.1, 6)]) for m in err["methods_b"]]
    rows = _rows(["a", "thr_deg_per_s"], 1, err, pred)
    assert rows[1]["design_sd_error"] == 0.0 < rows[1]["methods_b_sd_error"]
    assert rows[1]["design_rms_error"] == pytest.approx(0.5) and not rows[1]["design_no_worse"]
    assert rows[1]["design_rms_over_methods_b"] == pytest.approx(0.5 / rows[1]["methods_b_rms_error"])
