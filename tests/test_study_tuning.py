"""A study's K tuning reported per trial (an audit, 2026-12-24: a PID whose
step test never reached its overshoot target got K = 100, the top of the
search range, with no word, where `diffmuscle control` warns). Checked on a
family of truths against `control.tune` run on each model load alone."""

from __future__ import annotations

import json
import warnings

import jax
import numpy as np
import pytest

from diffmuscle import study
from diffmuscle.cli import main
from diffmuscle.control import tune
from diffmuscle.io import shipped_params, write_params
from diffmuscle.load import SecondOrderLoad
from diffmuscle.truths import truth_family

# the lightest loads (C 30 deg/Nm) are beyond most muscles' 5 deg step test for any K up to 100
CONFIG = {
    "seeds": [0],
    "draws": 1,
    "loads": {"C_deg_per_Nm": [30, 400], "zeta": [1.0, 2.0], "f_n_hz": [1.0, 4.0], "phi_nom_deg": 85},
    "structure": {"plant": ["discrete"]},
    "controllers": [
        {"name": "comp", "kind": "compensator"},
        "pid",
        "combined",
        {"name": "fixed", "kind": "pid", "K": 0.02},
    ],
    "references": [{"kind": "step", "step_deg": 5, "k0": 5, "N": 30}],
}


@pytest.fixture(scope="module", params=["shipped", "family-4"])
def truth_file(request, tmp_path_factory):
    truth = shipped_params() if request.param == "shipped" else truth_family(5, 3)[4]
    path = tmp_path_factory.mktemp("truth") / "truth.json"
    write_params(path, truth)
    return truth, path


def expected_tuning(truth, C, zeta, f_n, phi, target):
    """`tune` on one model load, concrete (so it also warns)."""
    load = SecondOrderLoad.from_natural(C, zeta, f_n, phi)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tune(truth, load, target)


def test_k_tuning_is_reported_per_trial(truth_file, tmp_path, capsys):
    truth, path = truth_file
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps({**CONFIG, "model": str(path)}))
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("always")  # the suite makes warnings errors; the CLI prints them
        assert main(["study", str(cfg), "--out", str(out), "--quiet", "--no-plots"]) == 0
    err = capsys.readouterr().err
    z = np.load(out / "results.npz")
    summary = json.loads((out / "summary.json").read_text())
    n_bad = {}
    for i in range(z["row"].size):
        kind = str(z["controller"][i])
        if kind == "comp":
            assert z["K_tuning"][i] == "" and np.isnan(z["K"][i])
            continue
        if kind == "fixed":
            assert z["K_tuning"][i] == "given" and z["K"][i] == 0.02
            continue
        load = [float(z[k][i]) for k in ("C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg")]
        want = expected_tuning(truth, *load, 0.20 if kind == "pid" else 0.10)
        assert z["K_tuning"][i] == ("bracketed" if bool(want.reached) else "unbracketed"), (kind, load)
        np.testing.assert_allclose(z["K"][i], float(want.K), rtol=1e-12)
        n_bad[kind] = n_bad.get(kind, 0) + (not bool(want.reached))
    by = {e["controller"]: e["n_K_unbracketed"] for e in summary["by_controller"]}
    assert by == {"comp": 0, "pid": n_bad["pid"], "combined": n_bad["combined"], "fixed": 0}
    assert n_bad["pid"] > 0, "the family's light loads should defeat the step test"
    for kind, n in n_bad.items():
        line = f"K tuning of controller {kind!r}: the step test's search range did not bracket the overshoot target for {n} of 8"
        assert (line in err) == (n > 0), err
    # the CSV says the same as the npz (an empty cell for the compensator)
    rows = (out / "results.csv").read_text().splitlines()
    col = rows[0].split(",").index("K_tuning")
    assert [r.split(",")[col] for r in rows[1:]] == [str(x) for x in z["K_tuning"]]


def test_config_json_holds_what_the_hash_covers(truth_file, tmp_path):
    """`config.json` held the model but not the factors (the same audit):
    now the config as read, whose digest is the study's hash."""
    _, path = truth_file
    cfg = tmp_path / "study.json"
    d = {**CONFIG, "model": str(path), "controllers": [{"name": "c", "kind": "compensator"}]}
    cfg.write_text(json.dumps(d))
    out = tmp_path / "out"
    assert main(["study", str(cfg), "--out", str(out), "--quiet", "--no-plots", "--float32"]) == 0
    jax.config.update("jax_enable_x64", True)  # --float32 switched it off in this process
    rec = json.loads((out / "config.json").read_text())
    assert rec["config"] == d and rec["float32"] is True
    canonical = {k: v for k, v in rec.items() if k not in ("source", "hash", "float32")}
    assert rec["hash"] == study.config.config_digest(canonical) + "-f32"
    assert rec["hash"] == study.read_config(cfg).as_float32().hash
