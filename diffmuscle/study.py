"""Batched robustness studies: a study config -> a factor table -> vmapped,
sharded, checkpointed closed-loop batches -> one row of results per trial.

The pipeline, in order (everything before `run_study` touches no JAX arrays
of the run and fails early with an `InputError` naming the key):

1. `read_config(path)` / `parse_config(d)`: validate the JSON config
   (schema below) into a [`StudyConfig`][]; unknown keys, empty ranges and
   perturbations that make a plant parameter invalid are errors.
2. `build_table(config)`: the factor table, one row per trial (a dict of
   NumPy columns) and its groups (rows sharing the static structure:
   controller, reference, plant kind, n_sub). Random factors are drawn here,
   from ``numpy.random.default_rng([seed, crc32(name)])``: a trial's value
   depends on its (seed, draw) only, so every controller and every grid
   cell sees the same plants (common random numbers, paired comparisons).
3. `run_study(config, table, out_dir, ...)`: per group, the controllers are
   built once per model (vmapped over the group's unique model loads), the
   rows are run in chunks of a memory-bounded size with one
   ``eqx.filter_vmap``-ed closed loop under ``eqx.filter_jit``, the batch
   axis sharded over every JAX device (``jax.sharding.Mesh`` /
   ``NamedSharding``); after every chunk its results are written atomically
   to ``out_dir/chunks/``. A rerun resumes from the finished chunks; a
   changed config (its hash) is refused unless ``restart=True``.
4. `summarise(columns)`: per controller n, n_diverged, mean, sd, median of
   rms_deg. A trial whose closed loop diverges (a non-finite rms) has
   ``status`` ``diverged`` (else ``ok``) and an empty rms cell in the CSV.

One run at a time per output folder (`study_lock`); a chunk is named by its
row range and stamped with the config hash, and one that is truncated,
corrupt or of another config is named in a warning and run again.

Config schema (JSON object; every key optional unless marked)::

    {"model": "cat_soleus_default" | "path/to/params.json",
     "float32": false,
     "seeds": [0],                      # grid of seeds (ints)
     "draws": 1,                        # random draws per seed
     "loads": {"C_deg_per_Nm": F, "zeta": F, "f_n_hz": F, "phi_nom_deg": F},
     "errors": {"a": E, "tau_s": E, "thr_deg_per_s": E, "h1": E,
                "h2_s_per_deg": E, "h3_s_per_deg": E, "M_p0_Nm": E,
                "C_p_deg_per_Nm": E, "f_angle_scale": E,
                "recruitment_shift_us": E, "load_C_deg_per_Nm": E,
                "load_zeta": E, "load_f_n_hz": E, "load_phi_nom_deg": E},
     "noise_deg": F,                    # sd of the measured-angle noise
     "structure": {"model_velocity": ["dynamic", "two_line"],
                   "model_transform": ["impulse", "gain_matched"],
                   "plant": ["continuous", "discrete"], "n_sub": [10]},
     "controllers": ["compensator", "pid", "combined",
                     {"name": "A", "kind": "compensator",
                      "model_velocity": "two_line", "K": null,
                      "overshoot": null}],
     "references": ["paper", {"kind": "step", "step_deg": 5, "k0": 10, "N": 100},
                    {"kind": "csv", "file": "ref.csv", "name": "mine"}]}

A factor F is a number (constant), a list (grid), or one of
``{"values": [..]}``, ``{"linspace": [lo, hi, n]}``, ``{"logspace": [lo,
hi, n]}`` (grids, crossed with every other grid), ``{"uniform": [lo, hi]}``,
``{"log_uniform": [lo, hi]}``, ``{"normal": [mean, sd]}`` (random, drawn
per (seed, draw)). An error E is a factor, optionally with ``"absolute":
true`` (plant = model + e, in the parameter's unit) instead of the default
relative error (plant = model * (1 + e)). ``f_angle_scale`` (the plant's
f_angle torques times 1 + e) is relative only; ``recruitment_shift_us``
(the plant's recruitment knots shifted by e us) and ``load_phi_nom_deg`` are
absolute only. Errors perturb the *plant* against the *model* (the params
file); ``load_*`` errors perturb the plant's load against the load the
controllers are built for.

Conventions chosen here (documented, so results are comparable):
- The plant's velocity factor has the params file's kind; ``model_velocity``
  is the kind the controllers' model uses (``two_line`` from a dynamic file
  uses its h1, h2, h3).
- The reference starts at the *model's* rest angle on the trial's load (what
  the experimenter's model predicts), computed by the plant kind in use; the
  plant starts at its own rest angle.
- The plant's load is discretised by the impulse-invariant transform when
  the plant is discrete; ``model_transform`` applies to the controllers'
  model only.
- Noise: ``noise_deg`` is the sd of white Gaussian noise added to the angle
  the controller sees, drawn from ``jax.random.fold_in(key(seed), draw)``,
  so it is shared across controllers too.
- float32 (``"float32": true`` or ``--float32``) is allowed for studies and
  the benchmark; the tests run in float64.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import math
import os
import re
import shutil
import socket
import sys
import time
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .io import (
    MAX_ABS_ANGLE_DEG,
    MAX_N_SUB,
    InputError,
    _short,
    atomic_file,
    dumps_json,
    params_from_dict,
    read_json,
    read_reference_csv,
    shipped_params_path,
)
from .outputs import FIGURE_FORMATS

__all__ = [
    "StudyConfig",
    "Factor",
    "ControllerSpec",
    "ReferenceSpec",
    "Group",
    "Table",
    "read_config",
    "parse_config",
    "build_table",
    "perturb_plant",
    "plan_chunks",
    "chunk_rows_for_memory",
    "use_cpu_devices",
    "run_study",
    "study_lock",
    "StudyBusyError",
    "StudyResult",
    "chunk_name",
    "summarise",
    "csv_cells",
    "format_summary",
    "ERROR_KEYS",
    "LOAD_KEYS",
]

FORMAT_VERSION = 1
LOAD_KEYS = ("C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg")
_LOAD_DEFAULTS = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 1.0, "phi_nom_deg": 85.0}
CONTROLLER_KINDS = ("compensator", "pid", "combined")
VELOCITY_KINDS = ("dynamic", "two_line")
TRANSFORMS = ("impulse", "gain_matched")
PLANT_KINDS = ("continuous", "discrete")

# error key -> (mode: "both" | "relative" | "absolute", unit for labels)
ERROR_KEYS: dict[str, tuple[str, str]] = {
    "a": ("both", "-"),
    "tau_s": ("both", "s"),
    "thr_deg_per_s": ("both", "deg/s"),
    "h1": ("both", "-"),
    "h2_s_per_deg": ("both", "s/deg"),
    "h3_s_per_deg": ("both", "s/deg"),
    "M_p0_Nm": ("both", "N*m"),
    "C_p_deg_per_Nm": ("both", "deg/(N*m)"),
    "f_angle_scale": ("relative", "-"),
    "recruitment_shift_us": ("absolute", "us"),
    "load_C_deg_per_Nm": ("both", "deg/(N*m)"),
    "load_zeta": ("both", "-"),
    "load_f_n_hz": ("both", "Hz"),
    "load_phi_nom_deg": ("absolute", "deg"),
}
# Bounds of a config's sizes, checked by `parse_config` before anything is
# allocated (a study of 1e30 draws or seeds of 400 digits must be refused,
# naming the key, not fail in NumPy with an OverflowError).
MAX_SEED = 2**32 - 1  # a row's noise key takes its seed as a uint32
MAX_DRAWS = 10**6
MAX_GRID_VALUES = 10**5  # values of one factor's grid (a list, linspace or logspace)
MAX_REFERENCE_SAMPLES = 10**6  # N of a paper or step reference (a day at T_sp = 0.1 s)
MAX_TRIALS = 10**7  # rows of the factor table
_TOP_KEYS = {"model", "float32", "seeds", "draws", "loads", "errors", "noise_deg", "structure", "controllers", "references"}
_STRUCT_KEYS = {"model_velocity", "model_transform", "plant", "n_sub"}


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class Factor:
    """One varied quantity. `grid` holds the values crossed with the other
    grids; otherwise `dist` (``uniform``, ``log_uniform``, ``normal``) and its
    two `args` give a random factor drawn per (seed, draw)."""

    name: str
    grid: tuple[float, ...] | None = None
    dist: str | None = None
    args: tuple[float, float] | None = None
    absolute: bool = False

    @property
    def is_random(self) -> bool:
        return self.dist is not None

    def bounds(self) -> tuple[float, float]:
        """Smallest and largest possible value (normal: +-inf)."""
        if self.grid is not None:
            return min(self.grid), max(self.grid)
        if self.dist == "normal":
            return (-math.inf, math.inf) if self.args[1] > 0 else (self.args[0], self.args[0])
        return self.args

    def draw(self, seed: int, n: int) -> np.ndarray:
        """``n`` draws for one seed, independent of every other factor."""
        rng = np.random.default_rng([int(seed), zlib.crc32(self.name.encode())])
        lo, hi = self.args
        if self.dist == "uniform":
            return rng.uniform(lo, hi, n)
        if self.dist == "log_uniform":
            return np.exp(rng.uniform(math.log(lo), math.log(hi), n))
        return rng.normal(lo, hi, n)


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A controller of the study: `name` (the results' controller column),
    `kind`, an optional fixed `model_velocity`, and `K` / `overshoot` passed
    to ``control.build_controller`` (None: the paper's tuning rule)."""

    name: str
    kind: str
    model_velocity: str | None = None
    K: float | None = None
    overshoot: float | None = None


@dataclasses.dataclass(frozen=True)
class ReferenceSpec:
    """A reference: ``paper`` (N samples), ``step`` (step_deg at k0, N) or
    ``csv`` (`values`, absolute angles if `absolute`, else offsets from the
    rest angle)."""

    name: str
    kind: str
    N: int
    step_deg: float = 5.0
    k0: int = 10
    values: tuple[float, ...] | None = None
    absolute: bool = False


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A validated study config; see the module docstring for the schema.

    `model_dict` is the MODEL.md parameter object of the model (the plant's
    nominal values), `hash` identifies the config and every file it reads."""

    source: str
    model_name: str
    model_dict: dict
    float32: bool
    seeds: tuple[int, ...]
    draws: int
    loads: dict[str, Factor]
    errors: dict[str, Factor]
    noise: Factor
    model_velocity: tuple[str, ...]
    model_transform: tuple[str, ...]
    plants: tuple[str, ...]
    n_sub: tuple[int, ...]
    controllers: tuple[ControllerSpec, ...]
    references: tuple[ReferenceSpec, ...]
    hash: str
    input_files: tuple[str, ...] = ()  # the files the config names (model, reference CSVs): no output may replace them

    @property
    def velocity_kind(self) -> str:
        return self.model_dict["f_velocity"]["kind"]


def _err(source: str, key: str, msg: str) -> InputError:
    return InputError(f"{source}: {key}: {msg}")


def _is_num(x) -> bool:
    """A finite JSON number (an integer beyond the float range is not one)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _is_int_in(x, lo: int, hi: int) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi


def _check_keys(source: str, where: str, d: Any, allowed: set[str]) -> dict:
    if not isinstance(d, dict):
        raise _err(source, where, f"must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise _err(source, where, f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
    return d


def _parse_factor(source: str, key: str, spec: Any, allow_absolute: bool = False) -> Factor:
    absolute = False
    if isinstance(spec, dict):
        spec = dict(spec)
        if "absolute" in spec:
            if not allow_absolute:
                raise _err(source, f"{key}.absolute", "only model errors take 'absolute'")
            absolute = spec.pop("absolute")
            if not isinstance(absolute, bool):
                raise _err(source, f"{key}.absolute", f"must be true or false, got {absolute!r}")
    if _is_num(spec):
        return Factor(key, grid=(float(spec),), absolute=absolute)
    if isinstance(spec, list):
        spec = {"values": spec}
    forms = ("values", "linspace", "logspace", "uniform", "log_uniform", "normal")
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in forms:
        raise _err(
            source, key, f"must be a finite number, a list, or an object with one of {', '.join(forms)}; got {_short(spec)}"
        )
    form, args = next(iter(spec.items()))
    name = f"{key}.{form}"
    if not isinstance(args, list) or not all(_is_num(x) for x in args):
        raise _err(source, name, f"must be a list of finite numbers, got {_short(args)}")
    if form == "values":
        if not args:
            raise _err(source, name, "empty list: a factor needs at least one value")
        if len(args) > MAX_GRID_VALUES:
            raise _err(source, name, f"{len(args)} values, more than the {MAX_GRID_VALUES} allowed")
        return Factor(key, grid=tuple(float(x) for x in args), absolute=absolute)
    if form in ("linspace", "logspace"):
        if len(args) != 3 or int(args[2]) != args[2]:
            raise _err(source, name, f"must be [lo, hi, n] with an integer n, got {_short(args)}")
        lo, hi, n = float(args[0]), float(args[1]), int(args[2])
        if n < 1:
            raise _err(source, name, f"empty range: n = {n}")
        if n > MAX_GRID_VALUES:
            raise _err(source, name, f"n = {_short(n)} values, more than the {MAX_GRID_VALUES} allowed")
        if lo > hi:
            raise _err(source, name, f"empty range: lo = {lo} > hi = {hi}")
        if form == "logspace":
            if lo <= 0:
                raise _err(source, name, f"logspace needs lo > 0, got {lo}")
            vals = np.geomspace(lo, hi, n)
        else:
            vals = np.linspace(lo, hi, n)
        return Factor(key, grid=tuple(float(x) for x in vals), absolute=absolute)
    if len(args) != 2:
        raise _err(source, name, f"must be [lo, hi] (uniform) or [mean, sd] (normal), got {args}")
    lo, hi = float(args[0]), float(args[1])
    if form == "normal":
        if hi < 0:
            raise _err(source, name, f"sd must be >= 0, got {hi}")
    elif lo > hi:
        raise _err(source, name, f"empty range: lo = {lo} > hi = {hi}")
    elif form == "log_uniform" and lo <= 0:
        raise _err(source, name, f"log_uniform needs lo > 0, got {lo}")
    return Factor(key, dist=form, args=(lo, hi), absolute=absolute)


def _str_list(source: str, key: str, x: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    xs = [x] if isinstance(x, str) else x
    if not isinstance(xs, list) or not xs:
        raise _err(source, key, f"must be a non-empty list of {', '.join(allowed)}")
    for i, v in enumerate(xs):
        if v not in allowed:
            raise _err(source, f"{key}[{i}]", f"must be one of {', '.join(allowed)}, got {v!r}")
    if len(set(xs)) != len(xs):
        raise _err(source, key, f"duplicate values in {xs}")
    return tuple(xs)


def _parse_controllers(source: str, spec: Any) -> tuple[ControllerSpec, ...]:
    if spec is None:
        spec = list(CONTROLLER_KINDS)
    if not isinstance(spec, list) or not spec:
        raise _err(source, "controllers", "must be a non-empty list")
    out = []
    for i, c in enumerate(spec):
        key = f"controllers[{i}]"
        if isinstance(c, str):
            c = {"kind": c}
        _check_keys(source, key, c, {"name", "kind", "model_velocity", "K", "overshoot"})
        if c.get("kind") not in CONTROLLER_KINDS:
            raise _err(source, f"{key}.kind", f"must be one of {', '.join(CONTROLLER_KINDS)}, got {c.get('kind')!r}")
        mv = c.get("model_velocity")
        if mv is not None and mv not in VELOCITY_KINDS:
            raise _err(source, f"{key}.model_velocity", f"must be one of {', '.join(VELOCITY_KINDS)}, got {mv!r}")
        for k in ("K", "overshoot"):
            if c.get(k) is not None and not (_is_num(c[k]) and c[k] > 0):
                raise _err(source, f"{key}.{k}", f"must be a finite positive number, got {_short(c[k])}")
        if c["kind"] == "compensator" and (c.get("K") is not None or c.get("overshoot") is not None):
            raise _err(source, key, "a compensator takes no K or overshoot")
        name = c.get("name", c["kind"] if mv is None else f"{c['kind']}_{mv}")
        if not isinstance(name, str) or not name or any(ch in name for ch in ',\n"'):
            raise _err(source, f"{key}.name", f"must be a non-empty string without commas or quotes, got {name!r}")
        out.append(ControllerSpec(name, c["kind"], mv, c.get("K"), c.get("overshoot")))
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _err(source, "controllers", f"duplicate controller name(s) {', '.join(dup)}; give each a distinct 'name'")
    return tuple(out)


def _read_reference_csv(source: str, key: str, path: Path, T_sp: float) -> tuple[tuple[float, ...], bool]:
    if not path.exists():
        raise _err(source, key, f"reference file {path} not found")
    values, column = read_reference_csv(path, T_sp, ("angle_deg", "offset_deg"))
    return tuple(float(v) for v in values), column == "angle_deg"


def _parse_references(source: str, spec: Any, base: Path, T_sp: float) -> tuple[ReferenceSpec, ...]:
    if spec is None:
        spec = ["paper"]
    if not isinstance(spec, list) or not spec:
        raise _err(source, "references", "must be a non-empty list")
    out = []
    for i, r in enumerate(spec):
        key = f"references[{i}]"
        if isinstance(r, str):
            r = {"kind": r}
        if not isinstance(r, dict) or r.get("kind") not in ("paper", "step", "csv"):
            raise _err(source, f"{key}.kind", f"must be paper, step or csv, got {r!r}")
        kind = r["kind"]
        if kind == "paper":
            _check_keys(source, key, r, {"kind", "name", "N"})
            N = r.get("N", 150)
            if not _is_int_in(N, 3, MAX_REFERENCE_SAMPLES):
                raise _err(source, f"{key}.N", f"must be an integer from 3 to {MAX_REFERENCE_SAMPLES}, got {_short(N)}")
            out.append(ReferenceSpec(r.get("name", "paper"), "paper", N))
        elif kind == "step":
            _check_keys(source, key, r, {"kind", "name", "N", "step_deg", "k0"})
            N, k0, step = r.get("N", 100), r.get("k0", 10), r.get("step_deg", 5.0)
            if not _is_int_in(N, 3, MAX_REFERENCE_SAMPLES):
                raise _err(source, f"{key}.N", f"must be an integer from 3 to {MAX_REFERENCE_SAMPLES}, got {_short(N)}")
            if not _is_int_in(k0, 0, N - 1):
                raise _err(source, f"{key}.k0", f"must be an integer in [0, N), got {_short(k0)}")
            if not (_is_num(step) and abs(step) <= MAX_ABS_ANGLE_DEG):
                raise _err(source, f"{key}.step_deg", f"must be a number within +-{MAX_ABS_ANGLE_DEG:g} deg, got {_short(step)}")
            out.append(ReferenceSpec(r.get("name", f"step{step:g}"), "step", N, float(step), k0))
        else:
            _check_keys(source, key, r, {"kind", "name", "file"})
            if not isinstance(r.get("file"), str):
                raise _err(source, f"{key}.file", "must be a file name (a CSV with t_s and angle_deg or offset_deg)")
            vals, absolute = _read_reference_csv(source, key, base / r["file"], T_sp)
            out.append(ReferenceSpec(r.get("name", Path(r["file"]).stem), "csv", len(vals), values=vals, absolute=absolute))
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        raise _err(source, "references", f"duplicate reference names {names}; give each a distinct 'name'")
    for r in out:
        if not isinstance(r.name, str) or not r.name or "," in r.name:
            raise _err(source, "references", f"bad reference name {r.name!r}")
    return tuple(out)


def _model_value(model: dict, key: str) -> float | None:
    fv, ps = model["f_velocity"], model["passive"]
    return {
        "a": model["a"],
        "tau_s": fv.get("tau_s"),
        "thr_deg_per_s": fv.get("thr_deg_per_s"),
        "h1": fv.get("h1"),
        "h2_s_per_deg": fv.get("h2_s_per_deg"),
        "h3_s_per_deg": fv.get("h3_s_per_deg"),
        "M_p0_Nm": ps["M_p0_Nm"],
        "C_p_deg_per_Nm": ps["C_p_deg_per_Nm"],
    }.get(key)


def _plant_value_check(source: str, key: str, factor: Factor, model: dict, loads: dict[str, Factor]) -> None:
    """Refuse an error whose range makes the plant's parameter invalid, by
    interval arithmetic on the factor's bounds (random draws are checked
    again, value by value, in `build_table`)."""
    mode, _ = ERROR_KEYS[key]
    name = f"errors.{key}"
    if mode == "relative" and factor.absolute:
        raise _err(source, name, "is a relative error only; remove 'absolute'")
    absolute = factor.absolute or mode == "absolute"
    kind = model["f_velocity"]["kind"]
    if key in ("tau_s", "thr_deg_per_s") and kind != "dynamic":
        raise _err(source, name, f"the plant's velocity factor is {kind}, which has no {key}")
    if key == "h3_s_per_deg" and kind != "two_line":
        raise _err(source, name, f"the plant's {kind} velocity factor does not use h3 (only a two_line plant does)")
    if key in ("h1", "h2_s_per_deg") and kind == "piecewise":
        raise _err(source, name, "the plant's piecewise velocity factor has no h1, h2")
    lo_e, hi_e = factor.bounds()
    if key.startswith("load_"):
        lk = key[len("load_") :]
        if absolute:
            return
        lo_n, _ = loads[lk].bounds()
        if lk != "phi_nom_deg" and 1.0 + lo_e <= 0:
            raise _err(source, name, f"a relative error down to {lo_e} makes the plant's {lk} <= 0")
        return
    if key == "f_angle_scale":
        if 1.0 + lo_e <= 0:
            raise _err(source, name, f"a relative error down to {lo_e} makes the plant's f_angle <= 0 (no active torque)")
        return
    if key == "recruitment_shift_us":
        pw0 = model["recruitment"]["pulse_width_us"][0]
        if pw0 + lo_e < 0:
            raise _err(source, name, f"a shift down to {lo_e} us moves the plant's threshold {pw0} us below 0 us")
        return
    m = _model_value(model, key)
    if m is None:
        raise _err(source, name, f"the model has no {key}")
    if not absolute and m == 0:
        raise _err(source, name, f'the model\'s {key} is 0, so a relative error changes nothing; use "absolute": true')
    if absolute:
        lo, hi = m + lo_e, m + hi_e
    else:
        c = [m * (1.0 + lo_e), m * (1.0 + hi_e)]
        lo, hi = min(c), max(c)
    what = "an absolute error" if absolute else "a relative error"
    bad = None
    if key == "a" and not (lo > 0 and hi < 1):
        bad = "a outside (0, 1)"
    elif key == "h1" and not (lo > 0 and hi < 1):
        bad = "h1 outside (0, 1)"
    elif key in ("tau_s", "C_p_deg_per_Nm") and not lo > 0:
        bad = f"{key} <= 0"
    elif key == "thr_deg_per_s" and not lo >= 0:
        bad = "thr_deg_per_s < 0"
    if bad:
        raise _err(
            source,
            name,
            f"{what} in [{lo_e}, {hi_e}] of the model's {key} = {m} makes the plant's {bad} (range {lo:.6g} .. {hi:.6g})",
        )


def _resolve_model(source: str, spec: Any, base: Path) -> tuple[str, Path]:
    if spec is None:
        spec = "cat_soleus_default"
    if not isinstance(spec, str) or not spec:
        raise _err(source, "model", f"must be a shipped parameter set name or a parameter file, got {spec!r}")
    p = Path(spec)
    if p.suffix == ".json" or os.sep in spec:
        p = p if p.is_absolute() else base / p
        if not p.exists():
            raise _err(source, "model", f"parameter file {p} not found")
        return spec, p
    try:
        return spec, shipped_params_path(spec)
    except InputError as e:
        raise _err(source, "model", str(e)) from None


def parse_config(d: Any, source: str = "<config>", base_dir: str | os.PathLike = ".") -> StudyConfig:
    """Validate a study config object (see the module docstring).

    **Arguments:** `d` the decoded JSON, `source` its name for messages,
    `base_dir` the folder relative file names are read from.

    **Returns:** a [`StudyConfig`][]. Raises `InputError` naming the key.
    """
    base = Path(base_dir)
    _check_keys(source, "config", d, _TOP_KEYS)
    model_name, model_path = _resolve_model(source, d.get("model"), base)
    model_dict = read_json(model_path, "a parameter JSON file")
    params_from_dict(model_dict, str(model_path))  # validates; raises InputError
    model_dict = {k: v for k, v in model_dict.items() if k != "fit"}
    T_sp = float(model_dict["T_sp_s"])

    f32 = d.get("float32", False)
    if not isinstance(f32, bool):
        raise _err(source, "float32", f"must be true or false, got {f32!r}")
    seeds = d.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if not isinstance(seeds, list) or not seeds or not all(_is_int_in(s, 0, MAX_SEED) for s in seeds):
        raise _err(source, "seeds", f"must be a non-empty list of integers from 0 to {MAX_SEED}, got {_short(seeds)}")
    if len(seeds) > MAX_GRID_VALUES:
        raise _err(source, "seeds", f"{len(seeds)} seeds, more than the {MAX_GRID_VALUES} allowed")
    if len(set(seeds)) != len(seeds):
        raise _err(source, "seeds", f"duplicate seeds in {_short(seeds)}")
    draws = d.get("draws", 1)
    if not _is_int_in(draws, 1, MAX_DRAWS):
        raise _err(source, "draws", f"must be an integer from 1 to {MAX_DRAWS}, got {_short(draws)}")

    loads_d = _check_keys(source, "loads", d.get("loads", {}), set(LOAD_KEYS))
    loads = {
        k: dataclasses.replace(_parse_factor(source, f"loads.{k}", loads_d.get(k, _LOAD_DEFAULTS[k])), name=k) for k in LOAD_KEYS
    }
    for k in ("C_deg_per_Nm", "zeta", "f_n_hz"):
        lo, _ = loads[k].bounds()
        if not lo > 0:
            raise _err(source, f"loads.{k}", f"must be > 0 (smallest possible value {lo})")

    errors_d = _check_keys(source, "errors", d.get("errors", {}), set(ERROR_KEYS))
    errors = {}
    for k in ERROR_KEYS:
        if k in errors_d:
            f = _parse_factor(source, f"errors.{k}", errors_d[k], allow_absolute=True)
            f = dataclasses.replace(f, name=error_column(k), absolute=f.absolute or ERROR_KEYS[k][0] == "absolute")
            _plant_value_check(source, k, f, model_dict, loads)
            errors[k] = f
    noise = _parse_factor(source, "noise_deg", d.get("noise_deg", 0.0))
    if noise.dist == "normal" or noise.bounds()[0] < 0:
        raise _err(source, "noise_deg", "is a standard deviation: must be >= 0 (use values, linspace or uniform)")

    st = _check_keys(source, "structure", d.get("structure", {}), _STRUCT_KEYS)
    kind = model_dict["f_velocity"]["kind"]
    mv = _str_list(source, "structure.model_velocity", st.get("model_velocity", [kind]), VELOCITY_KINDS)
    mt = _str_list(source, "structure.model_transform", st.get("model_transform", ["impulse"]), TRANSFORMS)
    plants = _str_list(source, "structure.plant", st.get("plant", ["continuous"]), PLANT_KINDS)
    n_sub = st.get("n_sub", [10])
    n_sub = [n_sub] if isinstance(n_sub, int) and not isinstance(n_sub, bool) else n_sub
    if not isinstance(n_sub, list) or not n_sub or not all(_is_int_in(n, 1, MAX_N_SUB) for n in n_sub):
        raise _err(source, "structure.n_sub", f"must be a non-empty list of integers from 1 to {MAX_N_SUB}, got {_short(n_sub)}")
    controllers = _parse_controllers(source, d.get("controllers"))
    for c in controllers:
        for v in (c.model_velocity,) if c.model_velocity else mv:
            _check_model_velocity(source, v, model_dict)
    references = _parse_references(source, d.get("references"), base, T_sp)
    _check_size(source, seeds, draws, loads, errors, noise, mv, mt, plants, sorted(set(n_sub)), controllers, references)

    canonical = {
        "format": FORMAT_VERSION,
        "config": d,
        "model": model_dict,
        "references": [dataclasses.asdict(r) for r in references],
    }
    digest = hashlib.sha256(json.dumps(canonical, sort_keys=True).encode()).hexdigest()[:16]
    csv_refs = [r["file"] for r in d.get("references") or [] if isinstance(r, dict) and r.get("kind") == "csv"]
    return StudyConfig(
        source,
        model_name,
        model_dict,
        f32,
        tuple(seeds),
        draws,
        loads,
        errors,
        noise,
        mv,
        mt,
        plants,
        tuple(sorted(set(n_sub))),
        controllers,
        references,
        digest,
        (str(model_path), *(str(base / f) for f in csv_refs)),
    )


def _check_size(source, seeds, draws, loads, errors, noise, mv, mt, plants, n_sub, controllers, references) -> None:
    """Refuse a study of more than `MAX_TRIALS` rows (what `build_table`
    would make), naming the sizes, before anything is allocated."""
    grid = math.prod(len(f.grid) for f in [*loads.values(), *errors.values(), noise] if not f.is_random)
    per_cell = len(mt) * grid * len(seeds) * draws * len(references)
    structures = sum(len(n_sub) if p == "continuous" else 1 for p in plants)
    n = sum(1 if c.model_velocity else len(mv) for c in controllers) * per_cell * structures
    if n > MAX_TRIALS:
        raise _err(
            source,
            "config",
            f"{n} trials, more than the {MAX_TRIALS} allowed ({len(seeds)} seeds x {draws} draws x {grid} grid values x "
            f"{len(controllers)} controllers x {len(references)} references x {structures} plant structures x "
            f"{len(mv)} model velocities x {len(mt)} transforms); make the study smaller or split it",
        )


def _check_model_velocity(source: str, mv: str, model: dict) -> None:
    fv = model["f_velocity"]
    if mv == fv["kind"]:
        return
    if mv == "two_line" and fv["kind"] == "dynamic":
        if "h3_s_per_deg" not in fv:
            raise _err(source, "structure.model_velocity", "a two_line model from a dynamic file needs its h3_s_per_deg")
        if fv["h3_s_per_deg"] <= fv["h2_s_per_deg"]:
            raise _err(source, "structure.model_velocity", "a two_line model needs h3_s_per_deg > h2_s_per_deg")
        return
    raise _err(source, "structure.model_velocity", f"cannot build a {mv} model from a {fv['kind']} parameter file")


def read_config(path: str | os.PathLike) -> StudyConfig:
    """Read and validate a study config JSON file (relative paths in it are
    relative to its folder)."""
    path = Path(path)
    d = read_json(path, "a study config JSON file")
    return parse_config(d, str(path), path.parent)


# --------------------------------------------------------------------------- factor table


@dataclasses.dataclass(frozen=True)
class Group:
    """Rows ``start:stop`` of the table share this static structure (one
    compiled closed loop): controller, reference, plant kind and n_sub."""

    controller: ControllerSpec
    reference: ReferenceSpec
    plant: str
    n_sub: int
    start: int
    stop: int


@dataclasses.dataclass(frozen=True)
class Table:
    """The factor table: `columns` maps a column name to a NumPy array of
    shape `(n_rows,)`; string columns are unicode arrays. `groups` partition
    the rows."""

    columns: dict[str, np.ndarray]
    groups: tuple[Group, ...]

    @property
    def n_rows(self) -> int:
        return self.groups[-1].stop if self.groups else 0


def error_column(key: str) -> str:
    return f"err_{key}"


def build_table(config: StudyConfig) -> Table:
    """Every trial of the study as one row (see `Table`).

    Grid factors are crossed; random factors are drawn per (seed, draw) and
    checked value by value against the plant's validity limits.
    """
    grid_factors = [config.loads[k] for k in LOAD_KEYS]
    grid_factors += list(config.errors.values())
    grid_factors.append(config.noise)
    random_vals: dict[str, dict[int, np.ndarray]] = {}
    for f in grid_factors:
        if f.is_random:
            random_vals[f.name] = {s: f.draw(s, config.draws) for s in config.seeds}
    _check_drawn(config, random_vals)

    groups, parts = [], []
    start = 0
    for ctrl in config.controllers:
        mvs = (ctrl.model_velocity,) if ctrl.model_velocity else config.model_velocity
        for ref in config.references:
            for plant in config.plants:
                for n_sub in config.n_sub if plant == "continuous" else (0,):
                    # the grid of this group: model velocity, transform, grid factors, seeds, draws
                    axes = [("model_velocity", np.array(mvs)), ("model_transform", np.array(config.model_transform))]
                    axes += [(f.name, np.array(f.grid)) for f in grid_factors if not f.is_random]
                    axes += [("seed", np.array(config.seeds)), ("draw", np.arange(config.draws))]
                    shape = tuple(len(v) for _, v in axes)
                    idx = np.indices(shape).reshape(len(shape), -1)
                    n = idx.shape[1]
                    cols = {name: vals[i] for (name, vals), i in zip(axes, idx, strict=False)}
                    for f in grid_factors:
                        if f.is_random:
                            vals = np.empty(n)
                            for s in config.seeds:
                                m = cols["seed"] == s
                                vals[m] = random_vals[f.name][s][cols["draw"][m]]
                            cols[f.name] = vals
                    cols["controller"] = np.full(n, ctrl.name)
                    cols["controller_kind"] = np.full(n, ctrl.kind)
                    cols["reference"] = np.full(n, ref.name)
                    cols["plant"] = np.full(n, plant)
                    cols["n_sub"] = np.full(n, n_sub)
                    parts.append(cols)
                    groups.append(Group(ctrl, ref, plant, n_sub, start, start + n))
                    start += n
    names = list(parts[0])
    columns = {k: np.concatenate([p[k] for p in parts]) for k in names}
    columns["row"] = np.arange(start)
    for k in ("seed", "draw", "n_sub"):
        columns[k] = columns[k].astype(np.int64)
    for k in ("model_velocity", "model_transform", "controller", "controller_kind", "reference", "plant"):
        columns[k] = columns[k].astype(str)
    return Table(columns, tuple(groups))


def _check_drawn(config: StudyConfig, random_vals: dict[str, dict[int, np.ndarray]]) -> None:
    """Random draws can leave the valid range (a normal error): name the first."""
    for k, f in config.errors.items():
        if not f.is_random:
            continue
        for vals in random_vals[error_column(k)].values():
            for v in (vals.min(), vals.max()):
                _plant_value_check(
                    config.source,
                    k,
                    dataclasses.replace(f, grid=(float(v),), dist=None, args=None),
                    config.model_dict,
                    config.loads,
                )
    for k, f in config.loads.items():
        if f.is_random and k != "phi_nom_deg":
            for s, vals in random_vals[k].items():
                if vals.min() <= 0:
                    raise _err(config.source, f"loads.{k}", f"seed {s} draws {vals.min():.6g} <= 0; narrow the distribution")


# --------------------------------------------------------------------------- plant perturbation (pure, jax)


def perturb_plant(params, errors: dict[str, Any], absolute: dict[str, bool]):
    """The plant's parameters: `params` (a `MuscleParams`, the model) with the
    model errors applied. `errors` maps an `ERROR_KEYS` name (not ``load_*``)
    to a scalar array; `absolute` (static) says which are absolute offsets.
    Works under vmap (one scalar per trial)."""
    import equinox as eqx
    import jax.numpy as jnp

    def new(old, key):
        e = errors[key]
        return old + e if absolute.get(key, False) else old * (1.0 + e)

    p = params
    for key in errors:
        if key == "a":
            p = eqx.tree_at(lambda q: q.a, p, new(p.a, key))
        elif key in ("tau_s", "thr_deg_per_s", "h1", "h2_s_per_deg", "h3_s_per_deg"):
            p = eqx.tree_at(lambda q, key=key: getattr(q.f_velocity, key), p, new(getattr(p.f_velocity, key), key))
        elif key in ("M_p0_Nm", "C_p_deg_per_Nm"):
            p = eqx.tree_at(lambda q, key=key: getattr(q.passive, key), p, new(getattr(p.passive, key), key))
        elif key == "f_angle_scale":
            p = eqx.tree_at(lambda q: q.f_angle.torque_Nm, p, p.f_angle.torque_Nm * (1.0 + jnp.asarray(errors[key])))
        elif key == "recruitment_shift_us":
            p = eqx.tree_at(lambda q: q.recruitment.pulse_width_us, p, p.recruitment.pulse_width_us + jnp.asarray(errors[key]))
        else:
            raise KeyError(f"perturb_plant: unknown error {key!r}")
    return p


def perturb_load(C, zeta, f_n, phi_nom, errors: dict[str, Any], absolute: dict[str, bool]):
    """The plant's load (natural parameters) from the model's load and the
    ``load_*`` errors."""
    vals = {"C_deg_per_Nm": C, "zeta": zeta, "f_n_hz": f_n, "phi_nom_deg": phi_nom}
    for key, e in errors.items():
        lk = key[len("load_") :]
        vals[lk] = vals[lk] + e if absolute.get(key, False) else vals[lk] * (1.0 + e)
    return vals["C_deg_per_Nm"], vals["zeta"], vals["f_n_hz"], vals["phi_nom_deg"]


def model_params_for(model, velocity_kind: str):
    """The controllers' model: `model` with its velocity factor as `velocity_kind`
    (``two_line`` from a dynamic factor takes its h1, h2, h3)."""
    from .params import TwoLine

    fv = model.f_velocity
    if velocity_kind == fv.kind:
        return model
    if velocity_kind == "two_line":
        import equinox as eqx

        return eqx.tree_at(lambda q: q.f_velocity, model, TwoLine(fv.h1, fv.h2_s_per_deg, fv.h3_s_per_deg))
    raise ValueError(f"cannot build a {velocity_kind} model from a {fv.kind} factor")


def make_reference(spec: ReferenceSpec, rest_angle_deg, T_sp_s):
    """The reference of `spec` from a rest angle, shape `(spec.N,)` (traceable)."""
    import jax.numpy as jnp

    from .control.reference import paper_reference, step_reference

    if spec.kind == "paper":
        return paper_reference(rest_angle_deg, T_sp_s, spec.N)
    if spec.kind == "step":
        return step_reference(rest_angle_deg, spec.step_deg, spec.k0, spec.N)
    vals = jnp.asarray(np.asarray(spec.values), dtype=jnp.result_type(rest_angle_deg))
    return vals if spec.absolute else rest_angle_deg + vals


# --------------------------------------------------------------------------- chunks and memory


def chunk_rows_for_memory(N: int, n_sub: int, max_memory_mb: float, itemsize: int) -> int:
    """How many trials fit in `max_memory_mb` of working memory.

    The study runs the score-only closed loop (nothing stacked over time),
    so per trial it holds the scanned inputs of shape `(N,)` (feedforward,
    error reference, score reference, noise, gathered reference, sample
    index) and a few dozen carry scalars; we count 16 arrays of N and a
    factor 2 for XLA's temporaries. n_sub adds no memory (the substeps live
    in the carry).
    """
    per_trial = 2 * (16 * N + 64) * itemsize
    # no chunk needs more rows than a table has (and --max-memory-mb 1e308 overflows to inf)
    return max(1, int(min(max_memory_mb * 2**20 / per_trial, MAX_TRIALS)))


def plan_chunks(pending: np.ndarray, chunk_rows: int) -> list[np.ndarray]:
    """Split the pending row indices of one group (sorted, shape ``(n,)``)
    into chunks of at most `chunk_rows` consecutive rows: a run of pending
    rows is cut where a finished row interrupts it, so every chunk is one
    row range and its file name (`chunk_name`) says exactly which rows it
    holds."""
    pending = np.asarray(pending)
    if pending.size == 0:
        return []
    cuts = np.nonzero(np.diff(pending) != 1)[0] + 1
    return [run[i : i + chunk_rows] for run in np.split(pending, cuts) for i in range(0, run.size, chunk_rows)]


# --------------------------------------------------------------------------- running


class _Progress:
    """Progress on stderr, at most one line per `every_s` seconds (and the last)."""

    def __init__(self, total: int, done: int, quiet: bool = False, every_s: float = 1.0):
        self.total, self.done, self.quiet, self.every_s = total, done, quiet, every_s
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.ran = 0

    def update(self, n: int, label: str) -> None:
        self.done += n
        self.ran += n
        now = time.perf_counter()
        if self.quiet or (now - self.last < self.every_s and self.done < self.total):
            return
        self.last = now
        dt = now - self.t0
        rate = self.ran / dt if dt > 0 else float("nan")
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        pct = 100.0 * self.done / max(self.total, 1)
        print(
            f"study: {self.done}/{self.total} trials ({pct:5.1f} %), {rate:,.0f} trials/s, eta {eta:,.0f} s  [{label}]",
            file=sys.stderr,
            flush=True,
        )


def use_cpu_devices(n: int | None = None) -> int:
    """Split the host CPU into `n` JAX devices (default: one per core) so the
    sharded batch axis keeps every core busy (XLA runs one CPU device's
    elementwise loops on one thread). Must run before JAX initialises its
    backends; returns the CPU device count in effect (unchanged if too late)."""
    import jax

    n = n or os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:  # backends already initialised: keep what is there
        pass
    return len(jax.devices("cpu"))


def _mesh():
    import jax
    from jax.sharding import Mesh

    return Mesh(np.asarray(jax.devices()), ("batch",))


def _put(x: np.ndarray, sharding):
    """A global array from a host array every process holds in full
    (single- and multi-host alike)."""
    import jax

    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _gather(x) -> np.ndarray:
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _run_chunk_impl(ctrl_all, refs_all, truth, idx, X, names, seed_draw, plant, absolute, has_noise):
    """The closed loop of one chunk (jitted by `_run_chunk`): gather each
    row's controller and reference, perturb the plant, vmap the score-only
    closed loop. `X` (B, len(names)) holds the float factor columns, in one
    array so a chunk is one host-to-device transfer; `seed_draw` (B, 2)
    uint32 gives each row's noise key ``fold_in(key(seed), draw)``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from .control.closed_loop import closed_loop_score
    from .load import SecondOrderLoad

    ctrl = jax.tree.map(lambda x: x[idx], ctrl_all)
    refs = refs_all[idx]
    plant_errs = [k for k in names if k in ERROR_KEYS and not k.startswith("load_")]
    load_errs = [k for k in names if k.startswith("load_")]

    def one(c, r, x, sd):
        col = dict(zip(names, x, strict=False))
        p = perturb_plant(truth, {k: col[k] for k in plant_errs}, absolute)
        C, z, fn, phi = perturb_load(
            col["C_deg_per_Nm"], col["zeta"], col["f_n_hz"], col["phi_nom_deg"], {k: col[k] for k in load_errs}, absolute
        )
        load = SecondOrderLoad.from_natural(C, z, fn, phi)
        if has_noise:
            key = jax.random.fold_in(jax.random.key(sd[0]), sd[1])
            noise = col["noise_deg"] * jax.random.normal(key, r.shape, r.dtype)
        else:
            noise = jnp.zeros_like(r)
        out = closed_loop_score(c, p, load, r, plant=plant, noise_deg=noise)
        return out.rms_deg, out.n_saturated_low, out.n_saturated_high

    return eqx.filter_vmap(one)(ctrl, refs, X, seed_draw)


def _get_run_chunk():
    import equinox as eqx

    global _RUN_CHUNK
    if _RUN_CHUNK is None:
        _RUN_CHUNK = eqx.filter_jit(_run_chunk_impl)
    return _RUN_CHUNK


_RUN_CHUNK = None


def _build_impl(truth, C, zeta, fn, phi, kind, velocity_kind, transform, ref_spec, plant, K, overshoot):
    """Controllers and references for a batch of model loads (vmapped)."""
    import equinox as eqx

    from .control import build_controller
    from .load import SecondOrderLoad

    model = model_params_for(truth, velocity_kind)

    def one(C, z, f, p):
        load = SecondOrderLoad.from_natural(C, z, f, p, transform)
        rest = plant.rest_angle_deg(model, plant.prepare(model, load))
        ref = make_reference(ref_spec, rest, model.T_sp_s)
        return build_controller(kind, model, load, ref, K=K, overshoot=overshoot), ref

    return eqx.filter_vmap(one)(C, zeta, fn, phi)


_BUILD = None


def build_controllers(truth, group: Group, cols: dict[str, np.ndarray], plant, dtype):
    """Build the group's controllers once per distinct model (model velocity
    kind, model transform, load) and map each row to its controller.

    **Returns:** ``(controllers, references (n_models, N), index (rows,))``.
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    global _BUILD
    if _BUILD is None:
        _BUILD = eqx.filter_jit(_build_impl)
    # one integer code per distinct model: mixed radix over each key column's codes
    # (constant columns, the common case, skip their sort)
    codes = np.zeros(len(cols["model_velocity"]), dtype=np.int64)
    for col in [cols["model_velocity"], cols["model_transform"]] + [cols[k] for k in LOAD_KEYS]:
        if col.size and np.all(col == col[0]):
            continue
        values, inv = np.unique(col, return_inverse=True)
        codes = codes * len(values) + inv.reshape(-1)
    uniq, inverse = np.unique(codes, return_inverse=True)
    inverse = inverse.reshape(-1)
    ctrls, refs, order = [], [], []
    for mv in np.unique(cols["model_velocity"]):
        for mt in np.unique(cols["model_transform"]):
            sel = np.nonzero((cols["model_velocity"] == mv) & (cols["model_transform"] == mt))[0]
            if sel.size == 0:
                continue
            models, first_in_sel = np.unique(inverse[sel], return_index=True)
            first = sel[first_in_sel]
            args = [jnp.asarray(cols[k][first], dtype) for k in LOAD_KEYS]
            c, r = _BUILD(
                truth,
                *args,
                group.controller.kind,
                str(mv),
                str(mt),
                group.reference,
                plant,
                group.controller.K,
                group.controller.overshoot,
            )
            ctrls.append(c)
            refs.append(r)
            order.append(models)
    order = np.concatenate(order)
    ctrl_all = jax.tree.map(lambda *xs: jnp.concatenate(xs), *ctrls) if len(ctrls) > 1 else ctrls[0]
    refs_all = jnp.concatenate(refs) if len(refs) > 1 else refs[0]
    pos = np.empty(uniq.shape[0], dtype=np.int64)
    pos[order] = np.arange(order.size)
    return ctrl_all, refs_all, pos[inverse]


def _get_truth(config: StudyConfig, dtype):
    """The model's `MuscleParams` with every array leaf in `dtype`."""
    import jax
    import jax.numpy as jnp

    truth = params_from_dict(config.model_dict, config.model_name)
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), truth)


def _controller_gain(ctrl) -> Any:
    gains = getattr(ctrl, "gains", None)
    return None if gains is None else gains.K


@dataclasses.dataclass
class StudyResult:
    """What `run_study` returns: the table's columns plus ``status`` (``ok``,
    or ``diverged`` where the closed loop gave a non-finite rms), ``rms_deg``
    (deg; NaN where diverged), ``n_saturated_low``, ``n_saturated_high`` and
    ``K`` (the controller gain; NaN where it does not apply: a compensator),
    and the run's timing (s). `summary` is `write_results`'s summary when
    `run_study` wrote the results (``write=True``), else None."""

    columns: dict[str, np.ndarray]
    n_run: int
    n_resumed: int
    seconds: float
    summary: dict | None = None


# --------------------------------------------------------------------------- checkpoint files
#
# An output folder of a study holds (besides the results of `write_results`):
#   study_state.json      {"config_hash", "n_rows", "format", "chunk_format", "source"}
#   study.lock            while a run is in progress (see `study_lock`)
#   chunks/rows_AAAAAAA-BBBBBBB.npz
#                         rows A..B (inclusive, contiguous, one group) of one
#                         config: arrays chunk_format, config_hash, n_rows,
#                         rows, rms_deg, n_saturated_low, n_saturated_high, K.
# A chunk's name is its row range, so a recomputed chunk can only replace a
# chunk of the same rows; its config hash is inside, so a chunk of another
# config (a folder two runs wrote into) is never taken for this one.

CHUNK_FORMAT = 2
STATE_FILE = "study_state.json"
RESULT_FILES = ("results.npz", "results.csv", "summary.json", "config.json")
# the files `plots.study_figures` can give, in every format `plots.save_figures` writes
PLOT_FILES = tuple(f"{name}.{fmt}" for name in ("rms_vs_errors", "rms_loads") for fmt in FIGURE_FORMATS)
_CHUNK_RE = re.compile(r"rows_(\d{7,})-(\d{7,})\.npz")
_LEGACY_CHUNK_RE = re.compile(r"chunk_\d{6,}\.npz")  # format 1: a serial number, no config hash
_RESULT_KEYS = ("rms_deg", "n_saturated_low", "n_saturated_high", "K")
_MAX_NAMED = 10  # bad chunks named one by one; the rest are counted in one line


def _chunk_dir(out: Path) -> Path:
    return out / "chunks"


def chunk_name(first: int, last: int) -> str:
    """The file name of the chunk of rows ``first..last`` (inclusive)."""
    return f"rows_{first:07d}-{last:07d}.npz"


def _warn(msg: str) -> None:
    """One line on stderr (not `warnings.warn`: no source-line echo)."""
    print(f"study: warning: {msg}", file=sys.stderr, flush=True)


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` as an uncompressed ``.npz`` atomically and
    reproducibly: fixed zip timestamps (np.savez stamps the current time,
    so equal arrays would give different bytes), fsync before the rename."""
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, a in arrays.items():
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    with zf.open(info, "w", force_zip64=True) as f:
                        np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())


def _write_chunk(out: Path, config: StudyConfig, n_rows: int, rows: np.ndarray, values: dict[str, np.ndarray]) -> Path:
    """Write the chunk of the contiguous `rows` with its result `values`
    (each of shape ``(rows.size,)``), stamped with the config hash."""
    path = _chunk_dir(out) / chunk_name(int(rows[0]), int(rows[-1]))
    _write_npz(
        path,
        {
            "chunk_format": np.asarray(CHUNK_FORMAT),
            "config_hash": np.asarray(config.hash),
            "n_rows": np.asarray(n_rows),
            "rows": np.asarray(rows, np.int64),
            "rms_deg": np.asarray(values["rms_deg"], np.float64),
            "n_saturated_low": np.asarray(values["n_saturated_low"], np.int64),
            "n_saturated_high": np.asarray(values["n_saturated_high"], np.int64),
            "K": np.asarray(values["K"], np.float64),
        },
    )
    return path


def _read_chunk(path: Path, config_hash: str, n_rows: int) -> tuple[np.ndarray, dict[str, np.ndarray]] | str:
    """The rows and results of a chunk file, or why it cannot be used (a
    short phrase for the warning)."""
    m = _CHUNK_RE.fullmatch(path.name)
    if m is None:
        return "not a chunk name"
    first, last = int(m.group(1)), int(m.group(2))
    if not first <= last < n_rows:
        return f"rows {first}..{last} are not within this study's {n_rows} rows"
    try:
        # anything np.load or a damaged zip member can raise (BadZipFile,
        # EOFError, ValueError, OSError, zlib.error, ...) means the same
        # here: the file is not a chunk we wrote; name it and recompute
        # (our own file object: np.load leaks the one it opens when the zip is bad)
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            missing = [k for k in ("chunk_format", "config_hash", "n_rows", "rows", *_RESULT_KEYS) if k not in z.files]
            if missing:
                return f"not a chunk of format {CHUNK_FORMAT} (no {', '.join(missing)})"
            if z["chunk_format"].shape != () or int(z["chunk_format"]) != CHUNK_FORMAT:
                return f"chunk format {z['chunk_format']!s}, expected {CHUNK_FORMAT}"
            h = str(z["config_hash"])
            if h != config_hash:
                return f"written by another config (hash {h}, this study {config_hash})"
            if z["n_rows"].shape != () or int(z["n_rows"]) != n_rows:
                return f"written for a study of {int(z['n_rows'])} rows, this one has {n_rows}"
            rows = z["rows"]
            if rows.dtype.kind not in "iu" or not np.array_equal(rows, np.arange(first, last + 1)):
                return f"its rows do not match its name ({first}..{last})"
            values = {k: z[k] for k in _RESULT_KEYS}
    except Exception as e:  # see the comment above
        return f"unreadable ({type(e).__name__}: truncated or corrupt)"
    for k, v in values.items():
        if v.shape != rows.shape or v.dtype.kind not in ("f" if k in ("rms_deg", "K") else "iu"):
            return f"its {k} has shape {v.shape} and dtype {v.dtype}, expected ({rows.size},) numbers"
    return rows, values


def _empty_results(n_rows: int) -> dict[str, np.ndarray]:
    return {
        "done": np.zeros(n_rows, bool),
        "rms_deg": np.full(n_rows, np.nan),
        "n_saturated_low": np.zeros(n_rows, np.int64),
        "n_saturated_high": np.zeros(n_rows, np.int64),
        "K": np.full(n_rows, np.nan),
    }


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _is_own_temp(name: str, finals: tuple[str, ...] | re.Pattern) -> bool:
    """Whether `name` is an `atomic_file`/`atomic_dir` temporary of one of
    our files (``.NAME.XXXXXX.tmp``, or ``.old`` for a replaced folder),
    left by a run killed mid-write; `finals` are our files' names."""
    if not (name.startswith(".") and name.endswith((".tmp", ".old"))):
        return False
    base = name[1:].rsplit(".", 2)[0]
    return bool(finals.fullmatch(base)) if isinstance(finals, re.Pattern) else base in finals


def _discard_study_files(out: Path) -> list[str]:
    """``--restart``: delete what a study wrote to `out` (its chunks, its
    results and figures, their temporaries), and nothing else; a folder
    left empty is removed. Returns the names deleted (relative to `out`)."""
    gone = []
    cdir = _chunk_dir(out)
    if cdir.is_dir():
        for f in cdir.iterdir():
            own = _CHUNK_RE.fullmatch(f.name) or _LEGACY_CHUNK_RE.fullmatch(f.name) or _is_own_temp(f.name, _CHUNK_RE)
            if own and f.is_file() and not f.is_symlink():
                _remove(f)
                gone.append(f"chunks/{f.name}")
        with contextlib.suppress(OSError):
            cdir.rmdir()  # only if empty: a user's file in it stays, and so does the folder
    for name in RESULT_FILES:
        f = out / name
        if f.is_file() and not f.is_symlink():
            _remove(f)
            gone.append(name)
    pdir = out / "plots"
    if pdir.is_dir() and not pdir.is_symlink():
        for name in PLOT_FILES:
            f = pdir / name
            if f.is_file() and not f.is_symlink():
                _remove(f)
                gone.append(f"plots/{name}")
        with contextlib.suppress(OSError):
            pdir.rmdir()
    return gone


def _remove_stale_temps(out: Path) -> None:
    """Temporaries of a run killed mid-write (only ours, by name)."""
    for d, finals in ((_chunk_dir(out), _CHUNK_RE), (out, (*RESULT_FILES, STATE_FILE, "plots"))):
        if not d.is_dir():
            continue
        for f in d.iterdir():
            if _is_own_temp(f.name, finals) and not f.is_symlink():
                if f.is_dir():
                    shutil.rmtree(f, ignore_errors=True)
                else:
                    _remove(f)


def _load_checkpoint(out: Path, config: StudyConfig, n_rows: int, restart: bool, writer: bool = True) -> dict[str, np.ndarray]:
    """Finished rows from an output folder's chunks (none if there is no
    checkpoint, or with `restart`). Refuses (`InputError`) a folder whose
    ``study_state.json`` is of another config unless `restart`. A chunk that
    cannot be used (truncated, corrupt, of another config, of the old
    serial-numbered format) is named in a one-line warning on stderr,
    deleted (if `writer`) and its rows are run again."""
    res = _empty_results(n_rows)
    state_path = out / STATE_FILE
    if not state_path.exists():
        return res
    try:
        state = json.loads(state_path.read_text())
        if not isinstance(state, dict):
            raise ValueError("not an object")
    except (ValueError, UnicodeDecodeError, OSError):
        if restart:
            return res
        raise InputError(f"{state_path}: unreadable checkpoint state; use --restart to start over") from None
    if state.get("config_hash") != config.hash or state.get("n_rows") != n_rows:
        if not restart:
            raise InputError(
                f"{out}: holds a study of a different config (hash {state.get('config_hash')}, this config "
                f"{config.hash}); refusing to resume. Use --restart to discard it and start over, or choose another --out"
            )
        return res
    if restart:
        return res
    cdir = _chunk_dir(out)
    bad: list[str] = []
    files = sorted(cdir.iterdir()) if cdir.is_dir() else []
    for f in files:
        if _LEGACY_CHUNK_RE.fullmatch(f.name):
            got = "an old serial-numbered chunk without a config hash"
        elif _CHUNK_RE.fullmatch(f.name):
            got = _read_chunk(f, config.hash, n_rows) if f.is_file() else "not a file"
        else:
            continue  # not ours: left alone
        if isinstance(got, str):
            bad.append((f, got))
            continue
        rows, values = got
        for k in _RESULT_KEYS:
            res[k][rows] = values[k]
        res["done"][rows] = True
    for i, (f, why) in enumerate(bad):
        if writer and f.is_file() and not f.is_symlink():
            _remove(f)  # ours by its name; its rows get a new chunk if no other chunk holds them
        if i < _MAX_NAMED:
            m = _CHUNK_RE.fullmatch(f.name)
            covered = m is not None and int(m.group(2)) < n_rows and res["done"][int(m.group(1)) : int(m.group(2)) + 1].all()
            _warn(f"{f}: {why}; " + ("deleted (its rows are in other chunks)" if covered else "deleted, its rows run again"))
    if len(bad) > _MAX_NAMED:
        _warn(f"and {len(bad) - _MAX_NAMED} more unusable chunks in {cdir}; deleted, their rows run again")
    return res


# --------------------------------------------------------------------------- one run per folder

LOCK_FILE = "study.lock"
_HELD: dict[str, _FolderLock] = {}  # resolved folder -> the lock this process holds on it


class StudyBusyError(InputError):
    """Another live run holds the folder's lock (the CLI exits 2)."""


def _flock(fd: int) -> bool | None:
    """Try an exclusive, non-blocking ``flock`` on `fd`: True if taken,
    False if another open file holds it, None if the file system (or the
    OS) has no flock, where the pid in the file decides instead."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL, errno.ENOSYS):
            return None
        raise


def _read_holder(fd: int) -> dict:
    """The lock file's ``{"pid", "host"}`` (empty if unreadable: a lock
    being written, or damaged)."""
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode())
        if isinstance(data, dict) and isinstance(data.get("pid"), int):
            return data
    except (ValueError, UnicodeDecodeError, OSError):
        pass
    return {}


def _pid_alive(holder: dict) -> bool:
    """Whether the lock's process may still run (unknown host: assume so)."""
    if not holder:
        return False
    if holder.get("host") != socket.gethostname():
        return True
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


class _FolderLock:
    """The lock of one output folder held by this process (see `study_lock`)."""

    def __init__(self, folder: Path, path: Path, fd: int, made_folder: bool):
        self.folder, self.path, self.fd, self.made_folder = folder, path, fd, made_folder
        self.depth = 1

    def release(self) -> None:
        try:
            if _same_file(self.fd, self.path) and _read_holder(self.fd).get("pid") == os.getpid():
                _remove(self.path)  # while still flock-ed: a waiter then sees a new file, not this one
        finally:
            os.close(self.fd)
        if self.made_folder:
            with contextlib.suppress(OSError):
                self.folder.rmdir()  # nothing was written: leave no empty folder behind


def _busy(folder: Path, path: Path, holder: dict) -> StudyBusyError:
    who = f"pid {holder['pid']} on {holder.get('host', '?')}" if holder else "a process that has not written its pid yet"
    return StudyBusyError(
        f"{folder}: another study is running in this folder ({who}; lock {path}). "
        f"Wait for it to finish or choose another --out; if that process no longer exists, delete {path}"
    )


def _acquire(folder: Path) -> _FolderLock:
    made = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{folder}: cannot create the output folder ({e.strerror})") from None
    path = folder / LOCK_FILE
    me = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
    for _ in range(10):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            created = True
        except FileExistsError:
            try:
                fd = os.open(path, os.O_RDWR)
            except FileNotFoundError:
                continue  # released in between: try to create it again
            created = False
        except OSError as e:
            raise InputError(f"{path}: cannot create the lock file ({e.strerror})") from None
        got = _flock(fd)
        if got is False:
            # held: by a live run, or by one that took over a stale lock (or our
            # fresh file) an instant before us; either way it is not ours
            holder = _read_holder(fd)
            os.close(fd)
            raise _busy(folder, path, holder)
        if not _same_file(fd, path):
            os.close(fd)  # removed (released) between our open and flock: start over
            continue
        if not created:
            holder = _read_holder(fd)
            if got is None and _pid_alive(holder):
                os.close(fd)
                raise _busy(folder, path, holder)
            # flock taken on an existing file: its creator's process has ended
            # (the kernel drops a flock with the process, SIGKILL included)
            what = f"pid {holder['pid']}, no longer running" if holder else "empty or damaged"
            _warn(f"{path}: taking over a stale lock ({what})")
        os.ftruncate(fd, 0)
        os.pwrite(fd, (me + "\n").encode(), 0)
        os.fsync(fd)
        return _FolderLock(folder, path, fd, made and created)
    raise InputError(f"{path}: could not take the lock (it keeps changing); is another study starting here?")


@contextlib.contextmanager
def study_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of a study's output folder for the block.

    Protocol: the lock is the file ``FOLDER/study.lock``, created with
    ``O_CREAT | O_EXCL`` and holding ``{"pid", "host", "started"}`` (JSON);
    the holder also keeps an exclusive ``flock`` on it, which the kernel
    drops when the process ends however it ends. A second run finds the
    file, fails to take the flock and raises `StudyBusyError` (an
    `InputError`: exit 2) naming the folder and the holder's pid. A lock
    whose flock is free is stale (its process died, e.g. SIGKILL): it is
    taken over, with a one-line warning. Where flock is unavailable (some
    network file systems) a lock is stale when its pid no longer exists on
    this host. On leaving the block (normally, on an error or
    KeyboardInterrupt) the file is removed, and so is the folder if this
    lock created it and it is still empty. Re-entrant within a process.

    Yields the folder.
    """
    folder = Path(folder)
    key = str(folder.resolve())
    held = _HELD.get(key)
    if held is not None:
        held.depth += 1
    else:
        held = _HELD[key] = _acquire(folder)
    try:
        yield folder
    finally:
        held.depth -= 1
        if held.depth == 0:
            del _HELD[key]
            held.release()


def run_study(
    config: StudyConfig,
    table: Table,
    out_dir: str | os.PathLike | None = None,
    *,
    chunk_rows: int | None = None,
    max_memory_mb: float = 1024.0,
    restart: bool = False,
    progress: bool = True,
    stop_after_chunks: int | None = None,
    write: bool = False,
    plots: bool = True,
    formats: tuple[str, ...] = ("png",),
) -> StudyResult:
    """Run every row of `table` (see the module docstring).

    **Arguments:**
    - `config`, `table`: from `parse_config` / `build_table`.
    - `out_dir`: checkpoint folder (``chunks/``, ``study_state.json``; see
      "checkpoint files" in the source); None runs without checkpoints.
      The folder is locked (`study_lock`) for the whole run.
    - `chunk_rows`: trials per chunk; default from `max_memory_mb` (MiB).
      Rounded up to a multiple of the device count.
    - `restart`: discard a checkpoint (of this or another config): delete
      the chunks and results a study wrote there, nothing else.
    - `stop_after_chunks`: stop after this many chunks (tests of resume).
    - `write`, `plots`, `formats`: also `write_results` to `out_dir` (with
      figures in `formats` if `plots`) before the folder's lock is released; the summary is then in
      ``result.summary``.

    **Returns:** a [`StudyResult`][].

    x64 must already be set as wanted (``config.float32`` means off).
    """
    import jax

    if out_dir is None:
        return _run_study(config, table, None, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks)
    out = Path(out_dir)
    writer = jax.process_index() == 0
    with study_lock(out) if writer else contextlib.nullcontext():
        result = _run_study(config, table, out, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks)
        if write and writer:
            result.summary = write_results(out, config, result, plots=plots, formats=formats)
    return result


def _run_study(config, table, out, chunk_rows, max_memory_mb, restart, progress, stop_after_chunks) -> StudyResult:
    """`run_study`'s work, with `out` (a Path or None) already locked."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    from .plant import ContinuousPlant, DiscretePlant

    t0 = time.perf_counter()
    dtype = jnp.float32 if config.float32 else jnp.float64
    if not config.float32 and not jax.config.jax_enable_x64:
        raise RuntimeError("run_study: float64 study needs jax_enable_x64 (or set float32 in the config)")
    truth = _get_truth(config, dtype)
    n_rows = table.n_rows
    writer = jax.process_index() == 0
    if out is not None:
        res = _load_checkpoint(out, config, n_rows, restart, writer)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            # every process must read the same finished rows (they run the same
            # chunks, collectively) before process 0 writes anything new
            multihost_utils.sync_global_devices("diffmuscle study: checkpoint read")
        if writer:
            _remove_stale_temps(out)
            if restart and (out / STATE_FILE).exists():
                _discard_study_files(out)
            _chunk_dir(out).mkdir(parents=True, exist_ok=True)
            with atomic_file(out / STATE_FILE) as tmp:
                tmp.write_text(
                    dumps_json(
                        {
                            "config_hash": config.hash,
                            "n_rows": n_rows,
                            "format": FORMAT_VERSION,
                            "chunk_format": CHUNK_FORMAT,
                            "source": config.source,
                        }
                    )
                    + "\n"
                )
    else:
        res = _empty_results(n_rows)
    n_resumed = int(res["done"].sum())
    mesh = _mesh()
    n_dev = mesh.devices.size
    row_sh = NamedSharding(mesh, PartitionSpec("batch"))
    rep_sh = NamedSharding(mesh, PartitionSpec())
    mat_sh = NamedSharding(mesh, PartitionSpec("batch", None))
    absolute = {k: (f.absolute or ERROR_KEYS[k][0] == "absolute") for k, f in config.errors.items()}
    err_names = list(config.errors)
    names = tuple(LOAD_KEYS) + tuple(err_names) + ("noise_deg",)
    has_noise = config.noise.bounds()[1] > 0
    prog = _Progress(n_rows, n_resumed, quiet=not progress)
    run_chunk = _get_run_chunk()
    n_chunks = 0
    itemsize = 4 if config.float32 else 8
    for g in table.groups:
        pending = np.arange(g.start, g.stop)[~res["done"][g.start : g.stop]]
        if pending.size == 0:
            continue
        plant = ContinuousPlant(g.n_sub) if g.plant == "continuous" else DiscretePlant()
        gcols = {k: v[g.start : g.stop] for k, v in table.columns.items()}
        ctrl_all, refs_all, ctrl_of_row = build_controllers(truth, g, gcols, plant, dtype)
        Kvals = _controller_gain(ctrl_all)
        Kvals = None if Kvals is None else np.asarray(Kvals)
        ctrl_all = jax.device_put(ctrl_all, rep_sh)
        refs_all = jax.device_put(refs_all, rep_sh)
        rows_per_chunk = chunk_rows or chunk_rows_for_memory(g.reference.N, g.n_sub, max_memory_mb, itemsize)
        size = min(rows_per_chunk, pending.size)
        size = -(-size // n_dev) * n_dev
        for rows in plan_chunks(pending, size):
            n = rows.size
            padded = np.concatenate([rows, np.full(size - n, rows[-1])])  # one shape per group: no retrace
            local = padded - g.start
            X = np.stack(
                [table.columns[k][padded] for k in LOAD_KEYS]
                + [table.columns[error_column(k)][padded] for k in err_names]
                + [table.columns["noise_deg"][padded]],
                axis=1,
            )
            X = _put(np.asarray(X, dtype), mat_sh)
            sd = np.stack([table.columns["seed"][padded], table.columns["draw"][padded]], axis=1).astype(np.uint32)
            sd = _put(sd, mat_sh)
            idx = _put(ctrl_of_row[local].astype(np.int32), row_sh)
            rms, lo, hi = run_chunk(ctrl_all, refs_all, truth, idx, X, names, sd, plant, absolute, has_noise)
            rms, lo, hi = _gather(rms)[:n], _gather(lo)[:n], _gather(hi)[:n]
            K = Kvals[ctrl_of_row[local[:n]]] if Kvals is not None else np.full(n, np.nan)
            values = {"rms_deg": rms, "n_saturated_low": lo, "n_saturated_high": hi, "K": K}
            for k, v in values.items():
                res[k][rows] = v
            res["done"][rows] = True
            if out is not None and writer:
                _write_chunk(out, config, n_rows, rows, values)
            n_chunks += 1
            prog.update(n, f"{g.controller.name}/{g.reference.name}/{g.plant}{g.n_sub or ''}")
            if stop_after_chunks is not None and n_chunks >= stop_after_chunks:
                raise KeyboardInterrupt(f"stopped after {n_chunks} chunks")
    columns = dict(table.columns)
    finite = np.isfinite(res["rms_deg"])
    columns["status"] = np.where(finite, "ok", "diverged")
    # a diverged trial's rms is missing, not a number: NaN here, an empty cell in the CSV
    columns["rms_deg"] = np.where(finite, res["rms_deg"], np.nan)
    for k in _RESULT_KEYS[1:]:
        columns[k] = res[k]
    return StudyResult(columns, n_rows - n_resumed, n_resumed, time.perf_counter() - t0)


# --------------------------------------------------------------------------- summary and output


def summarise(columns: dict[str, np.ndarray], by: tuple[str, ...] = ("controller",)) -> list[dict]:
    """Per value of the `by` columns: n (trials), n_finite and n_diverged
    (trials whose rms is finite / is not), and the mean, sd (ddof 1),
    median, min and max of ``rms_deg`` (deg) over the finite trials (None
    where there are none). Ordered as first seen."""
    keys = np.stack([columns[b].astype(str) for b in by], axis=1)
    seen = []
    for row in map(tuple, keys):
        if row not in seen:
            seen.append(row)
    out = []
    for key in seen:
        m = np.all(keys == np.array(key), axis=1)
        rms = columns["rms_deg"][m]
        fin = rms[np.isfinite(rms)]
        entry = dict(zip(by, key, strict=False))
        entry.update(
            n=int(m.sum()),
            n_finite=int(fin.size),
            n_diverged=int(m.sum() - fin.size),
            mean_deg=float(fin.mean()) if fin.size else None,
            sd_deg=float(fin.std(ddof=1)) if fin.size > 1 else None,
            median_deg=float(np.median(fin)) if fin.size else None,
            min_deg=float(fin.min()) if fin.size else None,
            max_deg=float(fin.max()) if fin.size else None,
        )
        out.append(entry)
    return out


def format_summary(summary: list[dict], by: tuple[str, ...] = ("controller",)) -> str:
    """A plain-text table of `summarise`'s output (diverged trials counted
    after their row)."""

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    head = "".join(f"{b:<14}" for b in by) + f"{'n':>8} {'mean':>8} {'sd':>8} {'median':>8}  (rms, deg)"
    lines = [head]
    for e in summary:
        n_bad = e.get("n_diverged", e["n"] - e["n_finite"])
        bad = f"  ({n_bad} diverged)" if n_bad else ""
        lines.append(
            "".join(f"{e[b]:<14}" for b in by) + f"{e['n']:>8} {f(e['mean_deg']):>8} {f(e['sd_deg']):>8} "
            f"{f(e['median_deg']):>8}{bad}"
        )
    return "\n".join(lines)


def csv_cells(col: np.ndarray) -> np.ndarray:
    """A column's CSV cells (strings): integers, booleans and strings as
    they are, floats with 10 significant digits, and an empty cell for a
    non-finite float (a diverged rms, a K that does not apply): the CSV
    holds numbers or empty cells, never ``nan`` or ``inf``."""
    if col.dtype.kind in "iuUb":
        return col.astype(str)
    col = np.asarray(col, np.float64)
    finite = np.isfinite(col)
    return np.where(finite, np.char.mod("%.10g", np.where(finite, col, 0.0)), "")


def varied_columns(config: StudyConfig, columns: dict[str, np.ndarray]) -> list[str]:
    """The factor columns that take more than one value in the study."""
    names = (
        list(LOAD_KEYS)
        + [error_column(k) for k in config.errors]
        + ["noise_deg", "model_velocity", "model_transform", "plant", "n_sub", "reference", "seed", "draw"]
    )
    return [k for k in names if np.unique(columns[k]).size > 1]


def write_results(
    out: str | os.PathLike, config: StudyConfig, result: StudyResult, plots: bool = True, formats: tuple[str, ...] = ("png",)
) -> dict:
    """Write ``results.npz`` (every column; NaN marks a missing float: the
    rms of a diverged trial, K of a compensator), ``results.csv`` (the same,
    one row per trial; an empty cell where the npz has NaN, see `csv_cells`),
    ``summary.json`` (`summarise` per controller, ``n_diverged`` in all),
    ``config.json`` and, if `plots`, the figures to ``out/plots/`` in
    `formats` (`outputs.FIGURE_FORMATS`; each file atomically, the npz
    byte-reproducible). Returns the summary object."""
    out = Path(out)
    cols = result.columns
    summary = {
        "config_hash": config.hash,
        "n_trials": int(cols["row"].size),
        "n_diverged": int(np.sum(~np.isfinite(cols["rms_deg"]))),
        "by_controller": summarise(cols),
    }
    if len(config.references) > 1:
        summary["by_controller_reference"] = summarise(cols, ("controller", "reference"))
    summary["varied"] = varied_columns(config, cols)
    _write_npz(out / "results.npz", cols)
    names = list(cols)
    with atomic_file(out / "results.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            f.write(",".join(names) + "\n")
            n = cols["row"].size
            block = 100_000
            for i in range(0, n, block):
                parts = [csv_cells(cols[k][i : i + block]) for k in names]
                lines = parts[0]
                for p in parts[1:]:
                    lines = np.char.add(np.char.add(lines, ","), p)
                f.write("\n".join(lines.tolist()) + "\n")
    with atomic_file(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    with atomic_file(out / "config.json") as tmp:
        tmp.write_text(dumps_json({"source": config.source, "hash": config.hash, "model": config.model_dict}) + "\n")
    if plots:
        from . import plots as plotmod

        figs = plotmod.study_figures(
            cols,
            [error_column(k) for k in config.errors],
            list(LOAD_KEYS),
            units={error_column(k): ERROR_KEYS[k][1] for k in config.errors},
            absolute={error_column(k): config.errors[k].absolute or ERROR_KEYS[k][0] == "absolute" for k in config.errors},
        )
        plotmod.save_figures(figs, out / "plots", formats, dpi=110)
    return summary
