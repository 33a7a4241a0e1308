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
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
import warnings

# Subcommand modules, in the order `diffmuscle --help` lists them.
COMMANDS = ["reproduce", "simulate", "synth", "fit", "control", "study", "bench"]

# Library errors that reach the command line as one line and exit 2 (see the
# module docstring); TypeError, KeyError, AttributeError, ... stay tracebacks.
CLEAN_ERRORS = (ValueError, RuntimeError, OSError, ArithmeticError, MemoryError, UnicodeError)
_MAX_MESSAGE = 1000  # characters of an error's one line (XLA messages run to pages)


def package_version() -> str:
    """The installed package's version, from its metadata (no jax import)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diffmuscle")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffmuscle",
        description="Identify and control electrically stimulated muscle (Veltink et al., IEEE TBME 1992).",
    )
    parser.add_argument("--version", action="version", version=f"diffmuscle {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"diffmuscle.commands.{name}").register(sub)
    return parser


def one_line(text: str, limit: int = _MAX_MESSAGE) -> str:
    """`text` on one line (whitespace runs become one space), cut to `limit`."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _warning_printer(command: str):
    """A `warnings.showwarning` that prints ``diffmuscle CMD: warning: MESSAGE``
    on one line, without Python's file:line and source echo."""

    def show(message, category, filename, lineno, file=None, line=None):
        stream = sys.stderr if file is None else file
        try:
            print(f"diffmuscle {command}: warning: {one_line(message)}", file=stream)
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

    import jax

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


if __name__ == "__main__":
    sys.exit(main())
