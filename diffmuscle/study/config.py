"""A study config: the JSON schema, validated into a [`StudyConfig`][].

Everything here is plain Python and NumPy: a bad config fails with an
`InputError` naming the key before any JAX array is built.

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
  so it is shared across controllers too; at most `MAX_NOISE_DEG` (1e4 deg,
  an experiment file's ``angle_noise_deg`` limit).
- Loads: every value a factor can take (and the plant's, after its
  ``load_*`` errors) within the limits of an experiment file's load
  (`check_load_value`, i.e. `io.validate_load`).
- float32 (``"float32": true`` or ``--float32``) is allowed for studies and
  the benchmark; the tests run in float64.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import (
    MAX_ABS_ANGLE_DEG,
    MAX_N_SUB,
    _short,
    _Where,
    params_from_dict,
    read_json,
    read_reference_csv,
    shipped_params_path,
    validate_load,
)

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
# noise_deg's sd: at most an experiment file's angle_noise_deg (io: the limit of any angle read)
MAX_NOISE_DEG = MAX_ABS_ANGLE_DEG
_TOP_KEYS = {"model", "float32", "seeds", "draws", "loads", "errors", "noise_deg", "structure", "controllers", "references"}
_STRUCT_KEYS = {"model_velocity", "model_transform", "plant", "n_sub"}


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

    def draw(self, seed: int, n: int, start: int = 0) -> np.ndarray:
        """Draws ``start .. start+n-1`` of one seed, shape ``(n,)``,
        independent of every other factor. A slice of the seed's stream: the
        same values whatever `start` and `n` a caller splits it into."""
        key = [int(seed), zlib.crc32(self.name.encode())]
        lo, hi = self.args
        if self.dist == "normal":
            # the ziggurat takes a variable count of raw numbers per draw: no skipping ahead
            # (a prefix of a longer stream is the shorter stream: round the length up, for the cache)
            return _normal_stream(tuple(key), lo, hi, 1 << max(10, (start + n - 1).bit_length()))[start : start + n]
        bits = np.random.PCG64(key)
        bits.advance(int(start))  # one raw 64-bit number per uniform draw
        rng = np.random.Generator(bits)
        if self.dist == "uniform":
            return rng.uniform(lo, hi, n)
        return np.exp(rng.uniform(math.log(lo), math.log(hi), n))


@functools.lru_cache(maxsize=4)
def _normal_stream(key: tuple[int, int], mean: float, sd: float, n: int) -> np.ndarray:
    """The first `n` normal draws of stream `key` (cached: a study reads one
    seed's draws chunk by chunk; at most `MAX_DRAWS` values, 8 MB)."""
    out = np.random.default_rng(list(key)).normal(mean, sd, n)
    out.setflags(write=False)
    return out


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

    `model_dict` is the docs/model.md parameter object of the model (the plant's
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
    # what `hash` is the digest of: the format version, the config as written, the model, the references resolved
    canonical: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def velocity_kind(self) -> str:
        return self.model_dict["f_velocity"]["kind"]

    def as_float32(self) -> StudyConfig:
        """This config run in float32 (``--float32``): a config of its own
        hash, so its checkpoint is never mixed with a float64 run's."""
        if self.float32:
            return self
        return dataclasses.replace(self, float32=True, hash=self.hash + "-f32")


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


def _check_name(source: str, key: str, name: Any) -> str:
    """A controller's or reference's name: a non-empty string without the
    characters that would break its results.csv cell. **Returns:** `name`."""
    if not isinstance(name, str) or not name or any(ch in name for ch in ',\n"'):
        raise _err(source, key, f"must be a non-empty string without commas or quotes, got {_short(name)}")
    return name


class _LoadWhere(_Where):
    """Where `io.validate_load`'s messages point in a study config: the load
    it checks is made of one value of each factor, so its field
    ``load.KEY`` is reported as the config's ``fields[KEY]``, with `note`
    (which value that was) after the message."""

    def __init__(self, source: str, fields: dict[str, str], note: str = ""):
        super().__init__(source)
        self.fields, self.note = fields, note

    def err(self, field: str, msg: str) -> InputError:
        return super().err(self.fields.get(field.rpartition(".")[2], field), msg + self.note)


def check_load_value(source: str, key: str, value: float, field: str | None = None, note: str = "") -> None:
    """Refuse a value of the load parameter `key` (a `LOAD_KEYS` name, in its
    unit) outside the limits an experiment file's load and ``control
    --load`` are read with: the same `io.validate_load` (README, "Limits on
    input"). `field` names it in the message (default ``loads.KEY``),
    followed by `note`. Raises `InputError`."""
    spec = {**_LOAD_DEFAULTS, key: value}  # the other parameters at their defaults, which are within the limits
    validate_load(spec, _LoadWhere(source, {key: field or f"loads.{key}"}, note), "load")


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
        name = _check_name(source, f"{key}.name", c.get("name", c["kind"] if mv is None else f"{c['kind']}_{mv}"))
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
            if r not in ("paper", "step", "csv"):  # a file name, say: quote what was written, not a dict made of it
                raise _err(source, key, f'must be paper, step, csv or an object such as {{"kind": "csv", ...}}, got {_short(r)}')
            r = {"kind": r}
        if not isinstance(r, dict) or r.get("kind") not in ("paper", "step", "csv"):
            shown = _short(r.get("kind")) if isinstance(r, dict) else _short(r)
            raise _err(source, f"{key}.kind", f"must be paper, step or csv, got {shown}")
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
        # before the names meet in a set: a name written as a list or an object is unhashable
        _check_name(source, f"{key}.name", out[-1].name)
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        raise _err(source, "references", f"duplicate reference names {names}; give each a distinct 'name'")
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
        lo_n, hi_n = loads[lk].bounds()
        if absolute:
            # the plant's value is the load's plus the error: its lowest must stay > 0 (a negative compliance,
            # damping or frequency ran, every trial "ok": an audit, 2026-12-24)
            if lk != "phi_nom_deg" and lo_n + lo_e <= 0:
                raise _err(
                    source, name, f"an absolute error down to {lo_e} makes the plant's {lk} <= 0 (the loads' lowest is {lo_n})"
                )
            ends = (lo_n + lo_e, hi_n + hi_e)
        else:
            if lk != "phi_nom_deg" and 1.0 + lo_e <= 0:
                raise _err(source, name, f"a relative error down to {lo_e} makes the plant's {lk} <= 0")
            ends = (lo_n * (1.0 + lo_e), hi_n * (1.0 + hi_e))  # both factors > 0: the ends are the products of the ends
        if all(math.isfinite(x) for x in (lo_n, hi_n, lo_e, hi_e)):  # a normal's +-inf: checked draw by draw
            for v in ends:
                check_load_value(source, lk, v, name, f" (the plant's {lk}: the loads' {lk} with this error)")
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
    kind = model_dict["f_velocity"]["kind"]
    if kind not in VELOCITY_KINDS:
        # the controllers' model is built from this file: name it, not structure.model_velocity's default
        raise InputError(
            f"{source}: model: {model_path}: f_velocity.kind: a study builds its controllers' model from this file, which "
            f"needs a {' or '.join(VELOCITY_KINDS)} velocity factor, got {kind}"
        )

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
    for k, f in loads.items():
        for v in f.bounds():
            if math.isfinite(v):  # a normal's +-inf: its draws are checked one by one (`table.build_table`)
                check_load_value(source, k, v)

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
    if noise.bounds()[1] > MAX_NOISE_DEG:
        raise _err(source, "noise_deg", f"must be at most {MAX_NOISE_DEG:g} deg (an sd of the angle), got {noise.bounds()[1]:g}")

    st = _check_keys(source, "structure", d.get("structure", {}), _STRUCT_KEYS)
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
    digest = config_digest(canonical)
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
        canonical,
    )


def config_digest(canonical: dict) -> str:
    """A config's hash: the first 16 hex digits of the SHA-256 of its
    canonical object (`StudyConfig.canonical`) as sorted-key JSON."""
    return hashlib.sha256(json.dumps(canonical, sort_keys=True).encode()).hexdigest()[:16]


def group_rows(model_transform, factors, seeds, draws: int) -> int:
    """Trials of one (controller, model velocity, reference, plant
    structure): transforms x grid values of the `factors` x seeds x draws."""
    grid = math.prod(len(f.grid) for f in factors if not f.is_random)
    return len(model_transform) * grid * len(seeds) * draws


def _check_size(source, seeds, draws, loads, errors, noise, mv, mt, plants, n_sub, controllers, references) -> None:
    """Refuse a study of more than `MAX_TRIALS` rows (what `build_table`
    would make), naming the sizes, before anything is allocated."""
    grid = math.prod(len(f.grid) for f in [*loads.values(), *errors.values(), noise] if not f.is_random)
    per_cell = group_rows(mt, [*loads.values(), *errors.values(), noise], seeds, draws) * len(references)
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


def error_column(key: str) -> str:
    """The table column of the model error `key` (an `ERROR_KEYS` name)."""
    return f"err_{key}"
