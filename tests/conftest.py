"""Test configuration: float64 everywhere and rank promotion as an error, so a
shape mistake fails loudly instead of broadcasting. The `diffmuscle` command's
compilation cache goes to one temporary folder per test run, never the
user's cache folder (`_session_compilation_cache`); with pytest-xdist
(``-n 2``) the workers share it, and each test module (each notebook) runs
on one worker, so its module-scoped fixtures are built once. XLA's CPU
backend compiles with its older fusion emitters here
(`diffmuscle._xla_flags`): the suite is mostly compilation."""

import os

import jax

from diffmuscle._xla_flags import prefer_fast_compilation

# before any computation: the suite compiles far more than it runs (about half its time is
# XLA compilation), and the older CPU emitters compile it in some 60 % of the time; the
# notebooks' kernels and the commands the tests start inherit the setting
prefer_fast_compilation()
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import matplotlib  # noqa: E402

matplotlib.use("Agg")


import pytest  # noqa: E402
from helpers import make_params  # noqa: E402

from diffmuscle.protocols import identification_experiment  # noqa: E402

# every program is shared through the session cache (as in the command's own): the workers,
# the notebooks' kernels and subprocesses compile many of the same small ones
_CACHE_MIN_COMPILE_S = 0.0


# modules whose tests fit noisy experiments of one shape (Methods B's 34 trials): on one worker,
# a later module's fits reuse the first's traced and compiled programs (some 30-60 s of
# compilation each; on two workers at once, neither finds the other's in the session cache)
_SHARED_GROUPS = {"test_identify_family": "noisy_fits", "test_thr_profile": "noisy_fits", "test_readme": "noisy_fits"}


# the notebooks' runs, longest first (measured 2026-12-24: 58, 52, 34, 20 and 12 s): the
# last to start are short, so the two workers finish together
_NOTEBOOK_RUNS = ("03_controllers", "02_identify", "05_design", "04_study", "01_model_tour")


def _run_order(item) -> tuple:
    if item.path.name != "test_notebooks.py":
        return (0, 0)
    name = (item.callspec.params.get("name", "") if hasattr(item, "callspec") else "").removesuffix(".ipynb")
    return (1, _NOTEBOOK_RUNS.index(name) if name in _NOTEBOOK_RUNS else -1)


def pytest_collection_modifyitems(session, config, items):
    """The notebooks last (`_run_order`, the longest first): their kernels
    then read back from the session's compilation cache the programs the
    tests before them compiled (notebook 03 runs the same quick reproduce as
    `test_reproduce`). For pytest-xdist's
    ``--dist loadgroup`` every test is in the group of its module (a module's
    fixtures are built once, on one worker; `_SHARED_GROUPS` joins modules
    that compile the same programs), but each notebook is a group of its
    own, so that two workers can run two notebooks at once."""
    items.sort(key=_run_order)
    for item in items:
        group = _SHARED_GROUPS.get(item.path.stem, item.path.stem)
        params = item.callspec.params if hasattr(item, "callspec") else {}
        if item.path.name == "test_notebooks.py" and "name" in params:
            group = f"{group}[{params['name']}]"
        item.add_marker(pytest.mark.xdist_group(group))


def _run_tmp_dir(tmp_path_factory, name: str):
    """A new folder for this test run: pytest-xdist's workers share it (it
    sits beside their own base folders), a run without xdist has its own."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's root: every worker's base folder lies in it
    path = base / name
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(scope="session", autouse=True)
def _session_compilation_cache(tmp_path_factory):
    """``DIFFMUSCLE_CACHE_DIR`` for the whole session: `diffmuscle` processes
    started by tests (and `main` called in-process) share one temporary cache
    folder, so they neither write into ``~/.cache`` nor read what a user's
    earlier runs left there; JAX's own cache folder for library calls is
    another temporary one. A test may point them elsewhere (monkeypatch)."""
    library_cache = _run_tmp_dir(tmp_path_factory, "jax-library-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DIFFMUSCLE_CACHE_DIR", str(_run_tmp_dir(tmp_path_factory, "jax-compilation-cache")))
        # Library code (this process, the notebooks' kernels, subprocesses) shares one
        # session cache too: a program compiled by one test is read back by the next
        # that builds it (notebooks fit the same experiments as the fit tests).
        mp.setenv("JAX_COMPILATION_CACHE_DIR", str(library_cache))
        mp.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(_CACHE_MIN_COMPILE_S))
        previous = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
        jax.config.update("jax_compilation_cache_dir", str(library_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_S)
        try:
            yield
        finally:
            jax.config.update("jax_compilation_cache_dir", previous[0])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", previous[1])


@pytest.fixture(scope="module")
def truth():
    """The dynamic test parameter set (a module may override it)."""
    return make_params("dynamic")


@pytest.fixture(scope="module")
def exp(truth):
    """The paper's identification experiment synthesised from `truth`, noise-free."""
    return identification_experiment(truth)
