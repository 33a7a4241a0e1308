"""XLA's CPU code generator, chosen by what a command spends its time on.

XLA's newer CPU fusion emitters make faster simulations but compile slowly:
measured here (jax 0.10.2, 2-core CPU, 2026-12-24) the first noisy fit
compiled for 23.3 s with them and 14.3 s without (the same estimates to
twelve digits, warm fits alike), while `bench sim`'s discrete kernel ran at
5.96 ns per trial-step with them and 9.84 ns without. So work that compiles
far more than it runs (a fit, `reproduce`, the test suite) asks for the
older emitters (`prefer_fast_compilation`).

A study runs far more than it compiles. XLA:CPU fuses each value a loop
carries into its own kernel, which recomputes everything it depends on;
multi-output fusion computes a shared value once for its siblings. Measured
here (2026-12-24, `bench study`, 1e6 closed-loop trials, float32, 3
alternated pairs) it ran the continuous plant in 1.73-2.07 s against
2.21-2.42 s (13-22 % less) and the discrete one in 1.01-1.10 s against
1.01-1.13 s (no change), compiling in the same time. So `study` and
`bench study` ask for it (`prefer_fast_execution`); library calls keep
XLA's defaults. On a GPU the option is inert: XLA hands its backend options
to LLVM except those named ``xla_*``, which only the CPU backend reads.

A program that runs for far less time than it compiles (an exact Hessian
at one point, a few likelihood values, a controller's gains: called once or
a few times per fit or command) is compiled by LLVM at its lowest level
(`brief_options`), whatever the command. Measured here (jaxlib 0.10.2,
2026-12-24, `reproduce --quick`): the errors-in-variables Hessian compiled
in 0.7 s against 2.2 s and ran in 93 against 56 ms, once per fit. The
programs that loop (the optimisers, the profiles, the closed loops and
every simulation) keep XLA's level: at the lowest one a fit's Newton path
ran 5x slower.

The process-wide options are XLA debug flags: they are set only on the jaxlib releases
they were measured on (an unknown flag in ``XLA_FLAGS`` aborts the process),
never over a choice already in ``XLA_FLAGS``, and only before JAX has
created its CPU backend (XLA reads its flags once)."""

from __future__ import annotations

import functools
import os

FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
FAST_RUN_FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"
BRIEF_OPTIONS = {"xla_backend_optimization_level": 0}  # one program's compile options: LLVM's lowest level
_MEASURED_ON = ((0, 10),)  # jaxlib (major, minor) releases that know the flags


@functools.cache  # package metadata: read once, though every brief program asks at import
def _jaxlib_release() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return tuple(int(part) for part in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return ()


def _backend_started() -> bool:
    import sys

    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # another jax: assume the worst
        return True


def _add_flag(flag: str, key: str, environ) -> bool:
    """Add `flag` to ``XLA_FLAGS`` in `environ` unless ``XLA_FLAGS`` already
    names `key` or it is not safe (module docstring); whether `flag` is now
    in ``XLA_FLAGS``."""
    flags = environ.get("XLA_FLAGS", "")
    if key in flags:
        return flag in flags.split()
    if _jaxlib_release() not in _MEASURED_ON or _backend_started():
        return False
    environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


def prefer_fast_compilation(environ=None) -> bool:
    """Add `FAST_COMPILE_FLAG` to ``XLA_FLAGS`` in `environ` (default
    ``os.environ``) where that is safe (see the module docstring); a child
    process started afterwards inherits it. Returns whether ``XLA_FLAGS``
    now asks for the older emitters."""
    return _add_flag(FAST_COMPILE_FLAG, "xla_cpu_use_fusion_emitters", os.environ if environ is None else environ)


def prefer_fast_execution(environ=None) -> bool:
    """Add `FAST_RUN_FLAG` (multi-output fusion) to ``XLA_FLAGS`` in
    `environ` (default ``os.environ``) where that is safe (see the module
    docstring), and never where ``XLA_FLAGS`` already passes backend
    options. Returns whether ``XLA_FLAGS`` now asks for it."""
    return _add_flag(FAST_RUN_FLAG, "xla_backend_extra_options", os.environ if environ is None else environ)


def brief_options() -> dict | None:
    """The compile options of a program that runs far shorter than it
    compiles (module docstring), for ``jax.jit(..., compiler_options=)``:
    a copy of `BRIEF_OPTIONS` on the jaxlib releases they were measured on,
    else None (XLA's defaults; an unknown option fails the compilation).
    Reads package metadata only: it neither imports jax nor starts a backend."""
    return dict(BRIEF_OPTIONS) if _jaxlib_release() in _MEASURED_ON else None
