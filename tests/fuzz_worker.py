"""A worker process for `test_fuzz.py`: runs many command lines through
`diffmuscle.cli.main` in one process, so that JAX is imported (and its
compilations cached) once instead of once per case.

Protocol: one JSON object per line on stdin, ``{"argv": [...], "cwd": DIR}``;
one JSON object per line on the real stdout, ``{"rc", "stdout", "stderr",
"traceback"}``. ``rc`` is main's return value or the SystemExit code (argparse
exits 2 on a bad flag); an exception that escapes `main` is a bug of the
command line (the real command would print a traceback): it comes back in
``traceback`` with ``rc`` 1. Run as a script (``python tests/fuzz_worker.py``)
with ``PYTHONPATH`` naming the repository, so the code under test is this
checkout's.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import traceback


def run_case(argv: list[str], cwd: str) -> dict:
    from diffmuscle.cli import main

    out, err = io.StringIO(), io.StringIO()
    tb = None
    old = os.getcwd()
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as e:
                code = e.code
                rc = code if isinstance(code, int) else (0 if code is None else 1)
            except BaseException:  # what the real command would print as a traceback
                tb = traceback.format_exc()
                rc = 1
    finally:
        os.chdir(old)
    return {"rc": rc, "stdout": out.getvalue(), "stderr": err.getvalue(), "traceback": tb}


def serve() -> None:
    # replies go to a private copy of stdout; fd 1 becomes stderr, so that
    # nothing a library prints at the C level can corrupt a reply
    reply = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    import jax

    jax.config.update("jax_enable_x64", True)
    import diffmuscle.cli  # noqa: F401  (import once, before the first case's clock)

    print(json.dumps({"ready": True}), file=reply, flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        case = json.loads(line)
        print(f"fuzz_worker: {case['cwd']}: {case['argv']}", file=sys.stderr, flush=True)  # for a hang's post-mortem
        result = run_case(case["argv"], case["cwd"])
        print(json.dumps(result), file=reply, flush=True)


if __name__ == "__main__":
    serve()
