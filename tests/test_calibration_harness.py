"""The calibration harness (`diffmuscle.bench.calibration`, issue 11 item 7)
checked on stub estimators whose errors are known: estimates drawn as
truth + SE*N(0,1) must give mean z ~ 0, sd ~ 1 and 2-SE coverage ~ 95 %, the
z-scores must be exactly the draws, a known bias must show as that mean z.
No real fit in the default run (a few seconds); one real-fit smoke test is
marked slow."""

from __future__ import annotations

import json
import math
import types
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from diffmuscle import StabilityWarning
from diffmuscle.bench import calibration as C
from diffmuscle.bench.fit import calibration, recovery
from diffmuscle.cli import main
from diffmuscle.identify.fit import pack_experiment, recorded_velocities, velocity_gap
from diffmuscle.truths import truth_family

# a standard error per compared parameter (natural units): plausible sizes
_SE = {
    "a": 0.004,
    "tau_s": 0.02,
    "h1": 0.01,
    "h2_s_per_deg": 2e-4,
    "thr_deg_per_s": 0.1,
    "M_p0_Nm": 0.002,
    "C_p_deg_per_Nm": 20.0,
    "f_angle.torque_Nm": 0.003,
    "recruitment.u": 0.002,
}
_LEAVES = {
    "a": lambda p: p.a,
    "tau_s": lambda p: p.f_velocity.tau_s,
    "h1": lambda p: p.f_velocity.h1,
    "h2_s_per_deg": lambda p: p.f_velocity.h2_s_per_deg,
    "thr_deg_per_s": lambda p: p.f_velocity.thr_deg_per_s,
    "M_p0_Nm": lambda p: p.passive.M_p0_Nm,
    "C_p_deg_per_Nm": lambda p: p.passive.C_p_deg_per_Nm,
    "f_angle.torque_Nm": lambda p: p.f_angle.torque_Nm,
    "recruitment.u": lambda p: p.recruitment.u,
}


class Stub:
    """An estimator that returns truth + SE*(eps + bias), eps ~ N(0, 1),
    and remembers every eps (keyed like the harness's parameter names).
    `thr`: "se" (thr gets an SE), "interval" (a +-1.96 SE interval, no SE) or "none"."""

    def __init__(self, seed=0, bias=0.0, noise=1.0, thr="se", drop_se=()):
        self.rng = np.random.default_rng(seed)
        self.bias, self.noise, self.thr, self.drop_se = bias, noise, thr, set(drop_se)
        self.draws = []  # one dict per call

    def __call__(self, experiment, truth):
        params, se, eps_out = truth, {}, {}
        for name, get in _LEAVES.items():
            val = np.asarray(get(truth), float)
            eps = self.noise * self.rng.standard_normal(val.shape) + self.bias
            sd = np.full(val.shape, _SE[name])
            if name == "recruitment.u":  # the end knots are fixed: no draw, SE 0
                eps[0] = eps[-1] = 0.0
                sd[0] = sd[-1] = 0.0
            params = eqx.tree_at(get, params, jnp.asarray(val + sd * eps))
            if val.ndim == 0:
                eps_out[name] = float(eps)
                se[name] = float(sd)
            else:
                first = 1 if name == "recruitment.u" else 0
                idx = range(first, val.size - first)
                eps_out.update({f"{name}[{i}]": float(eps[i]) for i in idx})
                se[name] = [float(x) for x in sd]
        interval = None
        thr_hat = float(params.f_velocity.thr_deg_per_s)
        if self.thr != "se":
            se.pop("thr_deg_per_s")
        if self.thr == "interval":
            interval = (thr_hat - 1.96 * _SE["thr_deg_per_s"], thr_hat + 1.96 * _SE["thr_deg_per_s"])
        for name in self.drop_se:
            se[name] = None if not isinstance(se[name], list) else [None] * len(se[name])
        self.draws.append(eps_out)
        return types.SimpleNamespace(params=params, standard_errors=se, thr_interval_deg_per_s=interval, converged=True)


def _no_experiment(truth, seed):
    return None


@pytest.fixture(scope="module")
def family():
    return truth_family(3, 0, check=False)


def test_unbiased_stub_gives_mean_z_0_and_95_percent(family):
    stub = Stub(seed=1)
    table = calibration(family, range(40), noise_angle_deg=0.02, fit_fn=stub, make_experiment=_no_experiment)
    # independent arithmetic: the harness's z are exactly the stub's draws, in record order
    draws = np.array([v for d in stub.draws for v in d.values()])
    assert table.parameter.tolist() == [k for d in stub.draws for k in d]
    assert draws.size == table.z.size == 120 * 18
    np.testing.assert_allclose(table.z, draws, rtol=1e-9, atol=1e-9)
    s = table.summary()
    assert set(s) == set(table.parameters()) | {"pooled: scalars", "pooled: all"}
    assert len(table.parameters()) == 18 and table.parameters()[:7] == list(C.SCALARS)
    for name, row in s.items():
        if name.startswith("pooled"):
            continue
        assert row["n"] == 120 and row["n_no_se"] == 0
        assert abs(row["mean_z"]) < 0.35 and 0.75 < row["sd_z"] < 1.25, (name, row)
        assert 0.88 <= row["coverage_2se"] <= 1.0, (name, row)
    pooled = s["pooled: all"]
    assert pooled["n"] == 2160 and abs(pooled["mean_z"]) < 0.08
    assert abs(pooled["coverage_2se"] - (2 * norm.cdf(2) - 1)) < 0.02
    # the same coverage computed from the draws directly
    assert pooled["coverage_2se"] == pytest.approx(np.mean(np.abs(draws) <= 2.0), abs=1e-12)
    fs = table.fit_summary()
    assert fs["fits"] == 120 and fs["failed"] == 0 and fs["converged_share"] == 1.0


def test_known_bias_gives_known_mean_z(family):
    exact = calibration(
        family, range(2), noise_angle_deg=0.02, fit_fn=Stub(bias=1.5, noise=0.0), make_experiment=_no_experiment
    ).summary()
    for row in exact.values():
        assert row["mean_z"] == pytest.approx(1.5, abs=1e-6) and row["sd_z"] == pytest.approx(0.0, abs=1e-6)
        assert row["coverage_2se"] == 1.0
    far = calibration(family, range(2), noise_angle_deg=0.02, fit_fn=Stub(bias=-2.5, noise=0.0), make_experiment=_no_experiment)
    assert far.summary()["pooled: all"]["coverage_2se"] == 0.0
    noisy = calibration(family, range(20), noise_angle_deg=0.02, fit_fn=Stub(seed=3, bias=0.7), make_experiment=_no_experiment)
    s = noisy.summary()["pooled: all"]
    assert s["mean_z"] == pytest.approx(0.7, abs=0.1)
    expect = norm.cdf(2 - 0.7) - norm.cdf(-2 - 0.7)  # 0.90
    assert s["coverage_2se"] == pytest.approx(expect, abs=0.03)


def test_thr_interval_coverage_and_missing_se(family):
    stub = Stub(seed=5, thr="interval", drop_se=("h1", "f_angle.torque_Nm"))
    table = calibration(family, range(30), noise_angle_deg=0.1, fit_fn=stub, make_experiment=_no_experiment)
    s = table.summary()
    thr = s["thr_deg_per_s"]
    assert thr["n"] == 0 and thr["n_no_se"] == 90 and thr["mean_z"] is None and thr["n_interval"] == 90
    eps = np.array([d["thr_deg_per_s"] for d in stub.draws])
    assert thr["interval_coverage"] == pytest.approx(np.mean(np.abs(eps) <= 1.96), abs=1e-12)
    assert 0.85 < thr["interval_coverage"] <= 1.0
    assert s["h1"]["n"] == 0 and s["h1"]["n_no_se"] == 90 and s["f_angle.torque_Nm[2]"]["n_no_se"] == 90
    assert s["a"]["n_interval"] == 0 and s["a"]["interval_coverage"] is None
    text = table.format()
    for name in table.parameters():
        assert name in text
    assert "pooled: scalars" in text and "90" in text
    d = table.to_dict()
    json.dumps(d, allow_nan=False)  # NaN/inf written as null
    assert d["noise_angle_deg"] == 0.1 and len(d["records"]) == 90 * 18 and d["summary"]["thr_deg_per_s"]["n_interval"] == 90


def test_a_failing_fit_is_recorded_not_raised(family):
    calls = []

    def flaky(experiment, truth):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("boom")
        return Stub(seed=len(calls))(experiment, truth)

    table = calibration(family[:1], range(3), noise_angle_deg=0.02, fit_fn=flaky, make_experiment=_no_experiment)
    fs = table.fit_summary()
    assert fs["fits"] == 3 and fs["failed"] == 1 and "boom" in table.fits[1].error
    assert table.z.size == 2 * 18 and set(table.seed.tolist()) == {0, 2}
    # and an estimator that takes only the experiment is called without the truth
    seen = []
    calibration(
        family[:1],
        [0],
        noise_angle_deg=0.02,
        fit_fn=lambda e: seen.append(e) or Stub()(e, family[0]),
        make_experiment=_no_experiment,
    )
    assert seen == [None]


def test_recovery_on_stubs():
    from diffmuscle.protocols import identification_experiment

    truth = truth_family(1, 4)[0]  # checked, so its experiment crosses thr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StabilityWarning)
        exp = identification_experiment(truth)

    def same(t):
        return exp

    exact = recovery([truth], fit_fn=Stub(noise=0.0, bias=0.0), make_experiment=same)
    assert exact.share_recovered == 1.0 and exact.records[0].worst_relative_error == 0.0
    # every parameter 1 SE off (h2 by 2e-4 s/deg) -> not recovered
    assert recovery([truth], fit_fn=Stub(noise=0.0, bias=1.0), make_experiment=same).share_recovered == 0.0
    # only thr moved to the next gap: not recovered, and the reason is the gap
    v = recorded_velocities(pack_experiment(exp), 0.1)
    hi = velocity_gap(v, float(truth.f_velocity.thr_deg_per_s))[1]

    def moved(experiment, truth):
        p = eqx.tree_at(lambda q: q.f_velocity.thr_deg_per_s, truth, jnp.asarray(hi))
        return types.SimpleNamespace(params=p, standard_errors={}, converged=True)

    r = recovery([truth], fit_fn=moved, make_experiment=same).records[0]
    assert not r.thr_in_true_gap and not r.recovered and r.worst_relative_error == 0.0

    def h2_off(experiment, truth):  # 1.5e-5 s/deg off: outside 1e-5
        p = eqx.tree_at(lambda q: q.f_velocity.h2_s_per_deg, truth, truth.f_velocity.h2_s_per_deg + 1.5e-5)
        return types.SimpleNamespace(params=p, standard_errors={}, converged=True)

    table = recovery([truth], fit_fn=h2_off, make_experiment=same)
    r = table.records[0]
    assert r.thr_in_true_gap and math.isclose(r.h2_abs_error_s_per_deg, 1.5e-5, rel_tol=1e-6) and not r.recovered
    json.dumps(table.to_dict(), allow_nan=False)
    assert "recovered 0 of 1" in table.format()


def test_cli_calibration_json(monkeypatch, capsys):
    import diffmuscle.bench.fit as B

    real = B.calibration
    monkeypatch.setattr(B, "calibration", lambda *a, **k: real(*a, **dict(k, fit_fn=Stub(), make_experiment=_no_experiment)))
    argv = ["bench", "fit", "--calibration", "--n-truths", "2", "--n-seeds", "3", "--noise-angle-deg", "0.02", "0.1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert [t["noise_angle_deg"] for t in out["calibration"]] == [0.02, 0.1]
    assert out["calibration"][0]["fits"]["fits"] == 6 and out["calibration"][1]["noise_torque_frac"] == 0.01
    assert main(["bench", "fit", "--calibration", "--n-truths", "1", "--n-seeds", "1"]) == 0
    assert "pooled: all" in capsys.readouterr().out
    # a repeat on fresh noise: seeds 20 and 21
    assert main(["bench", "fit", "--calibration", "--n-truths", "1", "--n-seeds", "2", "--first-seed", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sorted({r["seed"] for r in out["calibration"][0]["records"]}) == [20, 21]
    for bad in (["--first-seed", "-1"], ["--n-seeds", "0"], ["--n-truths", "0"]):
        assert main(["bench", "fit", "--calibration", *bad]) == 2
    assert "--first-seed >= 0" in capsys.readouterr().err


@pytest.mark.slow
def test_real_fit_smoke():
    """One real fit of one family truth through the harness (5-20 s)."""
    fam = truth_family(1, 0)
    table = calibration(fam, [0], noise_angle_deg=0.02, noise_torque_frac=0.01)
    s = table.summary()
    assert table.fit_summary()["failed"] == 0 and table.z.size == 18
    assert s["thr_deg_per_s"]["n_interval"] == 1
    assert s["pooled: all"]["n"] + s["pooled: all"]["n_no_se"] == 18
    rec = recovery(fam)
    assert len(rec.records) == 1 and rec.records[0].error is None


def test_cli_bench_fit_reports_the_share_of_family_truths_recovered(monkeypatch, capsys):
    """`bench fit` reports the noise-free recovery share beside its timings
    (issue 11, item 6); the fits here are stubs (the timings are not under
    test), the recovery check is the real one."""
    import diffmuscle.bench.fit as B
    from diffmuscle.identify import fit as F

    monkeypatch.setattr(
        F, "fit", lambda exp, init, quiet=True: types.SimpleNamespace(params=init, evaluations=1, iterations=1, converged=True)
    )
    real = B.recovery

    def exact(experiment, truth):
        return types.SimpleNamespace(params=truth, standard_errors={}, converged=True)

    def h2_off(experiment, truth):  # 1.5e-5 s/deg off: outside the 1e-5 tolerance
        p = eqx.tree_at(lambda q: q.f_velocity.h2_s_per_deg, truth, truth.f_velocity.h2_s_per_deg + 1.5e-5)
        return types.SimpleNamespace(params=p, standard_errors={}, converged=True)

    argv = ["bench", "fit", "--skip-noisy", "--skip-scipy", "--n-truths", "1"]
    for fit_fn, share in ((exact, 1.0), (h2_off, 0.0)):
        monkeypatch.setattr(B, "recovery", lambda truths, fit_fn=fit_fn, **k: real(truths, fit_fn=fit_fn, **k))
        assert main([*argv, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["family_recovery"]["share_recovered"] == share and out["family_recovery"]["n_truths"] == 1
        assert out["goals"]["family_all_recovered"] is (share == 1.0)
        runs = out["gradient_second"]["wall_s_runs"]
        assert len(runs) == 3 and out["gradient_second"]["wall_s"] == sorted(runs)[1]  # the median of --repeats 3
    assert main(argv) == 0
    assert "0 of 1 noise-free family truths recovered" in capsys.readouterr().out
    assert main([*argv, "--skip-recovery", "--json"]) == 0
    assert "family_recovery" not in json.loads(capsys.readouterr().out)
    assert main(["bench", "fit", "--skip-noisy", "--skip-scipy", "--n-truths", "0"]) == 2
    assert "--n-truths must be >= 1" in capsys.readouterr().err
    assert main(["bench", "fit", "--skip-noisy", "--skip-scipy", "--repeats", "0"]) == 2
    assert "--repeats must be >= 1" in capsys.readouterr().err
