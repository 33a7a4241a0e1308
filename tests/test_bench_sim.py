"""`diffmuscle bench sim` end to end on a tiny batch: the simulator agrees
with the NumPy loop it is timed against, on both plants, and every figure is
reported."""

import json

import numpy as np

from diffmuscle.cli import main


def test_bench_sim_agrees_with_numpy_and_reports_every_figure(capsys):
    argv = ["bench", "sim", "--batches", "1,4", "--steps", "30", "--numpy-max-batch", "4"]
    argv += ["--chunk", "2", "--grad-chunk", "2", "--repeats", "2", "--json"]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["bench"] == "sim" and figures["dtype"] == "float64"
    rows = figures["results"]
    assert [(r["plant"], r["batch"]) for r in rows] == [("discrete", 1), ("discrete", 4), ("continuous", 1), ("continuous", 4)]
    for r in rows:
        # the same trial losses as the independent NumPy implementation
        assert r["max_rel_diff_vs_numpy"] < 1e-12, r
        for key in ("diffmuscle_ns_per_trial_step", "numpy_ns_per_trial_step", "speedup_vs_numpy", "grad_over_forward"):
            assert np.isfinite(r[key]) and r[key] > 0, (key, r)
        assert r["compile_s"] >= 0 and r["grad_compile_s"] >= 0
