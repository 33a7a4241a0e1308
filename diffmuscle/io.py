"""Reading and writing parameter sets and experiment folders (docs/model.md, "Files"),
and reading raw rig recordings (`read_recording`; their layout and sampling
are `diffmuscle.recording`'s).

Every check raises `InputError` naming the file, trial, field or row;
messages never show a file's text. Every write is atomic
(`diffmuscle.outputs.atomic_file` / `atomic_dir`): a file is written to a
temporary name and renamed; a folder is built as a temporary sibling and
renamed into place, so a failed run leaves nothing half-written. A trial's
``file`` is a plain file name inside its experiment folder, unique among
the trials (`diffmuscle.outputs.check_trial_file`), on reading and on writing.

Files are UTF-8 (a byte-order mark, as spreadsheets write it, is accepted);
a JSON object may not repeat a key. Limits on reading, checked before a file
is parsed or a value used (README, "Limits on input"):

- sizes: a JSON file at most `MAX_JSON_BYTES` (8 MiB), nested at most
  `MAX_JSON_DEPTH` (32) levels; a CSV file at most `MAX_CSV_BYTES` (64 MiB);
- curves: at most `MAX_KNOTS` (1000) knots each (recruitment, f_angle,
  piecewise f_velocity);
- values (far outside any muscle the model describes; they refuse what
  would overflow a simulation, such as a compliance of 1e-310, a stiffness
  of 1e310 N*m/deg): `T_sp_s` in [1e-4, 10] s; angles (knots, `phi_nom_deg`,
  CSV angles) within +-`MAX_ABS_ANGLE_DEG` (1e4 deg); torques (f_angle
  knots, `M_p0_Nm`, CSV torques) within +-`MAX_ABS_TORQUE_NM` (1e4 N*m);
  pulse widths (knots, CSV) at most `MAX_PULSE_WIDTH_US` (1e5 us);
  compliances (`C_p_deg_per_Nm`, a load's `C_deg_per_Nm`) at least
  `MIN_COMPLIANCE_DEG_PER_NM` (1e-3 deg/(N*m)); `h2_s_per_deg` and
  `h3_s_per_deg` within +-`MAX_ABS_SLOPE_S_PER_DEG` (10 s/deg); a piecewise
  factor at most `MAX_VELOCITY_FACTOR` (10); a load's `f_n_hz` and `zeta`
  at most `MAX_LOAD_F_N_HZ` (1e3 Hz) and `MAX_LOAD_ZETA` (1e3); a plant's
  `n_sub` at most `MAX_N_SUB` (1000);
- a trial at most `MAX_TRIAL_SAMPLES` (500,000) samples.

What the reader refuses, `write_experiment` does not write (a trial's
samples, the values of `SAMPLE_BOUNDS` by `first_outside`, its load by
`validate_load`), and the protocols and synth's design check refuse by the
same functions before anything is simulated.
"""

from __future__ import annotations

import csv
import io as _stdio
import json
import math
import os
import re
import stat
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .experiment import PROTOCOLS, Experiment, Trial, load_from_spec, load_to_spec, plant_from_spec, plant_to_spec
from .load import DiscreteLoad
from .outputs import TrialFiles, atomic_dir, atomic_file, check_inside, check_trial_files
from .params import MAX_ABS_SLOPE_S_PER_DEG, Dynamic, FAngle, MuscleParams, Passive, PiecewiseVelocity, Recruitment, TwoLine
from .plant import ContinuousPlant

__all__ = [
    "InputError",
    "params_from_dict",
    "params_to_dict",
    "read_params",
    "read_param_file",
    "write_params",
    "read_experiment",
    "write_experiment",
    "atomic_file",
    "atomic_dir",
    "dumps_json",
    "shipped_params",
    "shipped_params_path",
    "shipped_examples",
    "shipped_example_path",
    "read_reference_csv",
    "read_recording",
    "RECORDING_JSON",
    "read_json",
    "MAX_JSON_BYTES",
    "MAX_CSV_BYTES",
    "MAX_KNOTS",
    "MAX_TRIAL_SAMPLES",
    "SAMPLE_BOUNDS",
    "first_outside",
    "outside_text",
]

CSV_COLUMNS = ("t_s", "pulse_width_us", "angle_deg", "torque_Nm")
_T_TOL = 1e-6  # s: how far a row's t_s may sit from k*T_sp (CSV rounding)

# Limits on reading (module docstring). A parameter file of 2e6 knots took
# over 10 minutes and 7.5 GB before any check ran: sizes are refused first.
MAX_JSON_BYTES = 8 * 2**20  # a parameter set of 1000-knot curves is about 60 kB
MAX_JSON_DEPTH = 32  # docs/model.md's formats nest 3 levels
MAX_CSV_BYTES = 64 * 2**20  # about 10^6 samples: a day of recording at 10 Hz
MAX_KNOTS = 1000
T_SP_RANGE_S = (1e-4, 10.0)
MAX_ABS_ANGLE_DEG = 1e4
MAX_ABS_TORQUE_NM = 1e4
MAX_PULSE_WIDTH_US = 1e5
# A trial's samples. A written row is at most 100 bytes (four floats' repr of at most 24
# characters, their commas and a newline), so this many rows keep every trial file that
# synth or import writes within MAX_CSV_BYTES, and the reader never refuses it for its size.
MAX_TRIAL_SAMPLES = 500_000
# What a trial file's columns may hold, (lo, hi, unit): what the reader refuses, the writer
# never writes, and neither synth's design check nor a protocol ever produces (`first_outside`).
SAMPLE_BOUNDS = {
    "angle_deg": (-MAX_ABS_ANGLE_DEG, MAX_ABS_ANGLE_DEG, "deg"),
    "torque_Nm": (-MAX_ABS_TORQUE_NM, MAX_ABS_TORQUE_NM, "N*m"),
    "pulse_width_us": (0.0, MAX_PULSE_WIDTH_US, "us"),
}
MIN_COMPLIANCE_DEG_PER_NM = 1e-3
MAX_VELOCITY_FACTOR = 10.0
MAX_LOAD_F_N_HZ = 1e3
MAX_LOAD_ZETA = 1e3
MAX_N_SUB = 1000
_MAX_NAME = 200  # characters of a trial name


def first_outside(column: str, values) -> int | None:
    """The index of the first of `values` that a trial file may not hold in
    `column` (``angle_deg``, ``torque_Nm`` or ``pulse_width_us``: deg, N*m,
    us; `SAMPLE_BOUNDS`), or None if every value may be held. NaN (a missing
    sample) is not outside; infinities are."""
    lo, hi, _ = SAMPLE_BOUNDS[column]
    x = np.asarray(values, dtype=float)
    outside = np.flatnonzero((x < lo) | (x > hi))  # NaN compares False
    return int(outside[0]) if outside.size else None


def outside_text(column: str) -> str:
    """Where a value `first_outside` finds lies, for messages ("X is ..."):
    ``"beyond +-10000 deg"``, ``"outside [0, 100000] us"``."""
    lo, hi, unit = SAMPLE_BOUNDS[column]
    return f"beyond +-{hi:g} {unit}" if lo == -hi else f"outside [{lo:g}, {hi:g}] {unit}"


def dumps_json(obj: Any) -> str:
    """JSON with an indent per object and lists of numbers kept on one line."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    return re.sub(r"\[\s+([-0-9.eE+,\s]+?)\s+\]", lambda m: "[" + re.sub(r",\s+", ", ", m.group(1)) + "]", text)


# --------------------------------------------------------------------------- reading files


def _short(x: Any, limit: int = 60) -> str:
    """``repr(x)`` cut to `limit` characters, for messages (a value may be a
    megabyte-long list)."""
    text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _read_text(path: Path, limit: int, what: str, where: str | None = None) -> str:
    """The text of a UTF-8 file (a leading byte-order mark dropped).

    The file must be a regular file of at most `limit` bytes; both are
    checked before it is read. Messages start with `where` (say the
    experiment.json field naming the file), then the path, and name `what`
    the file should be; they never quote its content.
    """
    prefix = str(path) if where is None or where == str(path) else f"{where}: {path}"
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{prefix}: no such file") from None
    except OSError as e:
        raise InputError(f"{prefix}: cannot read: {e.strerror}") from None
    except ValueError:  # a NUL character in the name
        raise InputError(f"{where or path}: {_short(str(path))} is not a valid file name") from None
    if stat.S_ISDIR(info.st_mode):
        raise InputError(f"{prefix}: a folder, expected {what}")
    if not stat.S_ISREG(info.st_mode):
        # a FIFO or a device would block or never end
        raise InputError(f"{prefix}: not a regular file, expected {what}")
    if info.st_size > limit:
        raise InputError(f"{prefix}: {info.st_size} bytes, more than the {limit} bytes allowed for {what}")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise InputError(f"{prefix}: cannot read: {e.strerror}") from None
    if len(data) > limit:  # it grew while being read
        raise InputError(f"{prefix}: more than the {limit} bytes allowed for {what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise InputError(f"{prefix}: not UTF-8 text (invalid byte at offset {e.start}, line {line})") from None


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    d = {}
    for key, value in pairs:
        if key in d:
            raise _DuplicateKey(key)
        d[key] = value
    return d


def _depth(x: Any) -> int:
    """Nesting depth of decoded JSON (a scalar is 0), without recursion."""
    deepest, stack = 0, [(x, 0)]
    while stack:
        node, level = stack.pop()
        if isinstance(node, dict):
            node = node.values()
        elif not isinstance(node, list):
            continue
        deepest = max(deepest, level + 1)
        stack.extend((child, level + 1) for child in node)
    return deepest


def read_json(path: str | os.PathLike, what: str = "a JSON file") -> Any:
    """Read a JSON file under the module's limits: at most `MAX_JSON_BYTES`,
    UTF-8 (a BOM is accepted), no key repeated within an object, nested at
    most `MAX_JSON_DEPTH` levels. Raises `InputError` naming the file (and
    the line, column or key)."""
    path = Path(path)
    text = _read_text(path, MAX_JSON_BYTES, what)
    try:
        d = json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: invalid JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    except _DuplicateKey as e:
        raise InputError(f"{path}: duplicate key {_short(e.args[0])} in one JSON object") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels)") from None
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise InputError(f"{path}: invalid JSON: {e}") from None
    if _depth(d) > MAX_JSON_DEPTH:
        raise InputError(f"{path}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels)")
    return d


def _read_csv_rows(path: Path, what: str, where: str | None = None) -> list[list[str]]:
    """The rows of a CSV file read under the module's limits (`_read_text`)."""
    where = str(path) if where is None else where
    reader = csv.reader(_stdio.StringIO(_read_text(path, MAX_CSV_BYTES, what, where), newline=""))
    try:
        return list(reader)
    except csv.Error as e:  # a field over csv.field_size_limit(), a NUL byte, ...
        prefix = str(path) if where == str(path) else f"{where}: {path}"
        raise InputError(f"{prefix}: line {reader.line_num}: not valid CSV ({e})") from None


# --------------------------------------------------------------------------- validation helpers


def _as_float(x: int | float) -> float:
    try:
        return float(x)
    except OverflowError:  # an integer beyond the float range
        return math.inf


class _Where:
    """Names a place in an input ('file: field a.b') for error messages."""

    def __init__(self, source: str):
        self.source = source

    def err(self, field: str, msg: str) -> InputError:
        return InputError(f"{self.source}: {field}: {msg}")

    def obj(self, d: Any, field: str, required: set[str], optional: set[str] = frozenset()) -> dict:
        if not isinstance(d, dict):
            raise self.err(field, f"must be a JSON object, got {type(d).__name__}")
        missing = sorted(required - d.keys())
        if missing:
            raise self.err(field, f"missing field(s) {', '.join(missing)}")
        unknown = sorted(d.keys() - required - optional)
        if unknown:
            raise self.err(field, f"unknown field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(required | optional))}")
        return d

    def number(self, d: dict, key: str, field: str, lo=None, hi=None, lo_open=True, hi_open=True) -> float:
        name = f"{field}.{key}" if field else key
        x = d[key]
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise self.err(name, f"must be a number, got {_short(x)}")
        try:
            x = float(x)
        except OverflowError:  # an integer beyond the float range
            raise self.err(name, "must be finite, got an integer beyond the float range") from None
        if not math.isfinite(x):
            raise self.err(name, f"must be finite, got {x}")
        if lo is not None and (x <= lo if lo_open else x < lo):
            raise self.err(name, f"must be {'>' if lo_open else '>='} {lo}, got {x}")
        if hi is not None and (x >= hi if hi_open else x > hi):
            raise self.err(name, f"must be {'<' if hi_open else '<='} {hi}, got {x}")
        return x

    def numbers(self, d: dict, key: str, field: str, min_len: int = 2, lo=None, hi=None) -> np.ndarray:
        """A list of `min_len` to `MAX_KNOTS` finite numbers in [lo, hi]."""
        name = f"{field}.{key}"
        xs = d[key]
        if not isinstance(xs, list) or len(xs) < min_len:
            raise self.err(name, f"must be a list of at least {min_len} numbers")
        if len(xs) > MAX_KNOTS:
            raise self.err(name, f"{len(xs)} knots, more than the {MAX_KNOTS} allowed")
        for i, x in enumerate(xs):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(_as_float(x)):
                raise self.err(f"{name}[{i}]", f"must be a finite number, got {_short(x)}")
            if (lo is not None and x < lo) or (hi is not None and x > hi):
                if lo is None or hi is None:
                    want = f"be <= {hi:g}" if lo is None else f"be >= {lo:g}"
                else:
                    want = f"lie in [{lo:g}, {hi:g}]"
                raise self.err(f"{name}[{i}]", f"must {want}, got {float(x):g}")
        return np.asarray(xs, dtype=float)

    def increasing(self, xs: np.ndarray, name: str):
        bad = np.nonzero(np.diff(xs) <= 0)[0]
        if bad.size:
            i = int(bad[0]) + 1
            raise self.err(f"{name}[{i}]", f"knots must be strictly increasing ({xs[i - 1]} then {xs[i]})")


# --------------------------------------------------------------------------- parameter sets

_VELOCITY_FIELDS = {
    "two_line": ({"kind", "h1", "h2_s_per_deg", "h3_s_per_deg"}, set()),
    "dynamic": ({"kind", "h1", "h2_s_per_deg", "tau_s", "thr_deg_per_s"}, {"h3_s_per_deg"}),
    "piecewise": ({"kind", "velocity_deg_per_s", "factor"}, set()),
}


def params_from_dict(d: Any, source: str = "<parameters>") -> MuscleParams:
    """Validate a parameter object (docs/model.md) and build [`MuscleParams`][].

    A ``"fit"`` block is allowed and ignored here (see `read_param_file`).
    """
    w = _Where(source)
    w.obj(d, "parameters", {"T_sp_s", "a", "recruitment", "f_angle", "f_velocity", "passive"}, {"fit"})
    T = w.number(d, "T_sp_s", "", lo=T_SP_RANGE_S[0], hi=T_SP_RANGE_S[1], lo_open=False, hi_open=False)
    a = w.number(d, "a", "", lo=0, hi=1)

    rc = w.obj(d["recruitment"], "recruitment", {"pulse_width_us", "u"})
    pw = w.numbers(rc, "pulse_width_us", "recruitment", hi=MAX_PULSE_WIDTH_US)
    u = w.numbers(rc, "u", "recruitment")
    if pw.shape != u.shape:
        raise w.err("recruitment", f"pulse_width_us has {pw.size} knots, u has {u.size}")
    if pw[0] < 0:
        raise w.err("recruitment.pulse_width_us[0]", f"pulse widths must be >= 0, got {pw[0]}")
    w.increasing(pw, "recruitment.pulse_width_us")
    outside = np.nonzero((u < 0) | (u > 1))[0]
    if outside.size:
        i = int(outside[0])
        raise w.err(f"recruitment.u[{i}]", f"must lie in [0, 1], got {u[i]}")
    w.increasing(u, "recruitment.u")
    if u[0] != 0 or u[-1] != 1:
        raise w.err("recruitment.u", f"must run from 0 at threshold to 1 at saturation, got {u[0]} .. {u[-1]}")

    fa = w.obj(d["f_angle"], "f_angle", {"angle_deg", "torque_Nm"})
    ang = w.numbers(fa, "angle_deg", "f_angle", lo=-MAX_ABS_ANGLE_DEG, hi=MAX_ABS_ANGLE_DEG)
    tq = w.numbers(fa, "torque_Nm", "f_angle", hi=MAX_ABS_TORQUE_NM)
    if ang.shape != tq.shape:
        raise w.err("f_angle", f"angle_deg has {ang.size} knots, torque_Nm has {tq.size}")
    w.increasing(ang, "f_angle.angle_deg")
    neg = np.nonzero(tq < 0)[0]
    if neg.size:
        raise w.err(f"f_angle.torque_Nm[{int(neg[0])}]", f"must be >= 0, got {tq[neg[0]]}")

    fvd = d["f_velocity"]
    if not isinstance(fvd, dict) or "kind" not in fvd:
        raise w.err("f_velocity", "must be an object with a kind (two_line, dynamic or piecewise)")
    kind = fvd["kind"]
    if not isinstance(kind, str) or kind not in _VELOCITY_FIELDS:
        raise w.err("f_velocity.kind", f"must be one of {', '.join(_VELOCITY_FIELDS)}, got {_short(kind)}")
    req, opt = _VELOCITY_FIELDS[kind]
    w.obj(fvd, "f_velocity", req, opt)
    if kind == "piecewise":
        vk = w.numbers(fvd, "velocity_deg_per_s", "f_velocity")
        fk = w.numbers(fvd, "factor", "f_velocity", hi=MAX_VELOCITY_FACTOR)
        if vk.shape != fk.shape:
            raise w.err("f_velocity", "velocity_deg_per_s and factor differ in length")
        if vk[0] < 0:
            raise w.err("f_velocity.velocity_deg_per_s[0]", f"must be >= 0, got {vk[0]}")
        w.increasing(vk, "f_velocity.velocity_deg_per_s")
        if np.any(fk < 0):
            raise w.err("f_velocity.factor", "must be >= 0")
        fvel = PiecewiseVelocity(vk, fk)
    else:
        h1 = w.number(fvd, "h1", "f_velocity", lo=0, hi=1)
        slope = dict(lo=-MAX_ABS_SLOPE_S_PER_DEG, hi=MAX_ABS_SLOPE_S_PER_DEG, lo_open=False, hi_open=False)
        h2 = w.number(fvd, "h2_s_per_deg", "f_velocity", **slope)
        h3 = w.number(fvd, "h3_s_per_deg", "f_velocity", **slope) if "h3_s_per_deg" in fvd else None
        if kind == "two_line":
            if h3 <= h2:
                raise w.err("f_velocity.h3_s_per_deg", f"must exceed h2_s_per_deg ({h2}) so the lines meet at v > 0, got {h3}")
            fvel = TwoLine(h1, h2, h3)
        else:
            tau = w.number(fvd, "tau_s", "f_velocity", lo=0)
            thr = w.number(fvd, "thr_deg_per_s", "f_velocity", lo=0, lo_open=False)
            fvel = Dynamic(h1, h2, tau, thr, h3)

    ps = w.obj(d["passive"], "passive", {"M_p0_Nm", "C_p_deg_per_Nm"})
    if isinstance(ps["C_p_deg_per_Nm"], (int, float)) and not isinstance(ps["C_p_deg_per_Nm"], bool):
        # kept apart from the floor below so that 0 and negative values read "must be > 0"
        w.number(ps, "C_p_deg_per_Nm", "passive", lo=0)
    passive = Passive(
        w.number(ps, "M_p0_Nm", "passive", lo=-MAX_ABS_TORQUE_NM, hi=MAX_ABS_TORQUE_NM, lo_open=False, hi_open=False),
        w.number(ps, "C_p_deg_per_Nm", "passive", lo=MIN_COMPLIANCE_DEG_PER_NM, lo_open=False),
    )
    return MuscleParams(T, a, Recruitment(pw, u), FAngle(ang, tq), fvel, passive)


def _floats(x) -> list[float]:
    """The values of `x` as Python floats, each the shortest decimal that is
    the same number in `x`'s own precision: a float32 0.1 is written 0.1, not
    0.10000000149011612, so that a parameter file written in a float32
    session reads back as the same float32 values, and as the intended ones
    in float64 (where T_sp 0.10000000149011612 disagreed with every
    experiment's 0.1)."""
    a = np.asarray(x)
    if a.dtype.kind == "f" and a.dtype.itemsize < 8:
        return [float(np.format_float_positional(v, unique=True, trim="-")) for v in a.ravel()]
    return [float(v) for v in a.astype(float).ravel()]


def _float(x) -> float:
    (v,) = _floats(x)
    return v


def params_to_dict(params: MuscleParams, fit: dict | None = None) -> dict:
    """The JSON object (docs/model.md) of a parameter set (plus a ``fit`` block)."""
    fvel = params.f_velocity
    if isinstance(fvel, TwoLine):
        fvd = {
            "kind": "two_line",
            "h1": _float(fvel.h1),
            "h2_s_per_deg": _float(fvel.h2_s_per_deg),
            "h3_s_per_deg": _float(fvel.h3_s_per_deg),
        }
    elif isinstance(fvel, Dynamic):
        fvd = {"kind": "dynamic", "h1": _float(fvel.h1), "h2_s_per_deg": _float(fvel.h2_s_per_deg)}
        if fvel.h3_s_per_deg is not None:
            fvd["h3_s_per_deg"] = _float(fvel.h3_s_per_deg)
        fvd.update(tau_s=_float(fvel.tau_s), thr_deg_per_s=_float(fvel.thr_deg_per_s))
    elif isinstance(fvel, PiecewiseVelocity):
        fvd = {"kind": "piecewise", "velocity_deg_per_s": _floats(fvel.velocity_deg_per_s), "factor": _floats(fvel.factor)}
    else:
        raise TypeError(f"cannot write velocity factor {type(fvel).__name__}")
    d = {
        "T_sp_s": _float(params.T_sp_s),
        "a": _float(params.a),
        "recruitment": {"pulse_width_us": _floats(params.recruitment.pulse_width_us), "u": _floats(params.recruitment.u)},
        "f_angle": {"angle_deg": _floats(params.f_angle.angle_deg), "torque_Nm": _floats(params.f_angle.torque_Nm)},
        "f_velocity": fvd,
        "passive": {"M_p0_Nm": _float(params.passive.M_p0_Nm), "C_p_deg_per_Nm": _float(params.passive.C_p_deg_per_Nm)},
    }
    if fit is not None:
        d["fit"] = fit
    return d


def read_param_file(path: str | os.PathLike) -> tuple[MuscleParams, dict | None]:
    """Read a parameter JSON file: the parameters and its ``fit`` block (or None)."""
    path = Path(path)
    d = read_json(path, "a parameter JSON file")
    params = params_from_dict(d, str(path))
    return params, d.get("fit")


def read_params(path: str | os.PathLike) -> MuscleParams:
    """Read and validate a parameter JSON file (docs/model.md)."""
    return read_param_file(path)[0]


def write_params(path: str | os.PathLike, params: MuscleParams, fit: dict | None = None) -> None:
    """Write a parameter set (and a fit block) as JSON, atomically."""
    text = dumps_json(params_to_dict(params, fit)) + "\n"
    with atomic_file(path) as tmp:
        tmp.write_text(text)


# --------------------------------------------------------------------------- experiments

_LOAD_FORMS = (
    ({"C_deg_per_Nm", "zeta", "f_n_hz", "phi_nom_deg"}, {"transform"}),
    ({"I_Nm_s2_per_deg", "B_Nm_s_per_deg", "C_deg_per_Nm", "phi_nom_deg"}, {"transform"}),
    ({"l1", "l2", "l3", "phi_nom_deg"}, set()),
)


def validate_load(spec: Any, w: _Where, field: str) -> dict:
    """Check a load object against the three forms docs/model.md allows."""
    if not isinstance(spec, dict):
        raise w.err(field, "must be a JSON object")
    keys = set(spec)
    for req, opt in _LOAD_FORMS:
        if req <= keys:
            w.obj(spec, field, req, opt)
            break
    else:
        raise w.err(
            field,
            "must give C_deg_per_Nm, zeta, f_n_hz, phi_nom_deg; or I_Nm_s2_per_deg, B_Nm_s_per_deg, C_deg_per_Nm, "
            "phi_nom_deg; or l1, l2, l3, phi_nom_deg",
        )
    positive = {"C_deg_per_Nm", "zeta", "f_n_hz", "I_Nm_s2_per_deg"}
    for k in sorted(req):
        w.number(spec, k, field, lo=0 if k in positive else None)
    if "B_Nm_s_per_deg" in spec:
        w.number(spec, "B_Nm_s_per_deg", field, lo=0)
    # the limits of reading (module docstring), after the sign checks above so
    # that 0 or a negative value still reads "must be > 0"
    limits = {
        "C_deg_per_Nm": dict(lo=MIN_COMPLIANCE_DEG_PER_NM, lo_open=False),
        "zeta": dict(hi=MAX_LOAD_ZETA, hi_open=False),
        "f_n_hz": dict(hi=MAX_LOAD_F_N_HZ, hi_open=False),
        "phi_nom_deg": dict(lo=-MAX_ABS_ANGLE_DEG, hi=MAX_ABS_ANGLE_DEG, lo_open=False, hi_open=False),
    }
    for k, bounds in limits.items():
        if k in spec:
            w.number(spec, k, field, **bounds)
    if "transform" in spec and spec["transform"] not in ("impulse", "gain_matched"):
        raise w.err(f"{field}.transform", f"must be impulse or gain_matched, got {_short(spec['transform'])}")
    if "l1" in spec and abs(1.0 - spec["l1"] - spec["l2"]) < 1e-15:
        raise w.err(field, "l1 + l2 = 1: the discrete load has no static equilibrium")
    return spec


def validate_plant(spec: Any, w: _Where, field: str) -> dict:
    """Check a plant object: ``{"kind": "discrete"}`` or ``{"kind":
    "continuous"}`` with an optional ``n_sub``."""
    w.obj(spec, field, {"kind"}, {"n_sub"})
    if spec["kind"] not in ("discrete", "continuous"):
        raise w.err(f"{field}.kind", f"must be discrete or continuous, got {_short(spec['kind'])}")
    if spec["kind"] == "discrete" and "n_sub" in spec:
        raise w.err(f"{field}.n_sub", "only the continuous plant takes substeps")
    n_sub = spec.get("n_sub", 1)
    if not isinstance(n_sub, int) or isinstance(n_sub, bool) or not 1 <= n_sub <= MAX_N_SUB:
        raise w.err(f"{field}.n_sub", f"must be an integer from 1 to {MAX_N_SUB}, got {_short(n_sub)}")
    return spec


def _read_trial_csv(path: Path, T_sp: float, where: str, name: str, allow_nan: bool = False) -> dict[str, np.ndarray]:
    label = f"{path} (trial {name!r})"
    rows = _read_csv_rows(path, "a trial CSV file", where)
    expected = "expected a header t_s, pulse_width_us (or u), angle_deg, torque_Nm"
    if not rows:
        raise InputError(f"{label}: empty file ({expected})")
    # Messages name columns by what was expected and by position, never by the
    # file's own text: whatever file a trial names must not leak into a message.
    header = [h.strip() for h in rows[0]]
    stim = "u" if "u" in header else "pulse_width_us"
    needed = ("t_s", stim, "angle_deg", "torque_Nm")
    missing = [c for c in needed if c not in header]
    if missing:
        raise InputError(f"{label}: missing column(s) {', '.join(missing)} ({expected})")
    if "u" in header and "pulse_width_us" in header:
        raise InputError(f"{label}: give either a u or a pulse_width_us column, not both")
    unknown = [str(j + 1) for j, c in enumerate(header) if c not in needed]
    if unknown:
        raise InputError(f"{label}: unknown column(s) at position {', '.join(unknown)} of the header ({expected}, only)")
    repeated = [str(j + 1) for j, c in enumerate(header) if c in header[:j]]
    if repeated:  # which copy would be meant cannot be told
        raise InputError(f"{label}: repeated column(s) at position {', '.join(repeated)} of the header ({expected}, each once)")
    idx = [header.index(c) for c in needed]
    if len(rows) - 1 > MAX_TRIAL_SAMPLES:
        raise InputError(f"{label}: {len(rows) - 1} samples, more than the {MAX_TRIAL_SAMPLES} a trial may have")
    data = np.empty((len(rows) - 1, 4))
    for r, row in enumerate(rows[1:]):
        line = r + 2  # 1-based file line, after the header
        if len(row) != len(header):
            raise InputError(f"{label}: line {line} (sample {r}): {len(row)} values, header has {len(header)}")
        for j, i in enumerate(idx):
            try:
                # allow_nan: an empty cell is a missing sample (NaN), left for the caller to mask
                data[r, j] = float(row[i]) if (row[i].strip() or not allow_nan or j == 0) else math.nan
            except ValueError:
                raise InputError(f"{label}: line {line} (sample {r}), column {needed[j]}: not a number") from None
    if data.shape[0] < 1:
        raise InputError(f"{label}: no samples")
    bad = np.nonzero(~np.isfinite(data[:, :1] if allow_nan else data))
    if bad[0].size:
        r, j = int(bad[0][0]), int(bad[1][0])
        raise InputError(f"{label}: line {r + 2} (sample {r}), column {needed[j]}: {data[r, j]} (NaN or infinite)")
    for name in ("angle_deg", "torque_Nm"):
        j = needed.index(name)
        r = first_outside(name, data[:, j])  # NaN (an empty cell under allow_nan) is not out of range
        if r is not None:
            _, bound, unit = SAMPLE_BOUNDS[name]
            raise InputError(
                f"{label}: line {r + 2} (sample {r}), column {needed[j]}: {data[r, j]:g} is beyond +-{bound:g} {unit}"
            )
    k = np.arange(data.shape[0])
    off = np.nonzero(np.abs(data[:, 0] - k * T_sp) > _T_TOL)[0]
    if off.size:
        r = int(off[0])
        raise InputError(f"{label}: line {r + 2} (sample {r}): t_s = {data[r, 0]} but must be at k*T_sp = {r * T_sp:g} s")
    if stim == "pulse_width_us":
        r = first_outside("pulse_width_us", data[:, 1])
        if r is not None and data[r, 1] < 0:
            raise InputError(f"{label}: line {r + 2} (sample {r}), column pulse_width_us: {data[r, 1]} < 0")
        if r is not None:
            raise InputError(
                f"{label}: line {r + 2} (sample {r}), column pulse_width_us: {data[r, 1]:g} > {MAX_PULSE_WIDTH_US:g} us"
            )
    else:
        out = np.nonzero((data[:, 1] < 0) | (data[:, 1] > 1))[0]
        if out.size:
            r = int(out[0])
            raise InputError(f"{label}: line {r + 2} (sample {r}), column u: {data[r, 1]} outside [0, 1]")
    return {"t_s": data[:, 0], stim: data[:, 1], "angle_deg": data[:, 2], "torque_Nm": data[:, 3]}


def read_reference_csv(path: str | os.PathLike, T_sp_s: float, value_columns: tuple[str, ...] = ("angle_deg",)):
    """A reference trajectory CSV: a header ``t_s`` and one of `value_columns`,
    rows at ``t_s = k*T_sp_s``, at least 3 samples (the controllers act two
    samples late).

    **Returns:** ``(values, column)``: the values, shape `(N,)`, and which
    column held them.
    """
    path = Path(path)
    rows = _read_csv_rows(path, "a reference CSV file")
    wanted = " or ".join(value_columns)
    if not rows:
        raise InputError(f"{path}: empty file (expected a header t_s, {wanted})")
    header = [h.strip() for h in rows[0]]
    present = [c for c in value_columns if c in header]
    if "t_s" not in header or len(present) != 1 or len(header) != 2:
        # the file's own header is not shown: messages never echo a file's text
        raise InputError(f"{path}: header must be t_s and one of {wanted} ({len(header)} column(s) found)")
    it, iv = header.index("t_s"), header.index(present[0])
    values = []
    for r, row in enumerate(rows[1:]):
        where = f"{path}: line {r + 2} (sample {r})"
        if len(row) != 2:
            raise InputError(f"{where}: {len(row)} values, header has 2")
        try:
            t, x = float(row[it]), float(row[iv])
        except ValueError:
            raise InputError(f"{where}: not a number") from None
        if not (math.isfinite(t) and math.isfinite(x)):
            raise InputError(f"{where}: NaN or infinite value")
        if abs(x) > MAX_ABS_ANGLE_DEG:
            raise InputError(f"{where}: {present[0]} = {x:g} is beyond +-{MAX_ABS_ANGLE_DEG:g}")
        if abs(t - r * T_sp_s) > _T_TOL:
            raise InputError(f"{where}: t_s = {t} but must be at k*T_sp = {r * T_sp_s:g} s")
        values.append(x)
    if len(values) < 3:
        raise InputError(
            f"{path}: a reference needs at least 3 samples (the controllers act two samples late), got {len(values)}"
        )
    return np.asarray(values), present[0]


def _trial_entry(td: Any, i: int, w: _Where, names: set, files: TrialFiles, optional: frozenset = frozenset()):
    """Check trial `i` of an experiment.json (or recording.json, whose trials
    take the fields `optional` too): its name (unique in `names`), protocol,
    file (a plain name, unique in `files`), load and plant.

    **Returns:** ``(name, field, load, plant)``: `field` names the entry in
    messages; `load` and `plant` are the core's objects (or None).
    """
    name = td.get("name", f"#{i}") if isinstance(td, dict) else f"#{i}"
    if not isinstance(name, str) or not name.strip() or len(name) > _MAX_NAME or not name.isprintable():
        # messages name trials by their name: it must print on one line
        raise w.err(
            f"trials[{i}].name", f"must be a non-empty string of at most {_MAX_NAME} printable characters, got {_short(name)}"
        )
    field = f"trials[{i}] ({name})"
    w.obj(td, field, {"name", "protocol", "file"}, {"load", "plant"} | set(optional))
    if not isinstance(td["file"], str):
        raise w.err(f"{field}.file", f"must be a string (a CSV file name in the folder), got {_short(td['file'])}")
    if name in names:
        raise w.err(field, f"duplicate trial name {name!r}")
    names.add(name)
    files.add(field, td["file"])  # a plain name inside the folder, not another trial's
    if td["protocol"] not in PROTOCOLS:
        raise w.err(f"{field}.protocol", f"must be one of {', '.join(PROTOCOLS)}, got {_short(td['protocol'])}")
    if td["protocol"] == "load" and "load" not in td:
        raise w.err(field, "a load trial needs a load")
    if td["protocol"] != "load" and "load" in td:
        raise w.err(f"{field}.load", f"only load trials take a load ({td['protocol']} trial)")
    if td["protocol"] != "load" and "plant" in td:  # a plant moves a load: without one it would be ignored
        raise w.err(f"{field}.plant", f"only load trials take a plant ({td['protocol']} trial)")
    load = load_from_spec(validate_load(td["load"], w, f"{field}.load")) if "load" in td else None
    plant = plant_from_spec(validate_plant(td["plant"], w, f"{field}.plant")) if "plant" in td else None
    if isinstance(plant, ContinuousPlant) and isinstance(load, DiscreteLoad):
        raise w.err(f"{field}.plant", "a direct l1, l2, l3 load cannot drive the continuous plant")
    return name, field, load, plant


def read_experiment(folder: str | os.PathLike, T_sp_s: float | None = None, allow_nan: bool = False) -> Experiment:
    """Read an experiment folder (``experiment.json`` and one CSV per trial).

    `T_sp_s`, if given (from a parameter file), must agree with the folder's.
    An optional top-level ``angle_noise_deg`` (>= 0, the sd of the measured
    load-trial angles, as `diffmuscle import` records it) is kept in
    `Experiment.angle_noise_deg`.
    `allow_nan`: keep NaN or empty samples (t_s excepted) instead of raising,
    for a fit that masks them (``diffmuscle fit --drop-nan``).
    """
    folder = Path(folder)
    jpath = folder / "experiment.json"
    d = read_json(jpath, "an experiment.json file")
    w = _Where(str(jpath))
    w.obj(d, "experiment", {"T_sp_s", "trials"}, {"angle_noise_deg"})
    T = w.number(d, "T_sp_s", "", lo=T_SP_RANGE_S[0], hi=T_SP_RANGE_S[1], lo_open=False, hi_open=False)
    noise = None
    if "angle_noise_deg" in d:
        noise = w.number(d, "angle_noise_deg", "", lo=0, hi=MAX_ABS_ANGLE_DEG, lo_open=False)
    if T_sp_s is not None and abs(T - T_sp_s) > 1e-12:
        raise InputError(f"{jpath}: T_sp_s = {T} s disagrees with the parameters' T_sp_s = {T_sp_s} s")
    if not isinstance(d["trials"], list) or not d["trials"]:
        raise w.err("trials", "must be a non-empty list")
    trials, names, files = [], set(), TrialFiles(str(jpath))
    for i, td in enumerate(d["trials"]):
        name, field, load, plant = _trial_entry(td, i, w, names, files)
        path = check_inside(folder, td["file"], f"{jpath}: {field}.file")
        cols = _read_trial_csv(path, T, f"{jpath}: {field}", name, allow_nan)
        trials.append(Trial(name=name, protocol=td["protocol"], file=td["file"], load=load, plant=plant, **cols))
    return Experiment(T, tuple(trials), angle_noise_deg=noise)


def _fmt(x: float) -> str:
    return repr(float(x))


def write_experiment(
    folder: str | os.PathLike, experiment: Experiment, overwrite: bool = True, command: str | None = None
) -> None:
    """Write an experiment folder atomically (a temporary folder, then rename).

    Every trial's ``file`` must be a plain file name, unique among the
    trials (`diffmuscle.outputs.check_trial_files`); this is checked before
    anything is written. `overwrite`: an existing `folder` is replaced
    (callers decide whether it may be: `diffmuscle.outputs.claim_output`).
    `command`: write that command's manifest into the folder.
    """
    check_trial_files(((f"trial {t.name!r}", t.file) for t in experiment.trials), str(folder))
    for t in experiment.trials:  # what the reader refuses is never written (a synth with absurd noise, say)
        if t.n_samples > MAX_TRIAL_SAMPLES:
            raise InputError(
                f"{folder}: trial {t.name!r}: {t.n_samples} samples, more than the {MAX_TRIAL_SAMPLES} a trial may have; "
                "nothing written"
            )
        columns = ("angle_deg", "torque_Nm") + (("pulse_width_us",) if t.u is None else ())
        for name in columns:
            values = getattr(t, name)
            r = first_outside(name, values)  # NaN (a missing sample) is not outside
            if r is not None:
                raise InputError(
                    f"{folder}: trial {t.name!r}, sample {r}: {name} {float(values[r]):g} is {outside_text(name)}, "
                    "which no experiment file may hold; nothing written"
                )
        if t.load is not None:  # the reader's own check of the load it will read back
            validate_load(load_to_spec(t.load), _Where(str(folder)), f"trial {t.name!r}: load")
    meta = {"T_sp_s": float(experiment.T_sp_s), "trials": []}
    if experiment.angle_noise_deg is not None:
        meta["angle_noise_deg"] = float(experiment.angle_noise_deg)
    for t in experiment.trials:
        td = {"name": t.name, "protocol": t.protocol, "file": t.file}
        if t.load is not None:
            td["load"] = load_to_spec(t.load)
        if t.plant is not None:
            td["plant"] = plant_to_spec(t.plant)
        meta["trials"].append(td)
    with atomic_dir(folder, overwrite=overwrite, command=command) as tmp:
        (tmp / "experiment.json").write_text(dumps_json(meta) + "\n")
        for t in experiment.trials:
            stim_name, stim = ("u", t.u) if t.u is not None else ("pulse_width_us", t.pulse_width_us)
            cols = (t.t_s, stim, t.angle_deg, t.torque_Nm)
            lines = [f"t_s,{stim_name},angle_deg,torque_Nm"]
            lines += [",".join(_fmt(c[k]) for c in cols) for k in range(t.n_samples)]
            (tmp / t.file).write_text("\n".join(lines) + "\n")


def _shipped_folders(source: str) -> tuple[Path, Path]:
    """Where the repository folder `source` (``fits``, ``examples``) is found:
    in the installed package as ``diffmuscle/_<source>`` (the wheel's
    force-include, pyproject.toml), or in a source checkout at the
    repository's root."""
    here = Path(__file__).resolve().parent
    return here / f"_{source}", here.parent / source


def _shipped_file(source: str, filename: str, what: str) -> Path:
    folders = _shipped_folders(source)
    for folder in folders:
        p = folder / filename
        if p.is_file():
            return p
    raise InputError(f"no shipped {what} (looked in {folders[0]} and {folders[1]})")


def shipped_params_path(name: str) -> Path:
    """Path of a parameter set shipped in `fits/` (e.g. ``"cat_soleus_default"``).

    Found in the installed package (``diffmuscle/_fits``) or, in a source
    checkout, in the repository's ``fits/`` folder.
    """
    return _shipped_file("fits", f"{name}.json", f"parameter set named {name!r}")


EXAMPLE_PREFIX = "study_"  # examples/study_NAME.json is the study example NAME


def shipped_examples() -> list[str]:
    """Names of the study configs shipped in `examples/` (``study_NAME.json``
    gives ``NAME``), from the first of `_shipped_folders` that has any."""
    for folder in _shipped_folders("examples"):
        names = sorted(p.stem[len(EXAMPLE_PREFIX) :] for p in folder.glob(f"{EXAMPLE_PREFIX}*.json"))
        if names:
            return names
    return []


def shipped_example_path(name: str) -> Path:
    """Path of the shipped study config `name` (``"small"``:
    ``examples/study_small.json``), installed (``diffmuscle/_examples``) or
    in a source checkout; an `InputError` listing the names if there is none."""
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise InputError(f"no shipped example named {name!r}; examples: {', '.join(shipped_examples()) or 'none'}")
    try:
        return _shipped_file("examples", f"{EXAMPLE_PREFIX}{name}.json", f"example named {name!r}")
    except InputError as e:
        raise InputError(f"{e}; examples: {', '.join(shipped_examples()) or 'none'}") from None


def shipped_params(name: str = "cat_soleus_default") -> MuscleParams:
    """Read a shipped parameter set; see `shipped_params_path`."""
    return read_params(shipped_params_path(name))


# --------------------------------------------------------------------------- raw rig recordings

RECORDING_JSON = "recording.json"
RAW_COLUMNS = ("time_s", "angle_deg", "torque_Nm")
PULSE_COLUMNS = ("time_s", "pulse_width_us")


def _read_raw_csv(path: Path, where: str, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The columns of a raw CSV (any order, all of `columns`, no others) as
    float arrays; rows are named from 1 after the header. Values are checked
    against the limits of reading; NaN is left to the caller's checks."""
    rows = _read_csv_rows(path, "a raw recording CSV file", where)
    expected = f"expected a header {', '.join(columns)}"
    if not rows:
        raise InputError(f"{path}: empty file ({expected})")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)} ({expected})")
    unknown = [str(j + 1) for j, c in enumerate(header) if c not in columns or header.index(c) != j]
    if unknown:
        raise InputError(f"{path}: unknown or repeated column(s) at position {', '.join(unknown)} of the header ({expected})")
    body = rows[1:]
    if not body:
        raise InputError(f"{path}: no rows after the header")
    lengths = np.fromiter(map(len, body), dtype=np.int64, count=len(body))
    short = np.flatnonzero(lengths != len(header))
    if short.size:
        r = int(short[0])
        raise InputError(f"{path}: row {r + 1}: {lengths[r]} values, header has {len(header)}")
    try:
        data = np.array(body, dtype=float)
    except ValueError:
        for r, row in enumerate(body):  # only to name the bad cell
            for j, cell in enumerate(row):
                try:
                    float(cell)
                except ValueError:
                    raise InputError(f"{path}: row {r + 1}, column {header[j]}: empty or not a number") from None
        raise
    out = {c: data[:, header.index(c)] for c in columns}
    limits = {"angle_deg": MAX_ABS_ANGLE_DEG, "torque_Nm": MAX_ABS_TORQUE_NM, "time_s": 1e9}
    for c, bound in limits.items():
        if c in out:
            far = np.flatnonzero(np.abs(out[c]) > bound)  # NaN compares False: left to the caller
            if far.size:
                r = int(far[0])
                raise InputError(f"{path}: row {r + 1}, column {c}: {out[c][r]:g} is beyond +-{bound:g}")
    if "pulse_width_us" in out:
        pw, t = out["pulse_width_us"], out["time_s"]
        bad = np.flatnonzero(~np.isfinite(pw) | (pw < 0) | (pw > MAX_PULSE_WIDTH_US))
        if bad.size:
            r = int(bad[0])
            raise InputError(
                f"{path}: row {r + 1} (t = {t[r]:.6g} s), column pulse_width_us: {pw[r]:g} is not a pulse width "
                f"in [0, {MAX_PULSE_WIDTH_US:g}] us"
            )
    return out


def read_recording(folder: str | os.PathLike):
    """Read a raw rig recording folder (layout: `diffmuscle.recording`).

    **Returns:** ``(T_sp_s, raw_trials)``: the stimulus period (s) and a list
    of [`RawTrial`][diffmuscle.recording.RawTrial]. **Raises:** `InputError`
    naming the file, trial, field or row.
    """
    from .recording import RawTrial

    folder = Path(folder)
    jpath = folder / RECORDING_JSON
    d = read_json(jpath, "a recording.json file")
    w = _Where(str(jpath))
    w.obj(d, "recording", {"T_sp_s", "trials"})
    T = w.number(d, "T_sp_s", "", lo=T_SP_RANGE_S[0], hi=T_SP_RANGE_S[1], lo_open=False, hi_open=False)
    if not isinstance(d["trials"], list) or not d["trials"]:
        raise w.err("trials", "must be a non-empty list")
    raws, names, files = [], set(), TrialFiles(str(jpath))
    for i, td in enumerate(d["trials"]):
        name, field, load, plant = _trial_entry(td, i, w, names, files, frozenset({"pulses", "t0_s"}))
        t0 = w.number(td, "t0_s", field, lo=-1e9, hi=1e9) if "t0_s" in td else None
        path = check_inside(folder, td["file"], f"{jpath}: {field}.file")
        if "pulses" in td:
            files.add(f"{field} pulses", td["pulses"])
            cols = _read_raw_csv(path, f"{jpath}: {field}", RAW_COLUMNS)
            ppath = check_inside(folder, td["pulses"], f"{jpath}: {field}.pulses")
            events = _read_raw_csv(ppath, f"{jpath}: {field}.pulses", PULSE_COLUMNS)
            bad = np.flatnonzero(~np.isfinite(events["time_s"]))
            if bad.size:
                raise InputError(f"{ppath}: row {int(bad[0]) + 1}: column time_s is NaN or infinite")
            source, pulse_t, pulse_w = ppath, events["time_s"], events["pulse_width_us"]
        else:
            cols = _read_raw_csv(path, f"{jpath}: {field}", RAW_COLUMNS + ("pulse_width_us",))
            source, pulse_t, pulse_w = path, cols["time_s"], cols["pulse_width_us"]
        keep = np.flatnonzero(pulse_w > 0)
        raws.append(
            RawTrial(
                name=name,
                protocol=td["protocol"],
                file=str(path),
                time_s=cols["time_s"],
                angle_deg=cols["angle_deg"],
                torque_Nm=cols["torque_Nm"],
                pulse_time_s=pulse_t[keep],
                pulse_width_us=pulse_w[keep],
                pulse_row=keep + 1,
                pulse_file=str(source),
                load=load,
                plant=plant,
                t0_s=t0,
            )
        )
    return T, raws
