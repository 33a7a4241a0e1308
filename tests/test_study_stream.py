"""A study's memory does not grow with its size: the factor table generated
chunk by chunk equals the whole table, random draws are slices of one
stream, the results and summaries streamed from the chunk files equal the
in-memory ones (and do not depend on the chunk size), the exact streamed
median agrees with a sort, and a new config of the same shapes compiles
nothing new."""

from __future__ import annotations

import json
import zlib

import numpy as np
import pytest

from diffmuscle import study
from diffmuscle.study import batch, summary

# 2 controllers x 2 C x 2 f_n x 2 seeds x 3 draws = 48 trials; random plant
# errors and noise vary each row (two compensators: quick to build)
SMALL = {
    "seeds": [3, 7],
    "draws": 3,
    "loads": {"C_deg_per_Nm": [150, 300], "f_n_hz": [1.2, 1.8]},
    "errors": {"a": {"log_uniform": [0.01, 0.2]}, "M_p0_Nm": {"normal": [0, 0.1]}},
    "noise_deg": 0.1,
    "structure": {"plant": ["continuous"], "n_sub": [1]},
    "controllers": [{"name": "A", "kind": "compensator", "model_velocity": "two_line"}, {"name": "B", "kind": "compensator"}],
    "references": [{"kind": "step", "step_deg": 5, "k0": 2, "N": 12}],
}


def cfg(**over) -> study.StudyConfig:
    d = json.loads(json.dumps(SMALL))
    d.update(over)
    return study.parse_config(d, "<stream>")


@pytest.fixture(scope="module")
def in_memory():
    config = cfg()
    table = study.build_table(config)
    return config, table, study.run_study(config, table, None, chunk_rows=24, progress=False)


@pytest.fixture(scope="module")
def streamed(in_memory, tmp_path_factory):
    """The same study through checkpoint folders, in chunks of 5 and of 16: the folders."""
    config, table, _ = in_memory
    outs = {}
    for rows in (5, 16):
        outs[rows] = tmp_path_factory.mktemp(f"chunks{rows}")
        study.run_study(config, table, outs[rows], chunk_rows=rows, progress=False, write=True, plots=False)
    return outs


def test_draws_are_slices_of_one_stream():
    for spec in ({"uniform": [-1, 2]}, {"log_uniform": [0.1, 10]}, {"normal": [1, 2]}):
        f = study.parse_config({"errors": {"M_p0_Nm": spec}}, "<t>").errors["M_p0_Nm"]
        whole = f.draw(5, 3000)
        np.testing.assert_array_equal(np.concatenate([f.draw(5, 1000, 0), f.draw(5, 2000, 1000)]), whole)
        np.testing.assert_array_equal(f.draw(5, 7, 1234), whole[1234:1241])
        # numpy's own stream, drawn at once: the values do not depend on how they are read
        rng = np.random.default_rng([5, zlib.crc32(f.name.encode())])
        ((form, (lo, hi)),) = spec.items()
        if form == "uniform":
            expect = rng.uniform(lo, hi, 3000)
        elif form == "normal":
            expect = rng.normal(lo, hi, 3000)
        else:
            expect = np.exp(rng.uniform(np.log(lo), np.log(hi), 3000))
        np.testing.assert_array_equal(whole, expect)


def test_table_rows_equal_the_whole_table(in_memory):
    _, table, _ = in_memory
    whole = table.columns
    for a, b in [(0, 48), (0, 1), (3, 17), (23, 25), (20, 48), (47, 48)]:
        part = table.rows(a, b)
        assert list(part) == list(whole)
        for k, v in part.items():
            assert v.dtype == whole[k].dtype, k
            np.testing.assert_array_equal(v, whole[k][a:b])
    # a grid crossed in full, draws the same for every grid cell and controller
    c = whole
    assert table.n_rows == 2 * 2 * 2 * 2 * 3
    for s in (3, 7):
        for d in range(3):
            m = (c["seed"] == s) & (c["draw"] == d)
            assert np.unique(c["err_a"][m]).size == 1 and np.unique(c["err_M_p0_Nm"][m]).size == 1
    rows = np.array([0, 5, 30, 31, 47])
    for k, v in table.take(rows).items():
        np.testing.assert_array_equal(v, whole[k][rows])


def test_chunk_size_does_not_change_results(in_memory, streamed):
    config, table, ref = in_memory
    for out in streamed.values():
        again = study.run_study(config, table, out, progress=False)  # everything resumed: read from the chunks
        assert again.n_run == 0
        for k in ref.columns:
            np.testing.assert_array_equal(again.columns[k], ref.columns[k])
    # the streamed results file holds the same bytes whatever the chunks were
    assert (streamed[5] / "results.npz").read_bytes() == (streamed[16] / "results.npz").read_bytes()
    with np.load(streamed[5] / "results.npz") as z:
        assert z.files == list(ref.columns)
        for k in z.files:
            np.testing.assert_array_equal(z[k], ref.columns[k])
            assert z[k].dtype == ref.columns[k].dtype
    assert (streamed[5] / "results.csv").read_bytes() == (streamed[16] / "results.csv").read_bytes()


def test_random_loads_build_per_chunk_whatever_its_size():
    """A random load: each row its own model, the controllers built chunk by chunk."""
    config = cfg(loads={"f_n_hz": {"uniform": [1.2, 1.8]}}, controllers=["compensator"])
    table = study.build_table(config)
    a = study.run_study(config, table, None, chunk_rows=5, progress=False).columns
    b = study.run_study(config, table, None, chunk_rows=12, progress=False).columns
    assert np.unique(a["f_n_hz"]).size == 6  # one model per (seed, draw)
    np.testing.assert_array_equal(a["rms_deg"], b["rms_deg"])


def test_streamed_summary_equals_in_memory(in_memory, streamed):
    config, table, ref = in_memory
    for out in streamed.values():
        got = json.loads((out / "summary.json").read_text())
        expect = study.summarise(ref.columns)
        key, by = "by_controller", ("controller",)
        assert len(got[key]) == len(expect)
        for g, e in zip(got[key], expect, strict=True):
            assert [g[b] for b in by] == [e[b] for b in by]
            for k in ("n", "n_finite", "n_diverged", "median_deg", "min_deg", "max_deg"):
                assert g[k] == e[k], (key, k)
            assert g["mean_deg"] == pytest.approx(e["mean_deg"], rel=1e-12)
            assert g["sd_deg"] == pytest.approx(e["sd_deg"], rel=1e-12)
        factors = [*study.LOAD_KEYS, "err_a", "err_M_p0_Nm", "noise_deg", "model_velocity", "model_transform", "plant"]
        factors += ["n_sub", "reference", "seed", "draw"]
        assert got["varied"] == [k for k in factors if np.unique(ref.columns[k]).size > 1]
    assert set(got["varied"]) == {"C_deg_per_Nm", "f_n_hz", "err_a", "err_M_p0_Nm", "model_velocity", "seed", "draw"}


def test_streamed_summary_by_two_columns():
    """Blocks of one (controller, reference) key each, interleaved: the
    streamed summary against `summarise` on the concatenated columns."""
    rng = np.random.default_rng(2)
    keys = [("A", "r1"), ("B", "r1"), ("A", "r2"), ("A", "r1"), ("B", "r2")]
    blocks = [(k, np.where(rng.random(50) < 0.1, np.nan, rng.gamma(2.0, 1.0, 50))) for k in keys for _ in range(3)]
    cols = {
        "controller": np.concatenate([np.full(50, k[0]) for k, _ in blocks]),
        "reference": np.concatenate([np.full(50, k[1]) for k, _ in blocks]),
        "rms_deg": np.concatenate([x for _, x in blocks]),
    }
    got = study.summarise_blocks(lambda: iter(blocks), ("controller", "reference"))
    expect = study.summarise(cols, ("controller", "reference"))
    assert [(g["controller"], g["reference"]) for g in got] == [(e["controller"], e["reference"]) for e in expect]
    for g, e in zip(got, expect, strict=True):
        assert g["n"] == e["n"] and g["n_diverged"] == e["n_diverged"] > 0 and g["median_deg"] == e["median_deg"]
        assert g["mean_deg"] == pytest.approx(e["mean_deg"], rel=1e-12) and g["sd_deg"] == pytest.approx(e["sd_deg"], rel=1e-12)


@pytest.mark.parametrize("n_blocks", [1, 9])
def test_kth_smallest_is_exact(monkeypatch, n_blocks):
    """Small windows force several narrowing passes; ties, a constant stream
    and an even count (two middle values) included."""
    monkeypatch.setattr(summary, "_BINS", 8)
    monkeypatch.setattr(summary, "_COLLECT_MAX", 5)
    rng = np.random.default_rng(0)
    streams = {
        0: np.round(rng.normal(0, 1, 1000), 2),  # many ties
        1: np.full(64, 2.5),
        2: np.concatenate([rng.exponential(1.0, 401), [1e-300, 1e300]]),
    }
    blocks = [(s, part) for s, x in streams.items() for part in np.array_split(x, n_blocks)]
    targets = {0: [0, 499, 500, 999], 1: [31, 32], 2: [0, 201, 402]}
    bounds = {s: (x.min(), x.max()) for s, x in streams.items()}
    got = summary.kth_smallest(lambda: iter(blocks), targets, bounds)
    for s, ks in targets.items():
        for k in ks:
            assert got[(s, k)] == np.sort(streams[s])[k], (s, k)


def test_running_stats_merge_against_numpy():
    rng = np.random.default_rng(1)
    # a mean 1e9 sd: a one-pass sum of squares would cancel to noise (or below 0)
    x = 1e6 + rng.normal(0, 1e-3, 10_001)
    st = summary.RunningStats()
    for part in np.array_split(x, 13):
        st.add(part)
    assert st.n == x.size and st.lo == x.min() and st.hi == x.max()
    assert st.mean == pytest.approx(x.mean(), rel=1e-15) and st.sd == pytest.approx(x.std(ddof=1), rel=1e-6)


def test_new_values_compile_nothing_new(monkeypatch):
    """K and the overshoot target are arrays under jit: a new config of the
    same shapes (new gains, a new overshoot, new loads and errors) reuses
    the compiled controller build and chunk."""
    counts = {"build": 0, "chunk": 0}
    build, chunk = batch._build_impl, batch._run_chunk_impl

    def counting_build(*a):
        counts["build"] += 1  # runs only while tracing
        return build(*a)

    def counting_chunk(*a):
        counts["chunk"] += 1
        return chunk(*a)

    monkeypatch.setattr(batch, "_build_impl", counting_build)
    monkeypatch.setattr(batch, "_run_chunk_impl", counting_chunk)
    monkeypatch.setattr(batch, "_BUILD", None)
    monkeypatch.setattr(batch, "_RUN_CHUNK", None)
    base = {
        "seeds": [0],
        "draws": 4,
        "loads": {"C_deg_per_Nm": 200, "f_n_hz": 1.5},
        "errors": {"a": {"uniform": [-0.1, 0.1]}},
        "structure": {"plant": ["continuous"], "n_sub": [1]},
        "references": [{"kind": "step", "step_deg": 5, "k0": 2, "N": 12}],
    }
    Ks = []
    for over in (
        {"controllers": [{"kind": "pid", "K": 0.02}]},
        {"controllers": [{"kind": "pid", "K": 0.03}], "loads": {"C_deg_per_Nm": 250, "f_n_hz": 1.2}},
        {"controllers": [{"kind": "pid", "overshoot": 0.15}]},
        {"controllers": [{"kind": "pid", "overshoot": 0.25}], "errors": {"a": {"uniform": [-0.2, 0.0]}}},
    ):
        c = study.parse_config(dict(base, **over), "<t>")
        Ks.append(float(study.run_study(c, study.build_table(c), None, chunk_rows=4, progress=False).columns["K"][0]))
    assert Ks[:2] == [0.02, 0.03] and Ks[2] < Ks[3]  # the values did change: more overshoot, more gain
    # one build with a fixed K, one with the tuning rule (None is structure); one chunk for all
    assert counts == {"build": 2, "chunk": 1}


@pytest.mark.slow
def test_bench_study_reports_peak_rss(capsys):
    """`bench study` runs the study in a child process and reports its peak RSS."""
    from diffmuscle.cli import main

    argv = ["bench", "study", "--n-trials", "400", "--numpy-trials", "40", "--chunk-size", "50", "--float64", "--json"]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["trials"] == 400 and 50 < figures["rss_after_warmup_mb"] <= figures["peak_rss_mb"] < 4096
    assert figures["max_abs_rms_diff_deg"] < 1e-6  # float64: the study and the NumPy closed loop agree
