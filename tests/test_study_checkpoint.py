"""Study checkpoints that cannot mix runs (issue 12): chunks named by their
row range and stamped with the config hash, validated on load (truncated,
corrupt, foreign chunks named and run again); one run per folder (the lock
file, a stale lock taken over); ``--restart`` deleting only the study's own
files; kill -9 and resume byte-identical to an uninterrupted run (a real
subprocess); diverged trials as a status and empty cells, never nan/inf."""

from __future__ import annotations

import csv
import gc
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffmuscle import study
from diffmuscle.cli import main
from diffmuscle.io import InputError
from diffmuscle.study import batch, checkpoint, lock

REPO = Path(__file__).resolve().parents[1]

# 16 trials in two groups of 8 (compensator, PID), a 10-sample step, one substep
TINY = {
    "seeds": [0],
    "draws": 4,
    "loads": {"C_deg_per_Nm": [150, 300], "f_n_hz": 1.5},
    "errors": {"a": {"uniform": [-0.2, 0.2]}},
    "structure": {"plant": ["continuous"], "n_sub": [1]},
    "controllers": [{"name": "comp", "kind": "compensator"}, {"name": "pid", "kind": "pid", "K": 0.02}],
    "references": [{"kind": "step", "step_deg": 5, "k0": 2, "N": 10}],
}
# with chunks of 3 rows: what a full run writes
NAMES = [study.chunk_name(a, b) for a, b in [(0, 2), (3, 5), (6, 7), (8, 10), (11, 13), (14, 15)]]


def tiny(**over) -> study.StudyConfig:
    d = json.loads(json.dumps(TINY))
    d.update(over)
    return study.parse_config(d, "<tiny>")


@pytest.fixture(scope="module")
def full():
    """The tiny study, run without checkpoints: (config, table, rms_deg)."""
    config = tiny()
    table = study.build_table(config)
    return config, table, study.run_study(config, table, None, progress=False).columns["rms_deg"]


def run(config, out, **kw):
    kw.setdefault("chunk_rows", 3)
    return study.run_study(config, study.build_table(config), out, progress=False, **kw)


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file under `folder`: relative name -> (inode, bytes)."""
    return {str(f.relative_to(folder)): (f.stat().st_ino, f.read_bytes()) for f in sorted(folder.rglob("*")) if f.is_file()}


def chunk_names(out: Path) -> list[str]:
    return sorted(f.name for f in (out / "chunks").iterdir())


# --------------------------------------------------------------------------- chunk files


def test_chunks_are_named_by_row_range_and_stamped(full, tmp_path):
    config, table, rms = full
    out = tmp_path / "d"
    res = run(config, out)
    assert chunk_names(out) == NAMES
    for name in NAMES:
        with np.load(out / "chunks" / name) as z:
            assert str(z["config_hash"]) == config.hash and int(z["n_rows"]) == table.n_rows
            a, b = (int(x) for x in name[5:-4].split("-"))
            np.testing.assert_array_equal(z["rows"], np.arange(a, b + 1))
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)
    assert not (out / study.LOCK_FILE).exists()


def test_plan_chunks_cuts_at_finished_rows():
    pending = np.array([0, 1, 2, 3, 7, 8, 12])
    assert [c.tolist() for c in study.plan_chunks(pending, 3)] == [[0, 1, 2], [3], [7, 8], [12]]


def test_recomputed_chunk_overwrites_no_other(full, tmp_path):
    """Issue: a chunk's serial was the count of chunk files, so one
    recomputed chunk overwrote another (rows 1420-1439 by rows 200-219)."""
    config, table, rms = full
    out = tmp_path / "d"
    run(config, out)
    (out / "chunks" / NAMES[1]).unlink()  # rows 3..5
    before = snapshot(out / "chunks")
    res = run(config, out, chunk_rows=2)  # another chunk size on resume
    assert (res.n_run, res.n_resumed) == (3, table.n_rows - 3)
    after = snapshot(out / "chunks")
    assert sorted(after) == sorted(NAMES[:1] + [study.chunk_name(3, 4), study.chunk_name(5, 5)] + NAMES[2:])
    for name, (ino, data) in before.items():
        assert after[name] == (ino, data), f"{name} was rewritten"
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)


def _truncate_empty(p: Path, _):
    p.write_bytes(b"")  # what `truncate -s 0` does


def _truncate_half(p: Path, _):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _garbage(p: Path, _):
    p.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)


def _flip_a_byte(p: Path, _):
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF  # inside an array: the zip CRC check fails
    p.write_bytes(bytes(b))


def _foreign(p: Path, other: Path):
    shutil.copyfile(other / "chunks" / p.name, p)  # the same rows, of another config


def _wrong_rows(p: Path, _):
    shutil.copyfile(p.parent / NAMES[0], p)  # rows 0..2 under the name of rows 3..5


def _no_hash(p: Path, _):
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != "config_hash"}
    with open(p, "wb") as f:
        np.savez(f, **arrays)


def _format_2(p: Path, _):
    """A chunk of the format before K_bracketed (2026-12-25)."""
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != "K_bracketed"}
    arrays["chunk_format"] = np.asarray(2)
    with open(p, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize(
    "damage, why",
    [
        (_truncate_empty, "unreadable"),
        (_truncate_half, "unreadable"),
        (_garbage, "unreadable"),
        (_flip_a_byte, "unreadable"),
        (_foreign, "written by another config"),
        (_wrong_rows, "do not match its name"),
        (_no_hash, "no config_hash"),
        (_format_2, f"not a chunk of format {checkpoint.CHUNK_FORMAT} (no K_bracketed)"),
    ],
)
def test_bad_chunk_is_named_and_run_again(full, tmp_path, capsys, damage, why):
    """Issue: a truncated chunk stopped every resume with a BadZipFile or
    EOFError traceback."""
    config, table, rms = full
    out, other = tmp_path / "d", tmp_path / "other"
    run(config, out)
    if damage is _foreign:
        run(tiny(loads={"C_deg_per_Nm": [100, 400], "f_n_hz": 1.5}), other)
    bad = out / "chunks" / NAMES[1]
    damage(bad, other)
    capsys.readouterr()
    res = run(config, out)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(lines) == 1 and str(bad) in lines[0] and why in lines[0], err
    assert "Traceback" not in err
    assert (res.n_run, res.n_resumed) == (3, table.n_rows - 3)
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)
    assert isinstance(checkpoint.read_chunk(bad, config.hash, table.n_rows), tuple)  # replaced by a good one


def test_old_serial_chunk_is_ignored_with_a_warning(full, tmp_path, capsys):
    config, table, rms = full
    out = tmp_path / "d"
    run(config, out)
    legacy = out / "chunks" / "chunk_000001.npz"
    (out / "chunks" / NAMES[1]).rename(legacy)
    capsys.readouterr()
    res = run(config, out)
    err = capsys.readouterr().err
    assert str(legacy) in err and "without a config hash" in err and res.n_run == 3
    assert chunk_names(out) == NAMES
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)


def test_bad_chunk_over_rows_held_elsewhere_runs_nothing(full, tmp_path, capsys):
    config, _, rms = full
    out = tmp_path / "d"
    run(config, out)
    stray = out / "chunks" / study.chunk_name(0, 1)  # e.g. `truncate -s 0` on a name that was not there
    stray.write_bytes(b"")
    capsys.readouterr()
    res = run(config, out)
    err = capsys.readouterr().err
    assert str(stray) in err and "its rows are in other chunks" in err
    assert res.n_run == 0 and not stray.exists() and chunk_names(out) == NAMES
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)


def test_many_bad_chunks_are_counted_not_listed(tmp_path, capsys):
    config = tiny(draws=12)  # 48 rows
    out = tmp_path / "d"
    run(config, out, chunk_rows=2)
    for f in (out / "chunks").iterdir():
        f.write_bytes(b"")
    capsys.readouterr()
    res = run(config, out, chunk_rows=2)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == checkpoint._MAX_NAMED + 1 and f"and {24 - checkpoint._MAX_NAMED} more unusable chunks" in lines[-1]
    assert res.n_run == 48


# --------------------------------------------------------------------------- one run per folder


def _cli(tmp_path, d: dict, out: Path, *flags) -> int:
    cfg_path = tmp_path / f"cfg_{abs(hash(json.dumps(d, sort_keys=True)))}.json"
    cfg_path.write_text(json.dumps(d))
    return main(["study", str(cfg_path), "--out", str(out), "--chunk-size", "3", "--no-plots", "--quiet", *flags])


def test_second_run_on_a_locked_folder_exits_2_and_touches_nothing(full, tmp_path, capsys):
    """Issue: study X running, study Y started on the same --out with
    --restart and killed, X finishes, Y rerun reported X's rows under Y's
    hash. Now Y cannot start while X holds the folder."""
    config, _, _ = full
    out = tmp_path / "d"
    assert _cli(tmp_path, TINY, out) == 0  # X's chunks and results
    before = snapshot(out)
    held = lock._acquire(out)  # X running: its lock, held by another open file
    try:
        y = dict(TINY, draws=5)
        assert _cli(tmp_path, y, out, "--restart") == 2
        err = capsys.readouterr().err
        assert str(out) in err and f"pid {os.getpid()}" in err and "another study is running" in err
        assert "Traceback" not in err
        now = snapshot(out)
        assert now.pop(study.LOCK_FILE) and now == before
    finally:
        held.release()
    assert not (out / study.LOCK_FILE).exists()
    assert _cli(tmp_path, TINY, out) == 0  # X again: every chunk resumed, none rewritten
    assert {k: v for k, v in snapshot(out).items() if k.startswith("chunks/")} == {
        k: v for k, v in before.items() if k.startswith("chunks/")
    }


def test_foreign_chunks_of_a_concurrent_run_are_not_resumed(full, tmp_path, capsys):
    """The issue's sequence without the lock (deleted by hand, say): Y
    restarts and is killed after one chunk, X then writes its chunks into
    the folder; Y's rerun resumes only its own chunk and recomputes the rest."""
    config, table, rms = full
    x = tiny(loads={"C_deg_per_Nm": [100, 400], "f_n_hz": 1.5})
    out, xout = tmp_path / "d", tmp_path / "x"
    run(x, xout)
    with pytest.raises(KeyboardInterrupt):
        run(config, out, restart=True, stop_after_chunks=1)
    for name in NAMES[1:]:
        shutil.copyfile(xout / "chunks" / name, out / "chunks" / name)
    capsys.readouterr()
    res = run(config, out)
    err = capsys.readouterr().err
    assert err.count("written by another config") == len(NAMES) - 1
    assert (res.n_resumed, res.n_run) == (3, table.n_rows - 3)
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("content", ["dead", "empty"])
def test_stale_lock_is_taken_over(full, tmp_path, capsys, content):
    import socket

    config, _, rms = full
    out = tmp_path / "d"
    out.mkdir()
    pid = _dead_pid()
    text = json.dumps({"pid": pid, "host": socket.gethostname()}) if content == "dead" else ""
    (out / study.LOCK_FILE).write_text(text)
    res = run(config, out)
    err = capsys.readouterr().err
    assert "taking over a stale lock" in err and str(out / study.LOCK_FILE) in err
    assert (f"pid {pid}, no longer running" in err) == (content == "dead")
    assert not (out / study.LOCK_FILE).exists()
    np.testing.assert_array_equal(res.columns["rms_deg"], rms)


def test_lock_removed_on_interrupt_and_on_error(full, tmp_path):
    config, _, _ = full
    out = tmp_path / "d"
    with pytest.raises(KeyboardInterrupt):
        run(config, out, stop_after_chunks=1)
    assert not (out / study.LOCK_FILE).exists()
    with pytest.raises(InputError, match="different config"):
        run(tiny(draws=5), out)
    assert not (out / study.LOCK_FILE).exists()
    fresh = tmp_path / "fresh"
    with study.study_lock(fresh):
        assert (fresh / study.LOCK_FILE).exists()
        with study.study_lock(fresh):  # re-entrant within the process
            pass
        assert json.loads((fresh / study.LOCK_FILE).read_text())["pid"] == os.getpid()
    assert not fresh.exists()  # created for the lock only, left empty: removed


@pytest.mark.parametrize("n_rows", [5, "16"])
def test_inconsistent_state_names_its_field(full, tmp_path, capsys, n_rows):
    """A state edited to another n_rows was "a different config (hash X, this config X)", the two hashes
    equal (an audit, 2026-12-25): the message names the field that contradicts the hash."""
    config, _, _ = full
    out = tmp_path / "d"
    assert _cli(tmp_path, TINY, out) == 0
    state = json.loads((out / study.STATE_FILE).read_text())
    state["n_rows"] = n_rows
    (out / study.STATE_FILE).write_text(json.dumps(state))
    before = snapshot(out)
    capsys.readouterr()
    assert _cli(tmp_path, TINY, out) == 2
    err = capsys.readouterr().err
    assert f"{out / study.STATE_FILE}: field n_rows is {n_rows!r}, but its config_hash {config.hash} is this config's" in err
    assert "whose table has n_rows = 16: the checkpoint state is inconsistent" in err and "--restart" in err
    assert "different config" not in err and "Traceback" not in err
    assert snapshot(out) == before
    assert _cli(tmp_path, TINY, out, "--restart") == 0


def _user_file(tmp_path: Path) -> Path:
    mine = tmp_path / "user" / "notes.txt"
    mine.parent.mkdir()
    mine.write_text("thesis")
    return mine


@pytest.mark.parametrize("flags", [[], ["--restart"]])
@pytest.mark.parametrize("what", ["chunk folder", "chunk link", "lock folder", "lock link", "results link", "state folder"])
def test_folder_or_link_at_a_study_path_is_refused_untouched(full, tmp_path, capsys, what, flags):
    """A folder at a chunk's name was reported "deleted, its rows run again", was not, and the write then
    crashed (IsADirectoryError), as a folder at study.lock did; a link at results.csv was replaced by a file,
    and one at study.lock had the lock written through it into the user's file (an audit, 2026-12-25).
    Now each is refused before anything runs, with --restart too, and left as it was."""
    out = tmp_path / "d"
    assert _cli(tmp_path, TINY, out) == 0
    mine = _user_file(tmp_path)
    name = {"chunk": f"chunks/{NAMES[0]}", "lock": study.LOCK_FILE, "results": "results.csv", "state": study.STATE_FILE}
    path = out / name[what.split()[0]]
    if path.exists():
        path.unlink()
    if what.endswith("folder"):
        path.mkdir()
        (path / "keep.txt").write_text("mine")
    else:
        path.symlink_to(mine)
    before = snapshot(out), sorted(str(f.relative_to(out)) for f in out.rglob("*"))
    capsys.readouterr()
    assert _cli(tmp_path, TINY, out, *flags) == 2
    err = capsys.readouterr().err
    kind = "a folder" if what.endswith("folder") else "a symbolic link"
    assert f"{path}: is {kind}, where the study keeps its " in err
    assert "never deletes or replaces what it did not create, with --restart too: move it away yourself" in err
    assert "deleted" not in err and "Traceback" not in err
    assert (snapshot(out), sorted(str(f.relative_to(out)) for f in out.rglob("*"))) == before
    assert mine.read_text() == "thesis" and sorted(p.name for p in mine.parent.iterdir()) == ["notes.txt"]
    assert path.is_symlink() == what.endswith("link")


def test_linked_figure_folder_is_refused(full, tmp_path):
    """Figures written through a link at OUT/plots would land outside the output folder."""
    config, _, _ = full
    out = tmp_path / "d"
    run(config, out)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "plots").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(InputError, match=r"plots: is a symbolic link, where the study keeps its figure folder \(a folder"):
        run(config, out, write=True, plots=True)
    assert not any(elsewhere.iterdir()) and not (out / "results.csv").exists()
    run(config, out, write=True, plots=False)  # no figures: the link is not in the way
    assert (out / "results.csv").is_file() and not any(elsewhere.iterdir())


# --------------------------------------------------------------------------- --restart


def test_restart_deletes_only_the_studys_own_files(full, tmp_path):
    config, _, _ = full
    out = tmp_path / "d"
    run(config, out, write=True, plots=True, formats=("png", "svg"))
    assert (out / "plots" / "rms_vs_errors.png").exists() and (out / "plots" / "rms_vs_errors.svg").exists()
    mine = {
        "notes.txt": b"thesis",
        "chunks/keep.npz": b"mine",
        "chunks/rows_of_my_own.npz": b"mine too",
        "plots/figure1.png": b"\x89PNG mine",
    }
    for name, data in mine.items():
        (out / name).write_bytes(data)
    # a temporary of a write killed half-way: ours, removed
    (out / "chunks" / ".rows_0000000-0000002.npz.abc123.tmp").write_bytes(b"")
    other = tiny(draws=5)
    with pytest.raises(InputError, match="--restart"):
        run(other, out)
    res = run(other, out, restart=True, chunk_rows=4, write=True, plots=False)
    for name, data in mine.items():
        assert (out / name).read_bytes() == data, name
    assert sorted(n for n in chunk_names(out) if n.startswith(("rows_0", "."))) == [
        study.chunk_name(a, b) for a, b in [(0, 3), (4, 7), (8, 9), (10, 13), (14, 17), (18, 19)]
    ]
    assert not (out / "plots" / "rms_vs_errors.png").exists()  # the old figure: ours, gone
    assert not (out / "plots" / "rms_vs_errors.svg").exists()  # in every format
    # figures written again beside a user's file in plots/: the file stays
    run(other, out, write=True, plots=True)
    assert (out / "plots" / "figure1.png").read_bytes() == mine["plots/figure1.png"]
    assert (out / "plots" / "rms_vs_errors.png").exists()
    assert json.loads((out / "summary.json").read_text())["config_hash"] == other.hash
    assert res.n_resumed == 0


def test_a_stale_plots_temporary_loses_only_the_studys_figures(tmp_path):
    # a `.plots.XXXX.tmp` folder left by a killed write is ours by name, but what is in it
    # may not be: only the figure files a study writes go, and the folder only if then empty
    out = tmp_path / "d"
    ours, mixed = out / ".plots.abc12345.tmp", out / ".plots.def67890.tmp"
    for d in (ours, mixed):
        d.mkdir(parents=True)
        (d / "rms_vs_errors.png").write_bytes(b"\x89PNG")
        (d / "rms_loads.svg").write_text("<svg/>")
    (mixed / "thesis.tex").write_text("mine")
    checkpoint.remove_stale_temps(out)
    assert not ours.exists()
    assert sorted(p.name for p in mixed.iterdir()) == ["thesis.tex"]
    assert (mixed / "thesis.tex").read_text() == "mine"


# --------------------------------------------------------------------------- kill -9 and resume


def _study_cmd(cfg: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "diffmuscle.cli", "study", str(cfg), "--out", str(out), "--chunk-size", "1", "--no-plots"]


def test_sigkill_and_resume_is_byte_identical(tmp_path):
    """A real `diffmuscle study` killed with SIGKILL once a chunk exists,
    then rerun: every result file and chunk is byte-identical to an
    uninterrupted run's."""
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(dict(TINY, draws=12)))  # 48 trials, 48 chunks
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    ref, out = tmp_path / "ref", tmp_path / "killed"
    uninterrupted = subprocess.Popen(_study_cmd(cfg, ref), cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    victim = subprocess.Popen(_study_cmd(cfg, out), cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        t0 = time.monotonic()
        while not (out / "chunks").is_dir() or not any(f.name.startswith("rows_") for f in (out / "chunks").iterdir()):
            assert victim.poll() is None, victim.communicate()
            assert time.monotonic() - t0 < 120
            time.sleep(0.002)
        victim.send_signal(signal.SIGKILL)
        victim.communicate()
        assert victim.returncode == -signal.SIGKILL
        assert not (out / "results.csv").exists()  # killed before the end
        n_done = sum(f.name.startswith("rows_") for f in (out / "chunks").iterdir())
        assert 1 <= n_done < 48
        assert (out / study.LOCK_FILE).exists()  # SIGKILL runs no cleanup
        rerun = subprocess.run(_study_cmd(cfg, out), cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert rerun.returncode == 0, rerun.stderr
        assert "taking over a stale lock" in rerun.stderr and "resumed" in rerun.stderr
    finally:
        for p in (victim, uninterrupted):
            if p.poll() is None:
                p.kill()
    stdout, stderr = uninterrupted.communicate(timeout=300)
    assert uninterrupted.returncode == 0, stderr
    assert rerun.stdout == stdout.decode()  # the same summary table
    a, b = snapshot(ref), snapshot(out)
    assert sorted(a) == sorted(b)
    assert "results.csv" in a and "results.npz" in a and study.LOCK_FILE not in b
    for name in a:
        assert a[name][1] == b[name][1], f"{name} differs"


# --------------------------------------------------------------------------- diverged trials


def test_diverged_rows_have_a_status_and_empty_cells(full, tmp_path, monkeypatch):
    """Issue: a diverged row wrote inf, a compensator row nan for K. Rows of
    the larger load diverge here (inf for the compensator, nan for the PID),
    by a wrapper around the compiled closed loop."""
    config, table, rms = full
    real = batch._get_run_chunk()

    def diverging(ctrl_all, refs_all, truth, idx, X, *rest):
        r, lo, hi = real(ctrl_all, refs_all, truth, idx, X, *rest)
        big = np.asarray(X)[:, 0] == 300.0  # X's first column is C_deg_per_Nm
        bad = np.inf if study.controller_gain(ctrl_all) is None else np.nan
        return np.where(big, bad, np.asarray(r)), lo, hi

    monkeypatch.setattr(batch, "_RUN_CHUNK", diverging)
    out = tmp_path / "d"
    res = run(config, out, write=True, plots=True)
    c = res.columns
    big = c["C_deg_per_Nm"] == 300.0
    assert list(np.unique(c["status"][big])) == ["diverged"] and list(np.unique(c["status"][~big])) == ["ok"]
    assert np.all(np.isnan(c["rms_deg"][big])) and np.array_equal(c["rms_deg"][~big], rms[~big])
    s = res.summary
    assert s["n_diverged"] == 8 and [e["n_diverged"] for e in s["by_controller"]] == [4, 4]
    assert [e["n_finite"] for e in s["by_controller"]] == [4, 4]
    assert "(4 diverged)" in study.format_summary(s["by_controller"])
    summary_text = (out / "summary.json").read_text()
    assert "NaN" not in summary_text and "Infinity" not in summary_text
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == table.n_rows
    for r in rows:
        for k, v in r.items():
            assert v.lower() not in ("nan", "inf", "-inf", "infinity"), (k, v)
            if k in ("rms_deg", "K") and v:
                assert math.isfinite(float(v))
        assert (r["rms_deg"] == "") == (r["status"] == "diverged")
        assert (r["K"] == "") == (r["controller_kind"] == "compensator")
        if r["controller_kind"] == "pid":
            assert float(r["K"]) == 0.02
    text = (out / "results.csv").read_text().lower()
    assert "nan" not in text and "inf" not in text
    # a resume reads the diverged rows back from their chunks: the same files
    first = (out / "results.csv").read_bytes()
    monkeypatch.setattr(batch, "_RUN_CHUNK", None)
    res2 = run(config, out, write=True, plots=False)
    assert res2.n_run == 0 and (out / "results.csv").read_bytes() == first


# --------------------------------------------------------------------------- Ctrl-C


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_ctrl_c_lost_in_a_gc_callback_still_stops_the_study(full, tmp_path, monkeypatch):
    """An audit (2026-12-24): Ctrl-C during a study was swallowed 2 times in
    6, printed as "Exception ignored in: _xla_gc_callback", and the study
    ran to its end. Here SIGINT's handler runs inside a gc callback, as
    then: the study stops at the end of that chunk, its chunks kept."""
    config, table, _ = full
    real = batch._get_run_chunk()
    calls = []

    def interrupted_in_gc(*args):
        calls.append(1)
        if len(calls) == 2:

            def callback(phase, info):
                gc.callbacks.remove(callback)
                signal.getsignal(signal.SIGINT)(signal.SIGINT, None)  # raises: the exception is lost

            gc.callbacks.append(callback)
            gc.collect()
        return real(*args)

    monkeypatch.setattr(batch, "_RUN_CHUNK", interrupted_in_gc)
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt, match="end of a chunk"):
        run(config, tmp_path / "d")
    assert signal.getsignal(signal.SIGINT) is before
    assert len(calls) == 2 and chunk_names(tmp_path / "d") == NAMES[:2]
    res = run(config, tmp_path / "d")
    assert (res.n_run, res.n_resumed) == (table.n_rows - 6, 6)
