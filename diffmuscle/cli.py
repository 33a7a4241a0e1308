"""The `diffmuscle` command. Each subcommand lives in `diffmuscle/commands/`
as a module with ``register(subparsers)``; numerics stay in the library.

x64 is switched on here (identification needs float64); a command that may
run in float32 (`study --float32`) switches it off again itself.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommand modules, in the order `diffmuscle --help` lists them.
COMMANDS = ["reproduce", "simulate", "synth", "fit", "control", "study", "bench"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffmuscle",
        description="Identify and control electrically stimulated muscle (Veltink et al., IEEE TBME 1992).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"diffmuscle.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from .io import InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"diffmuscle {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffmuscle {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
