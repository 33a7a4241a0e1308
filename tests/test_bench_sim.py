"""`diffmuscle bench sim` end to end on a tiny batch: the simulator agrees
with the NumPy loop it is timed against, on both plants, and every figure is
reported."""

import json

import numpy as np

from diffmuscle.bench.sim import goal_verdicts
from diffmuscle.cli import main


def test_bench_sim_agrees_with_numpy_and_reports_every_figure(capsys):
    argv = ["bench", "sim", "--batches", "1,4", "--steps", "30", "--numpy-max-batch", "4"]
    argv += ["--chunk", "2", "--grad-chunk", "2", "--repeats", "2", "--json"]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["bench"] == "sim" and figures["dtype"] == "float64"
    rows = figures["results"]
    assert [(r["plant"], r["batch"]) for r in rows] == [("discrete", 1), ("discrete", 4), ("continuous", 1), ("continuous", 4)]
    # the goals apply at their own batch sizes only, none of which this run has
    assert figures["goals"] == []
    assert len(figures["load_average_before"]) == 3 and len(figures["load_average_after"]) == 3
    for r in rows:
        # the same trial losses as the independent NumPy implementation
        assert r["max_rel_diff_vs_numpy"] < 1e-12, r
        for key in ("diffmuscle_ns_per_trial_step", "numpy_ns_per_trial_step", "speedup_vs_numpy", "grad_over_forward"):
            assert np.isfinite(r[key]) and r[key] > 0, (key, r)
        assert r["compile_s"] >= 0 and r["grad_compile_s"] >= 0


def test_goal_verdicts_only_at_the_sizes_each_goal_names():
    rows = [
        {"plant": "continuous", "batch": 1000, "grad_over_forward": 3.9, "diffmuscle_ns_per_trial_step": 50.0},
        {"plant": "continuous", "batch": 100000, "grad_over_forward": 4.1, "diffmuscle_ns_per_trial_step": 30.0},
        {"plant": "continuous", "batch": 4, "grad_over_forward": 1.0},
        {"plant": "discrete", "batch": 100000, "diffmuscle_ns_per_trial_step": 2.5, "grad_over_forward": 3.0},
        {"plant": "discrete", "batch": 1000, "diffmuscle_ns_per_trial_step": 1.0},
    ]
    got = [(g["plant"], g["batch"], g["figure"], g["value"], g["met"]) for g in goal_verdicts(rows)]
    assert got == [
        ("continuous", 1000, "grad_over_forward", 3.9, True),
        ("continuous", 100000, "grad_over_forward", 4.1, False),
        ("discrete", 100000, "diffmuscle_ns_per_trial_step", 2.5, False),
    ]
    # a row whose gradient was not timed has no verdict for it
    assert goal_verdicts([{"plant": "continuous", "batch": 1000, "diffmuscle_ns_per_trial_step": 50.0}]) == []
