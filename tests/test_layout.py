"""The package's layering: the numerics (model, plants, identification,
control, variants) import neither the I/O module nor the applications, and
every module imports on its own (no cycle hidden by import order)."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import diffmuscle

NUMERICS = ("diffmuscle.identify.fit", "diffmuscle.control", "diffmuscle.simulate", "diffmuscle.variants", "diffmuscle.plant")
EDGES = ("diffmuscle.io", "diffmuscle.outputs", "diffmuscle.plots", "diffmuscle.study", "diffmuscle.reproduce", "diffmuscle.cli")


def _run(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout


def test_numerics_do_not_import_io_or_the_applications():
    code = f"import sys, json\nfor m in {NUMERICS!r}: __import__(m)\n"
    code += "print(json.dumps(sorted(m for m in sys.modules if m.startswith('diffmuscle'))))"
    loaded = json.loads(_run(code))
    assert not [m for m in loaded if m.startswith(EDGES)], loaded


def test_every_module_imports_first():
    """Each module imported first in a fresh interpreter: a cycle that only
    import order hid would fail here."""
    names = [m.name for m in pkgutil.walk_packages(diffmuscle.__path__, "diffmuscle.") if not m.name.endswith("__main__")]
    code = (
        "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\n"
        "    [sys.modules.pop(k) for k in list(sys.modules) if k.startswith('diffmuscle')]\nprint('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
