"""The notebooks in notebooks/ run top to bottom (a broken example fails the
suite), and are stored as examples should be: nbformat v4, without outputs.

Each notebook is executed by nbclient in a fresh python3 kernel whose working
directory is notebooks/ (files they need come from the package, as in an installed copy); any error in any cell fails
the test. Each notebook is sized to run in about half a minute on a 2-core CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
NAMES = ["01_model_tour.ipynb", "02_identify.ipynb", "03_controllers.ipynb", "04_study.ipynb", "05_design.ipynb"]
CELL_TIMEOUT_S = 600  # a safety net against a hung kernel, not a performance goal


def test_every_notebook_is_tested():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_stored_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.nbformat == 4
    assert nb.metadata["kernelspec"]["name"] == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code)
    # x64 is enabled in the first code cell, before any parameter is built
    assert 'jax.config.update("jax_enable_x64", True)' in code[0].source
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# ")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, monkeypatch):
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    # the kernel imports this checkout's diffmuscle, whatever is installed
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(
        nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", allow_errors=False, resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    try:
        client.execute()
    except CellExecutionError as e:  # the message holds the cell's source and traceback
        pytest.fail(f"{name}: {e}", pytrace=False)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    # every code cell ran
    assert all(c.execution_count is not None for c in nb.cells if c.cell_type == "code")
