"""The `diffmuscle` command. Each subcommand lives in `diffmuscle/commands/`
as a module with ``register(subparsers)``; numerics stay in the library.

x64 is switched on here (identification needs float64); a command that may
run in float32 (`study --float32`) switches it off again itself.

Errors and warnings print one line each on stderr: ``diffmuscle CMD: error:
...`` (exit 2) and ``diffmuscle CMD: warning: ...``. Bad input raises
`InputError`; a ValueError, RuntimeError, OSError, ArithmeticError,
MemoryError or UnicodeError of the library (RecursionError is a
RuntimeError) is reported the same way, with its type, and its traceback
only when the environment sets ``DIFFMUSCLE_DEBUG=1``. Any other exception
is a bug and keeps its traceback.

**Compilation cache.** JAX's persistent compilation cache is on for every
command, so that compiled programs are read back from disk from the second
call on instead of compiled again: in ``DIFFMUSCLE_CACHE_DIR`` if the
environment sets it, else in the user's cache folder (`default_cache_dir`:
``$XDG_CACHE_HOME/diffmuscle/jax``, by default ``~/.cache/diffmuscle/jax``,
on Linux), in a subfolder per kind of CPU (`host_tag`). ``diffmuscle
--no-cache COMMAND`` (or ``DIFFMUSCLE_NO_CACHE=1``) runs without it. A cache folder
that cannot be created or written is a one-line warning, never an error. The
cache is switched on here, not on library import, and only before JAX
compiles anything in the process (a library user's own settings win: see
`enable_compilation_cache`). Beside it, in ``exported/``, the program
keeps its largest programs exported (`diffmuscle._exported`), so that a
later call neither traces nor lowers them again (`entry` only: `main`
called in-process does not; ``DIFFMUSCLE_NO_EXPORTED=1`` keeps the cache
without them).
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import sys
import threading
import traceback
import warnings
from pathlib import Path

from ._xla_flags import prefer_fast_compilation, prefer_fast_execution

# Subcommand modules, in the order `diffmuscle --help` lists them.
COMMANDS = ["reproduce", "simulate", "synth", "design", "import", "fit", "control", "study", "bench"]
# A command whose module is not named after it (`import` is a Python keyword).
_MODULES = {"import": "import_"}

# Library errors that reach the command line as one line and exit 2 (see the
# module docstring); TypeError, KeyError, AttributeError, ... stay tracebacks.
CLEAN_ERRORS = (ValueError, RuntimeError, OSError, ArithmeticError, MemoryError, UnicodeError)
_MAX_MESSAGE = 1000  # characters of an error's one line (XLA messages run to pages)

CACHE_ENV = "DIFFMUSCLE_CACHE_DIR"
# Set by `entry`: this process is the program itself, so `main` may keep exported programs
# (`_exported`) beside the compilation cache. A caller of `main` in its own process (the
# tests) keeps its programs in memory and is not switched over to them half-way.
_IN_PROGRAM = False
NO_CACHE_ENV = "DIFFMUSCLE_NO_CACHE"  # set (not 0): as --no-cache, for good
NO_EXPORTED_ENV = "DIFFMUSCLE_NO_EXPORTED"  # set (not 0): the compilation cache without the exported programs
# Compilations of at least this many seconds are written to the cache. JAX's
# default (1 s) would keep almost nothing: a command compiles dozens of small
# programs of 10-200 ms each, and together they are its start-up time.
CACHE_MIN_COMPILE_TIME_S = 0.0
# Commands that compile far more than they run: XLA's older CPU fusion emitters
# compile their programs in about 60 % of the time (`_xla_flags`); the others
# (simulations, studies, benchmarks) keep XLA's default, which runs faster.
COMPILE_BOUND_COMMANDS = ("fit", "reproduce")
# Commands that run far more than they compile: multi-output fusion runs the
# continuous plant's closed loops 13-22 % faster (`_xla_flags`).
RUN_BOUND_COMMANDS = ("study", "bench study")


def command_bound(args) -> str | None:
    """What the parsed command spends its time on, as far as XLA's options
    go: ``"compile"`` (`COMPILE_BOUND_COMMANDS`), ``"run"``
    (`RUN_BOUND_COMMANDS`) or None (XLA's defaults)."""
    name = " ".join(filter(None, (args.command, getattr(args, "bench", None))))
    if args.command in COMPILE_BOUND_COMMANDS:
        return "compile"
    return "run" if name in RUN_BOUND_COMMANDS else None


def package_version() -> str:
    """The installed package's version, from its metadata (no jax import)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diffmuscle")
    except PackageNotFoundError:
        return "unknown (not installed)"


def default_cache_dir(environ=None, platform: str | None = None) -> Path:
    """The compilation cache folder: ``DIFFMUSCLE_CACHE_DIR`` if set (not
    empty), else the platform's user cache folder + ``diffmuscle/jax``:
    ``$XDG_CACHE_HOME`` (absolute) or ``~/.cache`` on Linux and other POSIX
    systems, ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%`` on Windows."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    own = environ.get(CACHE_ENV, "")
    if own:
        return Path(own).expanduser()
    home = Path(environ.get("HOME") or Path.home())
    if platform == "win32":
        base = Path(environ["LOCALAPPDATA"]) if environ.get("LOCALAPPDATA") else home / "AppData" / "Local"
    elif platform == "darwin":
        base = home / "Library" / "Caches"
    else:
        xdg = environ.get("XDG_CACHE_HOME", "")
        base = Path(xdg) if xdg and os.path.isabs(xdg) else home / ".cache"  # the XDG spec ignores relative paths
    return base / "diffmuscle" / "jax"


def host_tag() -> str:
    """A name for this kind of CPU: the machine type and a hash of the CPU's
    model and feature flags (``/proc/cpuinfo`` on Linux). XLA compiles for
    the host's instruction set and JAX's cache key does not say which, so a
    cache folder shared by different machines (a cluster's home folder) keeps
    one subfolder per kind: each reads only what was compiled for it."""
    import hashlib
    import platform

    text = f"{platform.machine()} {platform.processor()}"
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            first = f.read(1 << 16).split("\n\n", 1)[0]  # the first processor's block
        keep = ("vendor_id", "model name", "cpu family", "model\t", "flags", "Features", "CPU implementer", "CPU part")
        text += "\n" + "\n".join(line for line in first.splitlines() if line.startswith(keep))
    except OSError:
        pass
    return f"{platform.machine() or 'cpu'}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def _usable_cache_dir(environ=None) -> Path | None:
    """`default_cache_dir` / `host_tag`, created if need be; None (and one
    warning on stderr) if it cannot be created or written (tried, as
    ``--out`` is: `outputs.probe_folder`)."""
    from .outputs import probe_folder

    path = default_cache_dir(environ) / host_tag()
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError("not writable")
        why = probe_folder(path)
        if why is not None:
            raise PermissionError(why)
    except (OSError, ValueError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        print(f"diffmuscle: warning: compilation cache off: cannot use {path}: {one_line(reason)}", file=sys.stderr)
        return None
    return path


def _no_cache_env(environ=None) -> bool:
    return (os.environ if environ is None else environ).get(NO_CACHE_ENV, "") not in ("", "0")


def _cache_safe() -> bool:
    """False where the default cache is known to crash: macOS with jaxlib
    before 0.10 (reading a large cached CPU program back overflowed a stack
    in LLVM's object linking)."""
    if sys.platform != "darwin":
        return True
    import jaxlib

    try:
        version = tuple(int(x) for x in jaxlib.__version__.split(".")[:2])
    except ValueError:
        return True
    return version >= (0, 10)


def enable_compilation_cache(environ=None) -> Path | None:
    """Switch on JAX's persistent compilation cache in `default_cache_dir`;
    returns the folder, or None where it stays off. Imports JAX. A cache
    folder already configured in JAX (``JAX_COMPILATION_CACHE_DIR``, or a
    library user's `jax.config`) is kept unless ``DIFFMUSCLE_CACHE_DIR`` is
    set. In a process that has already compiled, JAX has decided for good and
    the setting has no effect (tests calling `main` in-process)."""
    import jax

    environ = os.environ if environ is None else environ
    if _no_cache_env(environ) or not _cache_safe():
        return None
    current = jax.config.jax_compilation_cache_dir
    if current and not environ.get(CACHE_ENV):
        return Path(current)
    path = _usable_cache_dir(environ)
    if path is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_TIME_S)
    return path


def exported_folder(cache: Path | None, environ=None) -> Path | None:
    """Where the program keeps its exported programs (`diffmuscle._exported`):
    ``exported/`` in the compilation cache folder `cache`; None where the
    cache is off, where ``DIFFMUSCLE_NO_EXPORTED`` is set (not 0), or where
    `main` runs inside another program (not through `entry`)."""
    environ = os.environ if environ is None else environ
    if cache is None or not _IN_PROGRAM or environ.get(NO_EXPORTED_ENV, "") not in ("", "0"):
        return None
    return Path(cache) / "exported"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffmuscle",
        description="Identify and control electrically stimulated muscle (Veltink et al., IEEE TBME 1992).",
    )
    parser.add_argument("--version", action="version", version=f"diffmuscle {package_version()}")
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help=f"do not use the persistent compilation cache (default: on, in ${CACHE_ENV} or {_shown_default_cache_dir()})",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"diffmuscle.commands.{_MODULES.get(name, name)}").register(sub)
    return parser


def _shown_default_cache_dir() -> str:
    """`default_cache_dir` as --help shows it (the home folder as ~)."""
    path = str(default_cache_dir({k: v for k, v in os.environ.items() if k != CACHE_ENV}))
    home = str(Path.home())
    return "~" + path[len(home) :] if home not in ("", "/") and path.startswith(home + os.sep) else path


def one_line(text: str, limit: int = _MAX_MESSAGE) -> str:
    """`text` on one line (whitespace runs become one space), cut to `limit`."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _warning_printer(command: str):
    """A `warnings.showwarning` that prints ``diffmuscle CMD: warning: MESSAGE``
    on one line, without Python's file:line and source echo, and each line
    once: Python's filter tells warnings apart by where they are raised, so
    one check run in two places (control's reference range, for the model
    and again for the plant) printed the same line twice."""
    shown: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):
        stream = sys.stderr if file is None else file
        text = f"diffmuscle {command}: warning: {one_line(message)}"
        if text in shown:
            return
        shown.add(text)
        try:
            print(text, file=stream)
        except OSError:  # stderr closed: warnings are not worth failing for
            pass

    return show


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv == ["--version"]:
        # answered before the parser is built: `bench` registers its options
        # from modules that import JAX, which takes seconds
        print(f"diffmuscle {package_version()}")
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    bound = command_bound(args)
    if bound == "compile":
        prefer_fast_compilation()
    elif bound == "run":
        prefer_fast_execution()

    import jax

    if args.no_cache or _no_cache_env():
        jax.config.update("jax_enable_compilation_cache", False)
    else:
        exported = exported_folder(enable_compilation_cache())
        if exported is not None:
            from . import _exported

            _exported.enable(exported)
    jax.config.update("jax_enable_x64", True)
    from .io import InputError

    # catch_warnings restores the previous showwarning when main returns (tests call main in-process)
    with warnings.catch_warnings():
        warnings.showwarning = _warning_printer(args.command)
        try:
            return int(args.run(args) or 0)
        except InputError as e:
            print(f"diffmuscle {args.command}: error: {one_line(e)}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"diffmuscle {args.command}: interrupted", file=sys.stderr)
            return 130
        except CLEAN_ERRORS as e:
            debug = os.environ.get("DIFFMUSCLE_DEBUG", "") == "1"
            if debug:
                traceback.print_exc()
            hint = "" if debug else " (DIFFMUSCLE_DEBUG=1 shows the traceback)"
            print(f"diffmuscle {args.command}: error: {type(e).__name__}: {one_line(e)}{hint}", file=sys.stderr)
            return 2


def entry() -> None:
    """The ``diffmuscle`` program (its console script and ``python -m
    diffmuscle``): `main`, then a quick exit with its status.

    Python's own exit tears the interpreter down object by object, JAX's
    compiled programs and CPU backend among them: 0.3 s of a 2.4 s warm
    ``fit`` (measured 2026-12-24, 2 cores), and as much of every other
    command. Nothing needs it: a command has closed and renamed what it
    writes before `main` returns. So the exit does what matters of Python's
    and skips the rest: it waits for the threads that are not daemons, runs
    the `atexit` handlers (`jax.distributed`'s shutdown, logging's flush,
    `weakref.finalize`), flushes the standard streams and leaves by
    `os._exit`. An exception that is a bug keeps Python's own exit, so its
    traceback prints as usual. `main` itself returns (tests call it in-process)."""
    global _IN_PROGRAM
    _IN_PROGRAM = True
    try:
        status = main()
    except SystemExit as e:  # argparse: --help, a usage error
        status = e.code
    _exit_quickly(status)


def _exit_quickly(status) -> None:
    if status is None:
        status = 0
    elif not isinstance(status, int):  # SystemExit("message"): Python prints it and exits 1
        print(status, file=sys.stderr)
        status = 1
    try:
        for thread in threading.enumerate():
            if thread is not threading.main_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe (`diffmuscle ... | head`): nothing left to tell
                pass
        os._exit(status)


if __name__ == "__main__":
    entry()
