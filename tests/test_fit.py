"""The gradient fit: its model along recorded angles, the reparameterisation,
recovery of a known truth from a perturbed start, thr's gap, no recompilation,
bad input, the fit block and the command."""

from __future__ import annotations

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import compiled_names

from diffmuscle import cli
from diffmuscle.bench.fit import _np_start_vector, np_residuals, perturbed_start, worst_relative_error
from diffmuscle.experiment import Experiment
from diffmuscle.identify import fit as F
from diffmuscle.identify import objective as O
from diffmuscle.identify import parameterisation as P
from diffmuscle.io import InputError, read_param_file, shipped_params, write_experiment, write_params
from diffmuscle.protocols import identification_experiment
from diffmuscle.simulate import simulate_imposed


@pytest.fixture(scope="module")
def truth():
    return P.as_float64(shipped_params())


@pytest.fixture(scope="module")
def experiment(truth):
    return identification_experiment(truth)


@pytest.fixture(scope="module")
def data(experiment):
    return F.pack_experiment(experiment)


@pytest.fixture(scope="module")
def fitted(experiment, truth):
    """One noise-free fit from a perturbed start (thr outside its gap), shared."""
    return F.fit(experiment, perturbed_start(truth, 0), quiet=True)


def test_teacher_torque_is_the_imposed_model(truth, experiment, data):
    u = O.stimulus_u(truth, data.stim, data.stim_is_pw)
    torque, v = F.teacher_torque(truth, data.angle_deg, u)
    for i in (7, 22):  # an imposed and a load trial (one compile per trial length)
        tr = experiment.trials[i]
        ref = simulate_imposed(truth, jnp.asarray(tr.angle_deg), tr.recruitment(truth))
        np.testing.assert_allclose(torque[i, : tr.n_samples], ref.torque_Nm, rtol=0, atol=1e-13)
        np.testing.assert_allclose(v[i, : tr.n_samples], ref.velocity_deg_per_s, rtol=0, atol=1e-11)
    # the noise-free synthetic torque is the teacher-forced model: zero loss at the truth
    assert float(F.loss_exact(truth, data, None)) < 1e-28


def test_loss_matches_independent_numpy_residuals(truth, data, experiment):
    start = perturbed_start(truth, 3)
    x = _np_start_vector(start)
    r_np = np_residuals(
        x,
        np.asarray(data.angle_deg),
        np.asarray(data.torque_Nm),
        np.asarray(data.stim),
        np.asarray(data.mask),
        float(data.torque_scale_Nm),
        experiment.T_sp_s,
        np.asarray(truth.f_angle.angle_deg),
        np.asarray(truth.recruitment.pulse_width_us),
    )
    r = np.asarray(F.residuals(start, data)).ravel()
    np.testing.assert_allclose(r, r_np, rtol=0, atol=1e-12)


def test_reparameterisation_roundtrip_and_constraints(truth):
    back = P.from_raw(P.to_raw(truth))
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(truth), strict=False):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    raw = P.to_raw(truth)
    rng = np.random.default_rng(1)
    wild = jax.tree.map(lambda x: x + 5.0 * jnp.asarray(rng.standard_normal(np.shape(x))), raw)
    p = P.from_raw(wild)
    u = np.asarray(p.recruitment.u)
    assert u[0] == 0.0 and u[-1] == 1.0 and np.all(np.diff(u) > 0)
    assert 0 < float(p.a) < 1 and 0 < float(p.f_velocity.h1) < 1
    assert float(p.f_velocity.tau_s) > 0 and float(p.passive.C_p_deg_per_Nm) > 0 and float(p.f_velocity.thr_deg_per_s) >= 0
    assert np.all(np.asarray(p.f_angle.torque_Nm) > 0)


def test_noise_free_fit_recovers_truth_from_perturbed_start(fitted, truth, experiment, data):
    res = fitted
    assert res.converged, res.message
    err, where = worst_relative_error(res.params, truth)
    assert err < 0.01, (err, where)
    # thr: the gap between the recorded velocities either side of the truth
    v = np.concatenate([np.diff(t.angle_deg) / experiment.T_sp_s for t in experiment.trials] + [np.zeros(1)])
    thr_true = float(truth.f_velocity.thr_deg_per_s)
    lo, hi = v[v <= thr_true].max(), v[v > thr_true].min()
    assert res.thr_interval_deg_per_s == (lo, hi)
    assert lo <= float(res.params.f_velocity.thr_deg_per_s) < hi
    assert "thr_deg_per_s" not in res.standard_errors
    assert res.loss < 1e-14


# The subset tests share one data shape (16 trials) and one free set, so
# they share one compilation.
SUBSET = {"a", "M_p0_Nm"}


def test_free_subset_keeps_the_rest_fixed(experiment, truth):
    start = eqx.tree_at(lambda p: (p.a, p.passive.M_p0_Nm), truth, (jnp.asarray(0.3), jnp.asarray(0.05)))
    res = F.fit(_short(experiment, 16), start, free=SUBSET, quiet=True)
    np.testing.assert_allclose(float(res.params.a), float(truth.a), rtol=1e-6)
    np.testing.assert_allclose(float(res.params.passive.M_p0_Nm), float(truth.passive.M_p0_Nm), rtol=1e-6)
    for get in (
        lambda p: p.f_angle.torque_Nm,
        lambda p: p.recruitment.u,
        lambda p: p.f_velocity.h1,
        lambda p: p.f_velocity.thr_deg_per_s,
    ):
        np.testing.assert_array_equal(get(res.params), get(start))
    assert set(res.standard_errors) == {"a", "M_p0_Nm"}
    assert res.thr_interval_deg_per_s is None


def test_two_line_fit_to_dynamic_truth(experiment, truth):
    start = F.convert_velocity(truth, "two_line")
    res = F.fit(experiment, start, velocity="two_line", quiet=True)
    assert res.params.f_velocity.kind == "two_line" and res.converged, res.message
    data = F.pack_experiment(experiment)
    # two lines cannot follow the dynamic factor's slow recovery: better, not exact
    assert res.loss < 0.9 * float(F.loss_exact(start, data, None))
    # a stationary point of the exact loss: central differences in the free reals
    for get in (lambda p: p.a, lambda p: p.f_velocity.h1, lambda p: p.f_velocity.h3_s_per_deg):
        x = float(get(res.params))
        h = 1e-6 * max(abs(x), 1e-3)
        lp = float(F.loss_exact(eqx.tree_at(get, res.params, jnp.asarray(x + h)), data, None))
        lm = float(F.loss_exact(eqx.tree_at(get, res.params, jnp.asarray(x - h)), data, None))
        assert abs(lp - lm) / (2 * h) * max(abs(x), 1e-3) < 1e-4 * res.loss + 1e-12
    # the two-line lines meet near the dynamic threshold, h1 near the dynamic one
    assert abs(float(res.params.f_velocity.h1) - float(truth.f_velocity.h1)) < 0.05


def _short(experiment, n=3):
    return Experiment(experiment.T_sp_s, experiment.trials[:n])


def test_nan_is_an_error_naming_trial_and_row_or_masked(experiment, truth):
    small = _short(experiment, 16)
    t = small.trials[2]
    torque = t.torque_Nm.copy()
    torque[5] = np.nan
    bad = Experiment(small.T_sp_s, small.trials[:2] + (t.replace(torque_Nm=torque),) + small.trials[3:])
    with pytest.raises(InputError, match=rf"trial '{t.name}': row 7 \(sample 5\), column torque_Nm"):
        F.pack_experiment(bad)
    masked = F.pack_experiment(bad, drop_nan=True)
    assert float(masked.mask[2, 5]) == 0.0 and float(masked.mask.sum()) == sum(x.n_samples for x in small.trials) - 1
    res = F.fit(bad, truth, free=SUBSET, drop_nan=True, quiet=True)
    assert np.isfinite(res.loss) and res.loss < 1e-20


def test_too_short_trial(experiment):
    t = experiment.trials[0]
    short = t.replace(t_s=t.t_s[:2], angle_deg=t.angle_deg[:2], torque_Nm=t.torque_Nm[:2], pulse_width_us=t.pulse_width_us[:2])
    with pytest.raises(InputError, match=f"trial '{t.name}': 2 samples"):
        F.pack_experiment(Experiment(experiment.T_sp_s, (short,)))


def test_unknown_free_name(experiment, truth):
    with pytest.raises(InputError, match="unknown free parameter"):
        F.fit(_short(experiment), truth, free={"a", "bogus"}, quiet=True)


def test_diverging_fit_reports_and_writes_no_nan(experiment, truth, tmp_path):
    t = experiment.trials[0]
    wild = t.replace(angle_deg=np.full_like(t.angle_deg, 1e160))
    bad = Experiment(experiment.T_sp_s, (wild,) + experiment.trials[1:16])
    res = F.fit(bad, truth, free=SUBSET, quiet=True)
    assert not res.converged and "diverged" in res.message
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(res.params))
    path = tmp_path / "p.json"
    write_params(path, res.params, fit=res.fit_block())  # allow_nan=False inside: would raise on NaN
    json.loads(path.read_text())


def test_fit_block_round_trip(fitted, tmp_path):
    block = fitted.fit_block()
    assert set(block) >= {"loss", "iterations", "converged", "standard_errors", "thr_interval_deg_per_s"}
    se = block["standard_errors"]
    assert len(se["f_angle.torque_Nm"]) == 6 and len(se["recruitment.u"]) == 7
    assert se["recruitment.u"][0] == 0.0 and se["recruitment.u"][-1] == 0.0
    path = tmp_path / "fit.json"
    write_params(path, fitted.params, fit=block)
    params, fit_back = read_param_file(path)
    assert fit_back == json.loads(json.dumps(block))
    np.testing.assert_allclose(float(params.a), float(fitted.params.a), rtol=1e-15)
    # noise-free load trials rest exactly until their first pulse: the baselines say 0
    assert block["angle_noise_deg"] < 1e-12 and block["angle_noise_source"] == "resting baselines"


def test_the_angle_noise_a_fit_assumes_and_where_it_came_from(experiment, data, truth):
    import dataclasses

    measured = F._measured_trials(experiment, data)
    assert measured.sum() == 12
    assert F._angle_noise(experiment, data, measured, 0.03) == (0.03, "given", None)
    recorded = dataclasses.replace(experiment, angle_noise_deg=0.05)
    assert F._angle_noise(recorded, data, measured, None) == (0.05, "experiment", None)
    assert F._angle_noise(recorded, data, measured, 0.03) == (0.03, "given", None)  # the argument wins
    assert F._angle_noise(experiment, data, np.zeros_like(measured), None) is None  # no load trials
    for seed in (1, 2):
        noisy = identification_experiment(truth, noise_angle_deg=0.02, noise_torque_frac=0.01, seed=seed)
        packed = F.pack_experiment(noisy)
        sd, source, warning = F._angle_noise(noisy, packed, measured, None)
        assert source == "resting baselines" and abs(sd / 0.02 - 1.0) < 0.25 and warning is None, sd
        # told a noise the angles contradict (a third of it or less), the fit says so; told the truth, not
        assert "look noisier than the angle noise given (0.005 deg)" in F._angle_noise(noisy, packed, measured, 0.005).warning
        assert F._angle_noise(noisy, packed, measured, 0.02).warning is None
        assert (
            "angle_noise_deg (0 deg)"
            in F._angle_noise(dataclasses.replace(noisy, angle_noise_deg=0.0), packed, measured, None).warning
        )


def test_both_fit_paths_carry_the_angle_noises_warning(experiment, truth, monkeypatch):
    """The dynamic fit (the batch path) and the two-line fit (one by one)
    put the angle noise's own warning (`uncertainty.checked_given_noise`,
    `estimate_angle_noise`) among their result's warnings, once."""
    real = F._angle_noise

    def doubtful(*args):
        noise = real(*args)
        return None if noise is None else noise._replace(warning="the angle noise: doubtful")

    monkeypatch.setattr(F, "_angle_noise", doubtful)
    for velocity in ("dynamic", "two_line"):
        res = F.fit(experiment, perturbed_start(truth, 0), velocity=velocity, quiet=True)
        assert res.warnings.count("the angle noise: doubtful") == 1, (velocity, res.warnings)


def test_output_error_recovers_a_subset(truth):
    from diffmuscle.protocols import PAPER_LOADS, isometric_burst, loaded_burst

    trials = (
        isometric_burst(truth, 100.0),
        loaded_burst(truth, PAPER_LOADS[0], torque_source="plant"),
        loaded_burst(truth, PAPER_LOADS[1], torque_source="plant"),
    )
    exp = Experiment(float(truth.T_sp_s), trials)
    start = eqx.tree_at(lambda p: (p.a, p.f_velocity.h1), truth, (jnp.asarray(0.28), jnp.asarray(0.65)))
    res = F.fit(exp, start, free={"a", "h1"}, method="output_error", quiet=True)
    np.testing.assert_allclose(float(res.params.a), float(truth.a), rtol=1e-3)
    np.testing.assert_allclose(float(res.params.f_velocity.h1), float(truth.f_velocity.h1), rtol=1e-3)


def test_cli_fit_writes_params_and_table(experiment, truth, tmp_path, capsys):
    folder = tmp_path / "exp"
    write_experiment(folder, _short(experiment, 16))
    init = tmp_path / "init.json"
    start = eqx.tree_at(lambda p: p.a, truth, jnp.asarray(0.3))
    write_params(init, start)
    out = tmp_path / "fit.json"
    rc = cli.main(["fit", str(folder), "--out", str(out), "--init", str(init), "--free", ",".join(sorted(SUBSET)), "--quiet"])
    assert rc == 0
    params, block = read_param_file(out)
    np.testing.assert_allclose(float(params.a), float(truth.a), rtol=1e-6)
    assert block["converged"] and "a" in block["standard_errors"]
    text = capsys.readouterr().out
    assert "std. error" in text and "M_p0_Nm" in text
    assert cli.main(["fit", str(folder), "--out", str(out), "--free", "a,nope", "--init", str(init)]) == 2


def _piecewise_truth(truth):
    from diffmuscle.params import PiecewiseVelocity

    fv = PiecewiseVelocity(jnp.asarray([3.0, 8.0, 15.0, 25.0, 40.0]), jnp.asarray([0.93, 0.8, 0.62, 0.45, 0.3]))
    return eqx.tree_at(lambda p: p.f_velocity, truth, fv)


def test_convert_velocity_to_piecewise_is_the_rested_factor(truth):
    knots = np.array([1.0, 5.0, 12.0, 30.0])
    p = P.convert_velocity(truth, "piecewise", knots)
    fv = truth.f_velocity
    # from rest (s = inf): 1 up to thr, h1 - h2*v (floored at 0) above
    expected = np.where(knots > float(fv.thr_deg_per_s), np.maximum(float(fv.h1) - float(fv.h2_s_per_deg) * knots, 0.0), 1.0)
    np.testing.assert_allclose(np.asarray(p.f_velocity.factor), expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(p.f_velocity.velocity_deg_per_s), knots)
    with pytest.raises(ValueError, match="knots"):
        P.convert_velocity(truth, "piecewise")


def test_piecewise_velocity_factor_is_fitted_through_its_own_interface(truth):
    """A free-form factor goes through the same fit: its knot values recover a
    noise-free truth from a 15 % perturbed start, with standard errors."""
    pw_truth = _piecewise_truth(truth)
    exp = identification_experiment(pw_truth)
    wrong = pw_truth.f_velocity.factor * jnp.asarray([1.15, 0.87, 1.1, 0.9, 1.12])
    start = eqx.tree_at(lambda p: (p.f_velocity.factor, p.a), pw_truth, (wrong, pw_truth.a * 1.1))
    res = F.fit(exp, start, velocity="piecewise", free=["f_velocity", "a", "f_angle"], quiet=True)
    assert res.converged, res.message
    np.testing.assert_allclose(np.asarray(res.params.f_velocity.factor), np.asarray(pw_truth.f_velocity.factor), rtol=1e-6)
    np.testing.assert_allclose(float(res.params.a), float(pw_truth.a), rtol=1e-7)
    se = res.standard_errors["f_velocity.factor"]
    assert len(se) == 5 and all(np.isfinite(se))
    # the knots themselves are not free
    np.testing.assert_array_equal(np.asarray(res.params.f_velocity.velocity_deg_per_s), [3.0, 8.0, 15.0, 25.0, 40.0])


def test_cli_fits_several_folders_into_one_output_folder(experiment, truth, tmp_path, capsys):
    """`fit D1 D2 --out F`: one result per folder, named after it, in a folder
    marked as fit's output, each the fit of its folder alone (the batch of
    every parameter against fits one by one, thr's search included:
    `test_fit_many_is_the_fits_one_by_one`); folders of one name are refused
    before anything runs. The subset `SUBSET` keeps this a test of the
    command: it shares its compiled fit with the other subset tests."""
    exp = _short(experiment, 16)
    dirs = [tmp_path / "left" / "cat1", tmp_path / "right" / "cat2"]
    for d in dirs:
        write_experiment(d, exp)
    start = eqx.tree_at(lambda p: p.a, truth, jnp.asarray(0.3))
    init = tmp_path / "init.json"
    write_params(init, start)
    out = tmp_path / "fits"
    free = ",".join(sorted(SUBSET))
    rc = cli.main(["fit", *map(str, dirs), "--out", str(out), "--init", str(init), "--free", free, "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".diffmuscle-output.json", "cat1.json", "cat2.json"]
    alone = F.fit(exp, start, free=SUBSET, quiet=True)
    np.testing.assert_allclose(float(alone.params.a), float(truth.a), rtol=1e-6)
    for name in ("cat1.json", "cat2.json"):
        params, block = read_param_file(out / name)
        np.testing.assert_allclose(float(params.a), float(alone.params.a), rtol=1e-9)
        np.testing.assert_allclose(float(params.passive.M_p0_Nm), float(alone.params.passive.M_p0_Nm), rtol=1e-9)
        assert block["converged"] and set(block["standard_errors"]) == SUBSET
    twin = tmp_path / "other" / "cat1"
    write_experiment(twin, exp)
    assert cli.main(["fit", str(dirs[0]), str(twin), "--out", str(tmp_path / "fits2"), "--quiet"]) == 2
    assert "collide" in capsys.readouterr().err and not (tmp_path / "fits2").exists()


def test_cli_one_runaway_fit_of_several_costs_only_its_own_result(experiment, truth, tmp_path, capsys, monkeypatch):
    """`fit D1 D2 D3 --out F` where the fit of D2 runs away (here made to, its
    C_p infinite): the error named D2 and nothing was written for any (a
    review, 2026-12-25). Now F holds D1's and D3's results, D2's error names
    its folder, exit 2; if every fit runs away nothing is written."""
    exp = _short(experiment, 16)
    dirs = [tmp_path / f"cat{i}" for i in (1, 2, 3)]
    for d in dirs:
        write_experiment(d, exp)
    init = tmp_path / "init.json"
    write_params(init, eqx.tree_at(lambda p: p.a, truth, jnp.asarray(0.3)))
    real = F.fit_many
    runaway = {1}

    def fit_many(*args, **kw):
        out = real(*args, **kw)
        bad = lambda r: dataclasses.replace(r, params=eqx.tree_at(lambda p: p.passive.C_p_deg_per_Nm, r.params, jnp.inf))  # noqa: E731
        return [bad(r) if i in runaway else r for i, r in enumerate(out)]

    monkeypatch.setattr(F, "fit_many", fit_many)
    argv = ["fit", *map(str, dirs), "--init", str(init), "--free", ",".join(sorted(SUBSET)), "--quiet"]
    assert cli.main([*argv, "--out", str(tmp_path / "fits")]) == 2
    err = capsys.readouterr().err
    assert f"error: {dirs[1]}: the gradient fit produced a non-finite passive.C_p_deg_per_Nm" in err, err
    assert "no cat2.json written" in err and str(dirs[0]) not in err
    assert sorted(p.name for p in (tmp_path / "fits").iterdir()) == [".diffmuscle-output.json", "cat1.json", "cat3.json"]
    params, _ = read_param_file(tmp_path / "fits" / "cat3.json")
    assert np.isfinite(float(params.passive.C_p_deg_per_Nm))
    runaway.update({0, 2})
    assert cli.main([*argv, "--out", str(tmp_path / "fits2")]) == 2
    err = capsys.readouterr().err
    assert f"error: nothing written: every fit ran away ({dirs[0]}, {dirs[1]}" in err
    assert not (tmp_path / "fits2").exists()


def test_take_is_the_rows_and_every_row_in_order_is_the_tree_itself():
    tree = {"a": jnp.arange(12.0).reshape(3, 4), "b": (jnp.arange(3), jnp.ones((3, 2, 2)))}
    assert F._take(tree, [0, 1, 2]) is tree  # nothing to index: no program
    for sel in ([2, 0], [1], [0, 1], [2, 1, 0]):
        got = F._take(tree, sel)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(tree), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[np.asarray(sel)])


@pytest.mark.parametrize("member", [1, 4])
def test_lbfgs_in_chunks_is_optaxs_own_loop(member):
    """`lbfgs._run_phase` (chunks of compiled steps, the first loss and
    gradient from their own program) takes the steps optax's documented loop
    takes (``value_and_grad_from_state`` then ``update``, one jitted step at
    a time): the same iterate, loss and count after 12 steps, on a family
    truth's experiment with the two-line factor at a smoothing temperature
    and at none, from a perturbed start."""
    import optax

    from diffmuscle.identify import lbfgs
    from diffmuscle.identify.parameterisation import filter_spec, to_raw_jit
    from diffmuscle.truths import truth_family

    truth = P.as_float64(truth_family(5, seed=3)[member])
    experiment = identification_experiment(truth)
    start = perturbed_start(truth, member)
    data, load_data, free_set, init, _ = F._prepare(experiment, start, "two_line", None, "teacher", False)
    raw = to_raw_jit(init)
    spec = filter_spec(raw, free_set)
    steps, memory = 12, 20
    optimizer = optax.lbfgs(memory_size=memory, linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=40))
    value_and_grad = optax.value_and_grad_from_state(lbfgs._value_fn)

    @eqx.filter_jit
    def step(free, state, kw):
        value, grad = value_and_grad(free, state=state, **kw)
        updates, state = optimizer.update(grad, state, free, value=value, grad=grad, value_fn=lbfgs._value_fn, **kw)
        return optax.apply_updates(free, updates), state

    for temp in (0.5, 0.0):
        out, total, f, _, how = lbfgs._run_phase(
            raw, spec, data, load_data, temp, max_iter=steps, gtol=0.0, ftol=0.0, chunk=5,
            memory_size=memory, progress=F._Progress(quiet=True), phase="test",
        )  # fmt: skip
        assert (total, how) == (steps, "max_iter")

        free, fixed = eqx.partition(raw, spec)
        kw = dict(fixed=fixed, data=data, temp=jnp.asarray(temp), load_data=load_data)
        state = optimizer.init(free)
        for _ in range(steps):
            free, state = step(free, state, kw)
        f_ref = float(optax.tree_utils.tree_get(state, "value"))
        assert f == pytest.approx(f_ref, rel=1e-9)
        assert f < float(lbfgs._value_fn(eqx.partition(raw, spec)[0], **kw))  # it moved downhill
        for a, b in zip(jax.tree.leaves(eqx.filter(out, spec)), jax.tree.leaves(free), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-9)


def test_a_fit_compiles_only_its_own_programs(exp):
    """A gradient fit (`fit --free a`, the command line's quickest) from
    empty caches compiles diffmuscle's jitted programs, not eager JAX
    operations: each of those (indexing a device array, iterating over
    one, ``jnp.asarray`` of a list, ``jnp.pad``) is a compilation of its own
    per shape, and in a new process a lowering and a cache read (a warm
    `fit --free a` had 27 programs, 2026-12-24, 22 after). The two left
    are the start's conversion to float64 and the count of valid samples."""
    with compiled_names() as names:
        result = F.fit(exp, free=["a"])
    assert result.converged
    own = {"_lbfgs_run", "_start_state", "_jacobians", "loss_exact", "from_raw", "to_raw", "natural_vector"}
    own |= {"_apply_curve", "_factor_over_thresholds", "_simulate_activation", "_simulate_velocity_factor"}  # the classical start
    assert own <= set(names)
    assert sorted(n for n in names if n not in own) == ["_reduce_sum", "convert_element_type"]


def test_a_complete_experiment_starts_without_a_note(exp):
    """Methods B holds every protocol of the classical procedure: its start
    has no defaults, so the fit says nothing of a local minimum (an
    experiment lacking one says so: `test_identify_family.py`)."""
    *_, notes = F._prepare(exp, None, "dynamic", None, "teacher", False)
    assert notes == []
