"""docs/model.md against the code: every JSON and CSV example in it parses with
the package's own readers, the example trials are what the model simulates
from the example parameters, and the constants its equations state agree
with the code."""

import copy
import json
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

from diffmuscle import io
from diffmuscle.control import paper_reference, rms_deg
from diffmuscle.control import tuning as tuning_module
from diffmuscle.experiment import simulate_experiment
from diffmuscle.load import SecondOrderLoad, discretise
from diffmuscle.outputs import manifest, read_manifest
from diffmuscle.plant import ContinuousPlant
from diffmuscle.simulate import StabilityWarning
from diffmuscle.study import build_table, read_config

DOC = Path(__file__).resolve().parent.parent / "docs" / "model.md"
TEXT = DOC.read_text(encoding="utf-8")
# a fenced block, possibly indented inside a list item: its indent, language, info and body
FENCE = re.compile(r"^( *)```(\w*)([^\n]*)\n(.*?)^\1```\s*$", re.S | re.M)


def _blocks() -> list[tuple[str, dict, str]]:
    """(language, info key=value pairs, dedented body) of every fenced block."""
    out = []
    for m in FENCE.finditer(TEXT):
        info = dict(kv.split("=", 1) for kv in m.group(3).split())
        out.append((m.group(2), info, textwrap.dedent(m.group(4))))
    return out


BLOCKS = _blocks()


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    """The page's files (blocks with a ``path=``), written under one folder."""
    root = tmp_path_factory.mktemp("docs")
    for _, info, body in BLOCKS:
        if "path" in info:
            path = root / info["path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(body, encoding="utf-8")
    return root / "example"


def test_every_format_example_is_checked():
    """A JSON or CSV block without a path or fragment would escape the checks below."""
    formats = [(lang, info) for lang, info, _ in BLOCKS if lang in ("json", "csv")]
    assert len(formats) >= 12
    for lang, info in formats:
        assert "path" in info or "fragment" in info, f"a {lang} block in docs/model.md has no path= or fragment="
    paths = [info["path"] for _, info in formats if "path" in info]
    assert len(paths) == len(set(paths))


def test_parameter_example_is_the_shipped_default(example):
    params, fit = io.read_param_file(example / "params.json")
    assert fit is None
    shipped = io.params_to_dict(io.shipped_params("cat_soleus_default"))
    assert io.params_to_dict(params) == shipped


def test_velocity_fragments_parse(example):
    base = json.loads((example / "params.json").read_text())
    kinds = []
    for _, info, body in BLOCKS:
        if info.get("fragment") == "f_velocity":
            d = copy.deepcopy(base)
            d["f_velocity"] = json.loads(body)
            p = io.params_from_dict(d, "docs/model.md fragment")
            kinds.append(p.f_velocity.kind)
    assert sorted(kinds) == ["piecewise", "two_line"]


def test_fit_result_example(example):
    params, fit = io.read_param_file(example / "fit.json")
    assert fit["method"] in ("gradient", "classical") and fit["converged"] is True
    se = fit["standard_errors"]
    assert len(se["f_angle.torque_Nm"]) == params.f_angle.torque_Nm.shape[0]
    assert len(se["recruitment.u"]) == params.recruitment.u.shape[0]
    assert se["recruitment.u"][0] == 0.0 and se["recruitment.u"][-1] == 0.0  # fixed end knots
    lo, hi = fit["thr_interval_deg_per_s"]
    assert lo < float(params.f_velocity.thr_deg_per_s) < hi
    # the text's claim: the interval misses the truth's thr (8 deg/s)
    assert "misses the true 8 deg/s" in TEXT and not lo <= 8.0 <= hi


def test_experiment_example_is_simulated_from_the_parameters(example):
    exp = io.read_experiment(example / "experiment", T_sp_s=0.1)
    assert [t.protocol for t in exp.trials] == ["isometric", "imposed", "load", "load"]
    assert read_manifest(example / "experiment") == manifest("synth")
    params = io.read_params(example / "params.json")
    with pytest.warns(StabilityWarning, match=r"trial 'train_u05'.* = 2\.13 > 1"):
        sim = simulate_experiment(params, exp)
    for given, simulated in zip(exp.trials, sim.trials, strict=True):
        # the page shows 6 significant digits
        np.testing.assert_allclose(given.angle_deg, simulated.angle_deg, rtol=1e-5, atol=1e-6, err_msg=given.name)
        np.testing.assert_allclose(given.torque_Nm, simulated.torque_Nm, rtol=1e-5, atol=2e-8, err_msg=given.name)
    # the stated rest angle of the continuous plant, (phi_nom + C*M_p0)/(1 + C/C_p)
    load = SecondOrderLoad.from_natural(200.0, 1.0, 2.0, 85.0)
    rest = float(ContinuousPlant().rest_angle_deg(params, load))
    assert rest == pytest.approx((85.0 + 200.0 * 0.034) / (1.0 + 200.0 / 2000.0), rel=1e-12)
    assert f"= {rest:.4f} deg" in TEXT
    assert exp.trial("burst_C200").angle_deg[0] == pytest.approx(rest, abs=1e-4)


def test_reference_examples(example):
    values, column = io.read_reference_csv(example / "ref.csv", 0.1)
    assert column == "angle_deg" and values.shape == (10,)
    values, column = io.read_reference_csv(example / "ref_offset.csv", 0.1, ("angle_deg", "offset_deg"))
    assert column == "offset_deg" and values[0] == 0.0


def test_study_config_example(example):
    config = read_config(example / "study.json")
    stated = int(re.search(r"= (\d+) closed-loop trials", TEXT).group(1))
    assert build_table(config).n_rows == stated == 3 * 2 * 3 * 2 * 4 * 4
    assert [r.name for r in config.references] == ["paper", "mine", "offset"]


def test_impulse_invariant_gain_table():
    """The G/C table: the static gain of the paper's transform over C."""
    rows = re.findall(r"^\| G/C, zeta = (\d) \|(.*)\|$", TEXT, re.M)
    assert len(rows) == 2
    for zeta, cells in rows:
        stated = [float(c) for c in cells.split("|")]
        for f_n, ratio in zip((1.0, 2.0, 3.0, 4.0), stated, strict=True):
            for C in (100.0, 400.0):  # the ratio does not depend on C
                G = float(discretise(SecondOrderLoad.from_natural(C, float(zeta), f_n, 85.0), 0.1).static_gain_deg_per_Nm)
                assert G / C == pytest.approx(ratio, abs=5e-4), (zeta, f_n, C)


def test_stated_constants():
    # f_an = -ln(a)/(2*pi*T_sp): 2.3 Hz is a = 0.2357
    assert "f_an = 2.3 Hz at T_sp = 0.1 s is a = 0.2357" in TEXT
    assert float(io.shipped_params("cat_soleus_default").f_an_hz) == pytest.approx(2.3, abs=5e-4)
    # the continuous plant's default substeps
    assert "(default 10, the paper's 100 Hz load" in TEXT and ContinuousPlant().n_sub == 10
    # the K-tuning step test: 5 deg at k = 10, N = 100
    assert "rest + 5 deg from k = 10, N = 100" in TEXT
    assert (tuning_module.STEP_DEG, tuning_module.STEP_K0, tuning_module.STEP_N) == (5.0, 10, 100)
    # the paper-like reference: 150 samples, hold 1 s, +10 deg/s for 25 deg, hold 4 s, back
    r = np.asarray(paper_reference(80.0))
    assert r.shape == (150,) and np.all(r[:11] == 80.0)
    assert np.max(r) == pytest.approx(105.0) and np.max(np.diff(r)) == pytest.approx(1.0)  # 10 deg/s at 0.1 s
    top = np.flatnonzero(np.isclose(r, 105.0))
    assert top.size == pytest.approx(41, abs=1)  # 4 s at the top
    assert r[-1] == 80.0


def test_score_is_the_stated_formula():
    rng = np.random.default_rng(0)
    r, phi = rng.normal(size=20), rng.normal(size=20)
    # rms = sqrt(mean_{k>=2} (r_{k-2} - phi_k)^2)
    expected = np.sqrt(np.mean([(r[k - 2] - phi[k]) ** 2 for k in range(2, 20)]))
    assert float(rms_deg(r, phi)) == pytest.approx(expected, rel=1e-12)


def test_table_I_B_is_what_fits_ships():
    rows = re.findall(r"^\| (I|II|III|IV) \|(.*)\|$", TEXT, re.M)
    assert [r[0] for r in rows] == ["I", "II", "III", "IV"]
    for name, cells in rows:
        M_p0, C_p, h1, h2, h3, f_an, tau = (float(c) for c in cells.split("|"))
        p = io.shipped_params(f"paper_experiment_{name}")
        fv = p.f_velocity
        got = (p.passive.M_p0_Nm, p.passive.C_p_deg_per_Nm, fv.h1, fv.h2_s_per_deg, fv.h3_s_per_deg, p.f_an_hz, fv.tau_s)
        # f_an: the files hold a = exp(-2*pi*f_an*T_sp) to 4 digits
        np.testing.assert_allclose(
            [float(x) for x in got], [M_p0, C_p, h1, h2, h3, f_an, tau], rtol=2e-3, atol=1e-12, err_msg=name
        )
    shipped = io.params_to_dict(io.shipped_params("cat_soleus_default"))
    assert shipped == io.params_to_dict(io.shipped_params("paper_experiment_III"))
