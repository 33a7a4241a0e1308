"""`diffmuscle study --distributed` on JAX's multi-controller runtime: two
local processes (gloo collectives on the CPU) give the results of one
process, only process 0 writes, and killing one process mid-run then
rerunning both resumes from the checkpoint."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffmuscle import study

REPO = Path(__file__).resolve().parents[1]
CONFIG = {
    "seeds": [0],
    "draws": 6,
    "loads": {"C_deg_per_Nm": [150, 300], "f_n_hz": 1.5},
    "errors": {"a": {"uniform": [-0.2, 0.2]}},
    "noise_deg": 0.05,
    "structure": {"plant": ["continuous"], "n_sub": [1]},
    "controllers": [{"name": "comp", "kind": "compensator"}],
    "references": [{"kind": "step", "step_deg": 5, "k0": 2, "N": 12}],
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(config: Path, outs: list[Path], chunk: int) -> list[subprocess.Popen]:
    """Process i of 2 writes to (or, if not process 0, would write to) outs[i]."""
    port = free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    env.pop("XLA_FLAGS", None)  # one CPU device per process: the mesh spans both processes
    procs = []
    for i, out in enumerate(outs):
        argv = [sys.executable, "-m", "diffmuscle", "study", str(config), "--out", str(out), "--no-plots", "--distributed"]
        argv += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i), "--chunk-size", str(chunk)]
        procs.append(subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return procs


def finish(procs, timeout=240) -> list[tuple[int, str, str]]:
    out = []
    for p in procs:
        try:
            o, e = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            o, e = p.communicate()
        out.append((p.returncode, o, e))
    return out


def single(d: dict) -> dict[str, np.ndarray]:
    config = study.parse_config(d, "<single>")
    return study.run_study(config, study.build_table(config), None, progress=False).columns


def test_two_processes_equal_one_and_only_process_0_writes(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps(CONFIG))
    outs = [tmp_path / "out0", tmp_path / "out1"]
    results = finish(launch(tmp_path / "c.json", outs, chunk=4))
    for rc, _, err in results:
        assert rc == 0, err[-3000:]
    assert not outs[1].exists()  # process 1 wrote nothing, not even its folder
    printed = [[ln for ln in o.splitlines() if not ln.startswith("[Gloo]")] for _, o, _ in results]
    assert any(ln.startswith("comp ") for ln in printed[0]) and printed[1] == []  # the summary table: process 0 only
    ref = single(CONFIG)
    with np.load(outs[0] / "results.npz") as z:
        np.testing.assert_allclose(z["rms_deg"], ref["rms_deg"], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(z["row"], ref["row"])
    assert len(list((outs[0] / "chunks").glob("rows_*.npz"))) == 12 // 4


@pytest.mark.slow
def test_killed_process_and_rerun_resumes(tmp_path):
    d = dict(CONFIG, draws=150)  # 300 trials in chunks of 2: long enough to be killed mid-run
    (tmp_path / "c.json").write_text(json.dumps(d))
    out = tmp_path / "out"
    procs = launch(tmp_path / "c.json", [out, out], chunk=2)
    t0 = time.monotonic()
    while len(list((out / "chunks").glob("rows_*.npz")) if (out / "chunks").is_dir() else []) < 5:
        assert time.monotonic() - t0 < 180 and procs[0].poll() is None, "the run ended before it was killed"
        time.sleep(0.02)
    procs[1].send_signal(signal.SIGKILL)
    try:
        procs[0].wait(timeout=20)  # its collectives lose their peer: it fails, or hangs until killed
    except subprocess.TimeoutExpired:
        procs[0].send_signal(signal.SIGKILL)
    finish(procs)
    assert not (out / "results.npz").exists()
    n_done = sum(1 for _ in (out / "chunks").glob("rows_*.npz"))
    assert 0 < n_done < 150
    results = finish(launch(tmp_path / "c.json", [out, out], chunk=2))
    for rc, _, err in results:
        assert rc == 0, err[-3000:]
    resumed = [line for line in results[0][2].splitlines() if "resumed" in line]
    assert resumed and int(resumed[0].split("resumed ")[1].split()[0]) == 2 * n_done
    ref = single(d)
    with np.load(out / "results.npz") as z:
        np.testing.assert_allclose(z["rms_deg"], ref["rms_deg"], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--coordinator", "127.0.0.1:1"], "need --distributed"),
        (["--distributed", "--coordinator", "127.0.0.1:1"], "together, or none of them"),
        (
            ["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
            "--process-id must be in",
        ),
        (["--distributed", "--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "--num-processes must be >= 1"),
    ],
)
def test_distributed_flags_are_checked_first(tmp_path, capsys, flags, needle):
    from diffmuscle.cli import main

    (tmp_path / "c.json").write_text(json.dumps(CONFIG))
    assert main(["study", str(tmp_path / "c.json"), "--out", str(tmp_path / "o"), *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
