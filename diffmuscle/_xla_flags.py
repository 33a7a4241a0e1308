"""XLA's CPU code generator for compile-bound work.

XLA's newer CPU fusion emitters make faster simulations but compile slowly:
measured here (jax 0.10.2, 2-core CPU, 2026-12-24) the first noisy fit
compiled for 23.3 s with them and 14.3 s without (the same estimates to
twelve digits, warm fits alike), while `bench sim`'s discrete kernel ran at
5.96 ns per trial-step with them and 9.84 ns without. So work that compiles
far more than it runs (a fit, `reproduce`, the test suite) asks for the
older emitters, and the simulations and studies keep XLA's default.

The option is an XLA debug flag: it is set only on the jaxlib releases it
was measured on (an unknown flag in ``XLA_FLAGS`` aborts the process), never
over a choice already in ``XLA_FLAGS``, and only before JAX has created its
CPU backend (XLA reads its flags once)."""

from __future__ import annotations

import os

FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
_MEASURED_ON = ((0, 10),)  # jaxlib (major, minor) releases that know the flag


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


def prefer_fast_compilation(environ=None) -> bool:
    """Add `FAST_COMPILE_FLAG` to ``XLA_FLAGS`` in `environ` (default
    ``os.environ``) where that is safe (see the module docstring); a child
    process started afterwards inherits it. Returns whether ``XLA_FLAGS``
    now asks for the older emitters."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return FAST_COMPILE_FLAG in flags.split()
    if _jaxlib_release() not in _MEASURED_ON or _backend_started():
        return False
    environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()
    return True
