"""The command line starts fast (issue 13, goal 1): ``--help``, every
``COMMAND --help`` and ``--version`` import no JAX (nor NumPy); the
persistent compilation cache is on by default, in ``DIFFMUSCLE_CACHE_DIR`` or
the user's cache folder, off with ``--no-cache``, never an error; a second
``control`` reads every program it needs from the cache; ``bench cli`` runs.
No timings are asserted (the machine is shared): `bench cli` reports them."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from diffmuscle.cli import COMMANDS, _usable_cache_dir, default_cache_dir, host_tag

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "numpy", "equinox", "scipy", "matplotlib")
CONTROL = ["--load", "C=200,zeta=2,f_n=1,phi_nom=95", "--controller", "pid", "--K", "0.02"]


def _env(**extra) -> dict:
    env = {**os.environ, **extra}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _diffmuscle(*args, cwd, timeout=300, **env):
    return subprocess.run(
        [sys.executable, "-m", "diffmuscle", *args], cwd=cwd, env=_env(**env), capture_output=True, text=True, timeout=timeout
    )


# --------------------------------------------------------------------------- no JAX for help and version


def test_help_and_version_import_no_jax():
    """Each argument list runs `main` in the same fresh interpreter (stdout
    discarded, SystemExit caught); after each, no heavy module may be loaded."""
    argvs = [["--help"], ["--version"], *[[c, "--help"] for c in COMMANDS], ["bench", "cli", "--help"]]
    code = textwrap.dedent(
        f"""
        import contextlib, io, json, sys
        from diffmuscle.cli import main
        heavy = {HEAVY!r}
        seen = {{}}
        for argv in {argvs!r}:
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                try:
                    main(argv)
                except SystemExit as e:
                    assert e.code in (0, None), (argv, e.code)
            assert out.getvalue().strip(), argv
            seen[" ".join(argv)] = sorted(m for m in sys.modules if m.split(".")[0] in heavy)
        print(json.dumps(seen))
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(seen) == len(argvs)
    assert {argv: mods for argv, mods in seen.items() if mods} == {}


@pytest.mark.parametrize("arg", ["--help", "--version"])
def test_entry_point_imports_no_jax(arg, tmp_path):
    """The real entry path (``python -m diffmuscle``), seen by ``-X importtime``."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "diffmuscle", arg],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    imported = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert imported, "no -X importtime output"
    assert sorted(m for m in imported if m.split(".")[0] in HEAVY) == []


# --------------------------------------------------------------------------- the quick exit


def test_quick_exit_keeps_what_python_s_exit_does(tmp_path):
    """`cli._exit_quickly` skips the interpreter's teardown but not what a
    program's output depends on: a thread that is not a daemon finishes, the
    atexit handlers run (here after it, as Python's own exit orders them),
    buffered stdout reaches the pipe, and the status is kept; a message
    status prints and exits 1."""
    code = textwrap.dedent(
        """
        import atexit, sys, threading, time
        from diffmuscle.cli import _exit_quickly
        atexit.register(lambda: print("atexit ran", flush=False))
        threading.Thread(target=lambda: (time.sleep(0.3), print("thread done"))).start()
        sys.stdout.write("x" * 100000)  # more than a pipe's buffer, left unflushed
        _exit_quickly(int(sys.argv[1]) if sys.argv[1].isdigit() else sys.argv[1])
        print("not reached")
        """
    )
    for status, rc in (("3", 3), ("0", 0), ("a message", 1)):
        proc = subprocess.run([sys.executable, "-c", code, status], env=_env(), capture_output=True, text=True, timeout=60)
        assert proc.returncode == rc, proc.stderr
        assert proc.stdout.startswith("x" * 100000)
        assert proc.stdout[100000:].splitlines() == ["thread done", "atexit ran"]
        assert proc.stderr == ("a message\n" if rc == 1 else "")


def test_the_program_keeps_main_s_status_and_output(tmp_path):
    """``python -m diffmuscle`` (`cli.entry`): --help prints all of `main`'s
    help, a usage error exits 2, an input error exits 2 with its one line."""
    from diffmuscle.cli import build_parser

    proc = _diffmuscle("--help", cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout == build_parser().format_help()
    proc = _diffmuscle("fit", cwd=tmp_path)
    assert proc.returncode == 2 and "required" in proc.stderr
    proc = _diffmuscle("fit", str(tmp_path / "none"), "--out", str(tmp_path / "o.json"), cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1].startswith("diffmuscle fit: error:")
    assert not (tmp_path / "o.json").exists()


# --------------------------------------------------------------------------- the cache folder


def test_cache_folder_choice():
    home = "/home/someone"
    linux = {"HOME": home}
    assert default_cache_dir(linux, "linux") == Path(home, ".cache", "diffmuscle", "jax")
    assert default_cache_dir({**linux, "XDG_CACHE_HOME": "/var/cache/me"}, "linux") == Path("/var/cache/me/diffmuscle/jax")
    # the XDG spec: a relative XDG_CACHE_HOME is ignored, and so is an empty one
    assert default_cache_dir({**linux, "XDG_CACHE_HOME": "rel/cache"}, "linux") == Path(home, ".cache", "diffmuscle", "jax")
    assert default_cache_dir({**linux, "XDG_CACHE_HOME": ""}, "linux") == Path(home, ".cache", "diffmuscle", "jax")
    # DIFFMUSCLE_CACHE_DIR wins everywhere, used as is; empty means unset
    for platform in ("linux", "darwin", "win32"):
        env = {**linux, "XDG_CACHE_HOME": "/x", "LOCALAPPDATA": "C:/L", "DIFFMUSCLE_CACHE_DIR": "/tmp/dm-cache"}
        assert default_cache_dir(env, platform) == Path("/tmp/dm-cache")
    assert default_cache_dir({**linux, "DIFFMUSCLE_CACHE_DIR": ""}, "linux") == Path(home, ".cache", "diffmuscle", "jax")
    assert default_cache_dir(linux, "darwin") == Path(home, "Library", "Caches", "diffmuscle", "jax")
    assert default_cache_dir({**linux, "LOCALAPPDATA": "C:/Users/me/AppData/Local"}, "win32") == Path(
        "C:/Users/me/AppData/Local", "diffmuscle", "jax"
    )


def test_an_unusable_cache_folder_is_a_warning(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    assert _usable_cache_dir({"DIFFMUSCLE_CACHE_DIR": str(blocker / "cache")}) is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning: compilation cache off" in err and str(blocker / "cache") in err
    made = tmp_path / "new" / "cache"
    assert _usable_cache_dir({"DIFFMUSCLE_CACHE_DIR": str(made)}) == made / host_tag() and (made / host_tag()).is_dir()


def test_a_cache_folder_where_nothing_can_be_made_is_a_warning(tmp_path, capsys, monkeypatch):
    """`os.access` passes for root where nothing can be created: the folder is tried, as --out is."""
    from diffmuscle import outputs

    monkeypatch.setattr(outputs, "probe_folder", lambda folder: "Read-only file system")
    path = tmp_path / "cache"
    assert _usable_cache_dir({"DIFFMUSCLE_CACHE_DIR": str(path)}) is None
    err = capsys.readouterr().err
    assert err == f"diffmuscle: warning: compilation cache off: cannot use {path / host_tag()}: Read-only file system\n"


def test_host_tag_is_stable_and_a_plain_name():
    tag = host_tag()
    assert tag == host_tag() and "/" not in tag and "-" in tag and len(tag.rsplit("-", 1)[1]) == 12


def test_the_command_runs_without_a_usable_cache_folder(tmp_path):
    """One warning line, then the command goes on (here to its own input error)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("x\n")
    proc = _diffmuscle(
        "control", "--model", str(tmp_path / "missing.json"), *CONTROL, cwd=tmp_path, DIFFMUSCLE_CACHE_DIR=str(blocker / "c")
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2 and "warning: compilation cache off" in lines[0] and lines[1].startswith("diffmuscle control: error:")


# --------------------------------------------------------------------------- the cache at work


@pytest.fixture(scope="module")
def model_json(tmp_path_factory):
    from diffmuscle import io

    path = tmp_path_factory.mktemp("cli-start") / "model.json"
    io.write_params(path, io.shipped_params())
    return path


def _cache_log(stderr: str) -> dict:
    """Counts of JAX's persistent-cache debug lines (JAX_LOGGING_LEVEL=DEBUG)."""
    return {
        "hit": stderr.count("Persistent compilation cache hit"),
        "miss": stderr.count("PERSISTENT COMPILATION CACHE MISS"),
    }


def test_a_second_control_reads_the_cache(model_json, tmp_path):
    cache = tmp_path / "cache"
    runs = []
    for i in range(2):
        proc = _diffmuscle(
            "control", "--model", str(model_json), *CONTROL, "--out", str(tmp_path / f"out{i}"), cwd=tmp_path,
            DIFFMUSCLE_CACHE_DIR=str(cache), JAX_LOGGING_LEVEL="DEBUG",
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs.append((json.loads(proc.stdout), _cache_log(proc.stderr), sorted(p.name for p in cache.rglob("*-cache"))))
    (first, log1, files1), (second, log2, files2) = runs
    assert log1["miss"] > 0 and files1, "the first run wrote no cache entry"
    assert log2["miss"] == 0 and log2["hit"] >= log1["miss"], f"the second run compiled again: {log1} then {log2}"
    assert files2 == files1
    assert second == first


@pytest.mark.parametrize("how", ["--no-cache", "DIFFMUSCLE_NO_CACHE=1"])
def test_no_cache_writes_nothing(model_json, tmp_path, how):
    cache = tmp_path / "cache"
    flag, env = ([how], {}) if how.startswith("--") else ([], dict([how.split("=")]))
    proc = _diffmuscle(
        *flag, "control", "--model", str(model_json), *CONTROL, "--out", str(tmp_path / "out"), cwd=tmp_path,
        DIFFMUSCLE_CACHE_DIR=str(cache), JAX_LOGGING_LEVEL="DEBUG", **env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not cache.exists()
    assert _cache_log(proc.stderr) == {"hit": 0, "miss": 0}


# --------------------------------------------------------------------------- bench cli


def test_bench_cli_smallest(tmp_path):
    proc = _diffmuscle("bench", "cli", "--only", "version,help,control", "--runs", "1", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    figures = json.loads(proc.stdout)
    assert list(figures["commands"]) == ["version", "help", "control"]
    for c in figures["commands"].values():
        assert c["cold_s"] > 0 and len(c["warm_s"]) == 1 and isinstance(c["met"], bool)
    assert figures["cache_entries_after_cold"] > 0
    assert figures["cache_entries_after_warm"] == figures["cache_entries_after_cold"]
    assert "goal (warm)" in proc.stderr and "control" in proc.stderr  # the table, on stderr with --json


def test_bench_cli_refuses_unknown_names(tmp_path):
    proc = _diffmuscle("bench", "cli", "--only", "version,nope", cwd=tmp_path, timeout=120)
    assert proc.returncode == 2 and "nope" in proc.stderr
