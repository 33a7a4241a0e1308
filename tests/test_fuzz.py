"""A fuzzer for the command line (issue 12, "A fuzzer in the suite").

Hypothesis strategies start from small valid inputs, mutate them, run a real
command on them and check, for every case:

1. the exit status is 0 or 2 (argparse's usage errors are 2 too; 1 is
   allowed for a fit that did not converge); a warning is one line,
   ``diffmuscle CMD: warning: ...``;
2. no traceback (in the subprocess's stderr, or an exception escaping
   `diffmuscle.cli.main` in the worker), and no text of a file outside the
   sandbox's inputs (a secret line) in stdout or stderr;
3. nothing outside ``--out`` changed: a snapshot of the whole sandbox (every
   path's kind, mode, bytes' hash, link target), taken after the inputs were
   mutated and before the command ran, is identical afterwards outside the
   output path. The sandbox holds the user's files: the inputs, a folder
   ``user/`` and a file ``notes.txt`` of the user's, and a folder
   ``outside/`` beside the working folder that trial files and links point
   into. Where the output path is not the command's to write (the user's
   folder, file or link, with or without ``--force``; another command's
   output without it; the current folder, an input, a path under a file)
   the command must exit 2 and the output path is compared too;
4. on exit 0, no NaN or infinite number in any CSV or JSON file under
   ``--out`` (nor on stdout). A study's ``results.npz`` holds NaN for
   missing values by design (its ``status`` column says why), so only CSV
   and JSON files are checked.

Inputs (`Base`): a hand-written 4-trial experiment ``tiny/`` (isometric with
pulse widths, isometric with a ``u`` column, imposed sinusoid, load trial
on the continuous plant), the full synthetic identification protocol
``full/`` (for ``fit --method classical``; made once with
`diffmuscle.protocols.identification_experiment`), ``p.json``
(`fits/cat_soleus_default.json`), ``ref.csv`` (a control reference) and
``study.json`` (a 2-trial version of `examples/study_small.json`).

Mutations (`json_mutations`, `experiment_mutations`, `csv_mutations`): JSON
values replaced by wrong types, huge, tiny, negative, NaN or infinite
numbers (also as raw literals such as ``1e400`` or a 5000-digit integer),
keys deleted, added or duplicated, values nested 33 to 5000 levels deep,
the whole document replaced; the bytes given a BOM, non-UTF-8 bytes, a NUL,
UTF-16, truncated or emptied; trial ``file`` names with ``..``, ``/``,
absolute paths, reserved names, duplicates (also by case), control
characters, symbolic links out of the folder, to a folder or dangling, a
FIFO; CSV cells removed, garbled, NaN, inf, huge, rows shuffled, dropped or
duplicated, headers renamed, dropped or added, times off the grid, a BOM,
CRLF, ``;`` separators. Flags (`FLAGS`) get odd values (``--n-sub 0``,
``--max-memory-mb nan``, ``--K -1``, ...) and ``--out`` is one of
`OUT_KINDS` (new, nested new, an empty folder, the command's own earlier
output, the user's folder or file, another command's output, a link out of
the sandbox, a dangling link, ``.``, ``..``, an input, a file inside an
input folder, a path under a file), with or without ``--force``. A quarter
of the cases that succeed run a second time on their own output (a study
resumes it).

Cases run in two ways: most through `fuzz_worker.py`, one process that runs
each case through `diffmuscle.cli.main` (JAX imported and compiled once, so
about ten times more cases per second), and some as real subprocesses
(``python -m diffmuscle``), where a traceback is the real check.

The default run (about a minute on a 2-core machine) uses small,
derandomised example counts, so CI is deterministic; ``python -m pytest
tests/test_fuzz.py -m slow`` runs many more (`SLOW_EXAMPLES`), new ones
each time (a failure prints the ``@reproduce_failure`` blob).
``DIFFMUSCLE_FUZZ_EXAMPLES=N`` overrides the slow tests' count.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import random
import re
import select
import shutil
import stat
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("fuzz_worker.py")
SECRET = "SECRET-LINE-7f3a: a file of the user that no message may quote"
CASE_TIMEOUT_S = 120  # one case; a hang is a failure
SLOW_EXAMPLES = int(os.environ.get("DIFFMUSCLE_FUZZ_EXAMPLES", "400"))

# --------------------------------------------------------------------------- the valid inputs

T_SP = 0.1
LOAD = {"C_deg_per_Nm": 200, "zeta": 1, "f_n_hz": 1, "phi_nom_deg": 85}
LOAD_FLAG = "C=200,zeta=1,f_n=1,phi_nom=85"
STUDY = {
    "model": "p.json",
    "seeds": [0],
    "draws": 1,
    "loads": {"C_deg_per_Nm": 200, "zeta": 1, "f_n_hz": 1, "phi_nom_deg": 85},
    "errors": {"a": {"uniform": [-0.2, 0.2]}, "C_p_deg_per_Nm": {"uniform": [-0.3, 0.3]}},
    "noise_deg": 0.1,
    "structure": {"plant": ["continuous"], "n_sub": [2], "model_transform": ["impulse"]},
    "controllers": [{"name": "C", "kind": "pid", "K": 0.01}],
    "references": [{"kind": "step", "N": 30, "k0": 5, "step_deg": 3}],
}


def _t(k: int) -> str:
    return repr(round(k * T_SP, 10))


def _csv(header: list[str], rows: list[list[float]]) -> str:
    lines = [",".join(header)] + [",".join(repr(float(x)) if j else _t(int(x)) for j, x in enumerate(r)) for r in rows]
    return "\n".join(lines) + "\n"


def tiny_experiment() -> dict[str, str]:
    """A small valid experiment folder, by hand: file name -> text."""
    n = 16
    M_p0, C_p = 0.034, 2000.0
    iso = [[k, 150.0 if 3 <= k < 12 else 0.0, 90.0, M_p0 - 90 / C_p + (0.1 if 4 <= k < 13 else 0.0)] for k in range(n)]
    iso_u = [[k, 0.5 if 3 <= k < 12 else 0.0, 100.0, M_p0 - 100 / C_p + (0.08 if 4 <= k < 13 else 0.0)] for k in range(n)]
    sine = []
    for k in range(n):
        ang = 105.0 + 15.0 * math.sin(2 * math.pi * 0.5 * k * T_SP)
        sine.append([k, 0.0, ang, M_p0 - ang / C_p])
    burst = [[k, 200.0 if 3 <= k < 12 else 0.0, 83.45 + (4.0 if 5 <= k < 13 else 0.0), -0.0077] for k in range(n)]
    meta = {
        "T_sp_s": T_SP,
        "trials": [
            {"name": "iso_150", "protocol": "isometric", "file": "iso_150.csv"},
            {"name": "iso_u", "protocol": "isometric", "file": "iso_u.csv"},
            {"name": "sine", "protocol": "imposed", "file": "sine.csv"},
            {
                "name": "burst",
                "protocol": "load",
                "file": "burst.csv",
                "load": dict(LOAD),
                "plant": {"kind": "continuous", "n_sub": 10},
            },
        ],
    }
    head = ["t_s", "pulse_width_us", "angle_deg", "torque_Nm"]
    return {
        "experiment.json": json.dumps(meta, indent=2) + "\n",
        "iso_150.csv": _csv(head, iso),
        "iso_u.csv": _csv(["t_s", "u", "angle_deg", "torque_Nm"], iso_u),
        "sine.csv": _csv(head, sine),
        "burst.csv": _csv(head, burst),
    }


def reference_csv() -> str:
    rows = [[k, 83.5 + (3.0 if k >= 8 else 0.0)] for k in range(30)]
    return "\n".join(["t_s,angle_deg"] + [f"{_t(k)},{a!r}" for k, a in rows]) + "\n"


@dataclass
class Base:
    """The valid inputs, written once; every case copies what it needs."""

    folder: Path
    full: Path | None = None

    def full_experiment(self) -> Path:
        if self.full is None:
            from diffmuscle.io import shipped_params, write_experiment
            from diffmuscle.protocols import identification_experiment

            path = self.folder / "full"
            write_experiment(path, identification_experiment(shipped_params()))
            self.full = path
        return self.full


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    folder = tmp_path_factory.mktemp("fuzz-base")
    (folder / "tiny").mkdir()
    for name, text in tiny_experiment().items():
        (folder / "tiny" / name).write_text(text)
    shutil.copy(ROOT / "fits" / "cat_soleus_default.json", folder / "p.json")
    (folder / "ref.csv").write_text(reference_csv())
    (folder / "study.json").write_text(json.dumps(STUDY, indent=2) + "\n")
    return Base(folder)


# --------------------------------------------------------------------------- commands, flags and outputs

# The commands fuzzed; a command's inputs are the files its mutations may target.
INPUTS = {
    "simulate": ["params", "experiment", "csv"],
    "synth": ["params"],
    "fit_classical": ["experiment", "csv"],
    "fit_gradient": ["params", "experiment", "csv"],
    "control": ["params", "plant", "reference"],
    "study": ["study", "params"],
}
COMMANDS = tuple(INPUTS)

NUMS = ["0", "-1", "1", "2", "3", "nan", "inf", "-inf", "1e308", "1e-320", "x", "", "1001", "99999999999999999999", "0.5"]
INTS = ["0", "-1", "1", "2", "1000", "1001", "nan", "x", "", "99999999999999999999"]
# input paths a flag may name instead (a later flag wins): missing, a folder, a device, a file of the user's
PATHS = [["missing.json"], ["tiny"], ["/dev/zero"], ["/dev/null"], ["../outside/secret.txt"], [""], ["notes.txt"]]
INPUT_FLAGS = {"--truth", "--params", "--experiment", "--init", "--model", "--plant", "--reference"}
FLAGS: dict[str, dict[str, list[list[str]]]] = {
    "simulate": {
        "--params": PATHS,
        "--experiment": [["../outside"], ["../outside/dir"], ["missing"], ["p.json"], ["/dev/null"], [""]],
        "--plant": [["discrete"], ["continuous"], ["bogus"]],
        "--n-sub": [[v] for v in INTS],
    },
    "synth": {
        "--noise-angle-deg": [[v] for v in NUMS],
        "--noise-torque-frac": [[v] for v in NUMS],
        "--seed": [[v] for v in INTS],
        "--n-sub": [["0"], ["1"], ["2"], ["1001"], ["nan"]],
        "--torque-source": [["plant"], ["bogus"]],
        "--truth": [*PATHS, ["cat_soleus_default"], ["paper_experiment_IV"], ["no_such_set"], ["../fits/x"]],
    },
    "fit_classical": {
        "--velocity": [["two_line"], ["bogus"]],
        "--drop-nan": [[]],
        "--init": [["p.json"], *PATHS],
    },
    "fit_gradient": {
        "--free": [["a"], ["tau_s"], ["bogus"], [""], ["a,a"], [","], ["recruitment"], ["f_angle"], ["a,bogus"]],
        "--max-iter": [["0"], ["-1"], ["1"], ["x"]],
        "--starts": [["0"], ["-1"], ["2"], ["99999999999999999999"]],
        "--angle-noise-deg": [[v] for v in ("nan", "0", "-1", "inf", "1e308", "0.1")],
        "--velocity": [["two_line"]],
        "--drop-nan": [[]],
        "--objective": [["output_error"], ["bogus"]],
        "--seed": [["-1"], ["99999999999999999999"]],
        "--init": PATHS,
    },
    "control": {
        "--controller": [["compensator"], ["combined"], ["bogus"]],
        "--load": [
            ["C=200,zeta=1,f_n=1,phi_nom=85,transform=gain_matched"],
            ["C=nan,zeta=1,f_n=1,phi_nom=85"],
            ["C=0,zeta=1,f_n=1,phi_nom=85"],
            ["C=1e-310,zeta=1,f_n=1,phi_nom=85"],
            ["C=1e308,zeta=1e308,f_n=1e308,phi_nom=1e308"],
            ["C=200,zeta=1,f_n=1"],
            ["C=200,zeta=1,f_n=1,phi_nom=85,C=300"],
            ["C=200,zeta=1,f_n=1,phi_nom=85,transform=bogus"],
            ["garbage"],
            [""],
            ["C=200,zeta=-1,f_n=1,phi_nom=85"],
            ["C=200,zeta=1,f_n=1,phi_nom=85,extra=1"],
            ["C=1e-3,zeta=1e3,f_n=1e3,phi_nom=1e4"],  # at the limits of reading
            ["C=1e6,zeta=0.01,f_n=0.01,phi_nom=-1e4"],
            ["C=400,zeta=2,f_n=4,phi_nom=85,transform=impulse"],
        ],
        "--K": [[v] for v in NUMS],
        "--overshoot": [[v] for v in ("0", "-1", "nan", "0.1", "1e308", "x")],
        "--n-sub": [[v] for v in INTS],
        "--plant-kind": [["discrete"], ["bogus"]],
        "--velocity": [["two_line"], ["dynamic"]],
        "--reference": [["missing.csv"], ["p.json"], *PATHS],
        "--model": PATHS,
        "--plant": PATHS,
    },
    "study": {
        "--max-memory-mb": [[v] for v in NUMS],
        "--chunk-size": [[v] for v in INTS],
        "--float32": [[]],
        "--restart": [[]],
    },
}

# --out, per kind: (path, created before the run by `make_sandbox`)
OUT_KINDS = (
    "new",  # a new path
    "nested",  # a new path under new folders
    "empty_dir",  # an existing empty folder
    "own",  # the command's own earlier output (marked)
    "user_dir",  # the user's folder (thesis.txt in it)
    "user_file",  # the user's file
    "other_cmd",  # another command's output
    "link_out",  # a symbolic link to a folder outside the working folder
    "dangling",  # a dangling symbolic link
    "dot",  # the current folder
    "parent",  # the folder above it
    "input",  # the command's main input (fit: a trial CSV of its experiment)
    "input2",  # another input (study: the model its config names)
    "under_file",  # a path below a file
)
# kinds a command may write to (exit 0 allowed); another command's output needs --force; what diffmuscle did
# not write (the user's folder or file, a link) is never replaced, nor the current folder, an input, a path under a file
OPEN_OUT = {"new", "nested", "empty_dir", "own"}
FORCE_OUT = {"other_cmd"}
NEVER_OUT = {"user_dir", "user_file", "link_out", "dangling", "dot", "parent", "input", "input2", "under_file"}

_CMD = {"fit_classical": "fit", "fit_gradient": "fit"}


def command_of(case: dict) -> str:
    return _CMD.get(case["cmd"], case["cmd"])


def out_path(case: dict) -> str | None:
    kind = case["out"]
    file_out = command_of(case) == "fit"
    return {
        "none": None,
        "new": "result.json" if file_out else "result",
        "nested": "new1/new2/result.json" if file_out else "new1/new2/result",
        "empty_dir": "empty",
        "own": "own.json" if file_out else "own",
        "user_dir": "user",
        "user_file": "notes.txt",
        "other_cmd": "other",
        "link_out": "link_out",
        "dangling": "dangling",
        "dot": ".",
        "parent": "..",
        "input": {
            "simulate": "tiny",
            "synth": "p.json",
            "fit_classical": "full",
            "fit_gradient": "tiny/burst.csv",
            "control": "p.json",
            "study": "study.json",
        }[case["cmd"]],
        "input2": {
            "simulate": "tiny/burst.csv",
            "synth": "p.json",
            "fit_classical": "full/experiment.json",
            "fit_gradient": "p.json",
            "control": "ref.csv",
            "study": "p.json",
        }[case["cmd"]],
        "under_file": "notes.txt/result",
    }[kind]


def argv_of(case: dict) -> list[str]:
    cmd, out = case["cmd"], out_path(case)
    if cmd == "simulate":
        argv = ["simulate", "--params", "p.json", "--experiment", "tiny"]
    elif cmd == "synth":
        argv = ["synth", "--truth", "p.json", "--quiet"]
    elif cmd == "fit_classical":
        argv = ["fit", "full", "--method", "classical", "--quiet"]
    elif cmd == "fit_gradient":
        argv = ["fit", "tiny", "--init", "p.json", "--free", "a", "--max-iter", "20", "--quiet"]
    elif cmd == "control":
        argv = ["control", "--model", "p.json", "--load", LOAD_FLAG, "--controller", "pid", "--K", "0.01"]
        argv += ["--reference", "ref.csv"]
        if "plant" in case["target"]:
            argv += ["--plant", "plant.json"]
    elif cmd == "study":
        argv = ["study", "study.json", "--no-plots", "--quiet"]
    else:
        raise AssertionError(cmd)
    for flag, values in case["flags"]:
        argv += [flag, *values]
    if out is not None:
        argv += ["--out", out]
    if case["force"]:
        argv.append("--force")
    return argv


# --------------------------------------------------------------------------- mutations

# numbers and values that inputs should refuse or survive
ODD_NUMBERS = st.one_of(
    st.sampled_from([0, -1, 1e-310, 5e-324, 1e308, -1e308, 1e300, 10**400, 2**63, -(2**63), 1e-12, 0.5, 1e4, 1e5 + 1]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
)
ODD_VALUES = st.one_of(
    ODD_NUMBERS,
    st.none(),
    st.booleans(),
    st.text(max_size=6),
    st.lists(ODD_NUMBERS, max_size=3),
    st.sampled_from([{}, [], "", "dynamic", "two_line", "piecewise", "load", "../x.csv", [[]], {"a": 1}]),
)
SCALES = [0.0, -1.0, 1e-300, 1e-12, 1e-3, 0.5, 0.999, 1.001, 2.0, 1e3, 1e12, 1e300]
EDGES = [1e-4, 10.0, 1e4, -1e4, 9999.0, -9999.0, 1e-3, 1e3, 1e5, 0.999999, 1e-9, 1000, 1, 2, 3, 0.0001]
RAW_LITERALS = ["1e400", "-1e400", "NaN", "Infinity", "-Infinity", "1" * 5000, "0x10", "+1", ".5", "1e-400", "01", "nul"]
SEL = st.integers(0, 10_000)  # picks a node, trial or row: taken modulo their count

JSON_OPS = st.one_of(
    st.fixed_dictionaries({"op": st.just("set"), "sel": SEL, "value": ODD_VALUES}),
    # numbers kept numbers but moved to the edges of what the checks allow, or beyond:
    # what gets past the checks and could still overflow a simulation
    st.fixed_dictionaries({"op": st.just("scale"), "sel": SEL, "factor": st.sampled_from(SCALES)}),
    st.fixed_dictionaries({"op": st.just("edge"), "sel": SEL, "value": st.sampled_from(EDGES)}),
    st.fixed_dictionaries({"op": st.just("delete"), "sel": SEL}),
    st.fixed_dictionaries({"op": st.just("add_key"), "sel": SEL, "key": st.sampled_from(["extra", "fit", "kind", ""])}),
    st.fixed_dictionaries({"op": st.just("dup_key"), "sel": SEL, "value": ODD_VALUES}),
    st.fixed_dictionaries({"op": st.just("nest"), "sel": SEL, "depth": st.sampled_from([33, 40, 200, 5000])}),
    st.fixed_dictionaries({"op": st.just("raw"), "sel": SEL, "text": st.sampled_from(RAW_LITERALS)}),
    st.fixed_dictionaries({"op": st.just("whole"), "value": st.sampled_from([[], 0, "x", None, [{}], True])}),
)
BYTE_OPS = st.one_of(
    st.fixed_dictionaries({"op": st.sampled_from(["bom", "empty", "utf16", "crlf"])}),
    st.fixed_dictionaries({"op": st.sampled_from(["latin1", "nul", "truncate", "invalid_utf8"]), "pos": st.integers(0, 10_000)}),
)
FILE_NAMES = [
    "../../outside/victim.csv",
    "{OUTSIDE}/victim.csv",
    "sub/x.csv",
    "..",
    ".",
    "",
    " ",
    "experiment.json",
    "EXPERIMENT.JSON",
    ".diffmuscle-output.json",
    "{OTHER}",
    "{OTHER_UPPER}",
    "a:b.csv",
    "x\x00y.csv",
    "x\ny.csv",
    "a\\b.csv",
    "n" * 300 + ".csv",
    "link_out.csv",
    "link_in.csv",
    "link_dir",
    "dangling.csv",
    "fifo.csv",
    "missing.csv",
    "ünï.csv",
]
# links made in the experiment folder: name -> target in outside/ (link_in.csv: the trial's own file)
LINKS = {"link_out.csv": "victim.csv", "link_in.csv": None, "link_dir": "dir", "dangling.csv": "nothing.csv"}
FILE_OPS = st.fixed_dictionaries({"op": st.just("file"), "sel": SEL, "name": st.sampled_from(FILE_NAMES)})

json_mutations = st.one_of(
    st.lists(JSON_OPS, min_size=1, max_size=2),
    st.tuples(st.lists(JSON_OPS, max_size=1), BYTE_OPS).map(lambda t: [*t[0], t[1]]),
)
experiment_mutations = st.one_of(json_mutations, st.lists(FILE_OPS, min_size=1, max_size=2))

CELLS = st.one_of(
    st.sampled_from(
        ["", "nan", "NaN", "inf", "-inf", "1e400", "abc", "1,5", " 1 ", "0x1", "1e308", "-1e308", "1e-310", '"', "100000.5"]
        + ["-5", "1e5", "10000.5", "-10000.5", "1" * 400, "0.5", "2", "-0.0"]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)
CSV_OPS = st.one_of(
    st.fixed_dictionaries({"op": st.just("set_cell"), "row": SEL, "col": SEL, "value": CELLS}),
    st.fixed_dictionaries({"op": st.sampled_from(["drop_cell", "add_cell"]), "row": SEL, "col": SEL}),
    st.fixed_dictionaries({"op": st.sampled_from(["shuffle", "swap", "dup_row", "drop_rows", "keep_rows"]), "row": SEL}),
    st.fixed_dictionaries(
        {
            "op": st.just("rename"),
            "col": SEL,
            "value": st.sampled_from(["u", "U", "t", "", "t_s ", "angle_deg", "pulse_width_us", "x", "torque_nm", "\ufefft_s"]),
        }
    ),
    st.fixed_dictionaries({"op": st.sampled_from(["drop_col", "add_col", "swap_cols", "time_scale", "semicolon"])}),
    st.fixed_dictionaries({"op": st.just("scale_col"), "col": SEL, "factor": st.sampled_from(SCALES)}),
    st.fixed_dictionaries({"op": st.sampled_from(["header_only", "no_header"])}),
    BYTE_OPS,
)
csv_mutations = st.tuples(SEL, st.lists(CSV_OPS, min_size=1, max_size=2))


def _nodes(doc, path=()):
    """Every node's path below the root, in document order."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield (*path, k)
            yield from _nodes(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield (*path, i)
            yield from _nodes(v, (*path, i))


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _parent(doc, path):
    for p in path[:-1]:
        doc = doc[p]
    return doc


_RAW = "__fuzz_raw_%d__"
_DUP = "__fuzz_dup_%d__"


def mutate_json(text: str, ops: list[dict]) -> bytes:
    """Apply JSON `ops` (structure first, then bytes) to the JSON `text`."""
    doc = json.loads(text)
    raws: list[str] = []
    dups: list[str] = []
    byte_ops = []
    for op in ops:
        kind = op["op"]
        if kind in ("bom", "empty", "utf16", "crlf", "latin1", "nul", "truncate", "invalid_utf8"):
            byte_ops.append(op)
            continue
        if kind == "whole":
            doc = copy.deepcopy(op["value"])
            continue
        nodes = list(_nodes(doc))
        if kind in ("scale", "edge"):  # numeric nodes only
            nodes = [p for p in nodes if _is_number(_parent(doc, p)[p[-1]])]
        if not nodes:
            continue
        path = nodes[op["sel"] % len(nodes)]
        parent = _parent(doc, path)
        key = path[-1]
        if kind == "set":
            parent[key] = copy.deepcopy(op["value"])
        elif kind == "scale":
            try:
                parent[key] = parent[key] * op["factor"]
            except OverflowError:  # an integer of 400 digits times a float
                parent[key] = math.inf
        elif kind == "edge":
            parent[key] = op["value"]
        elif kind == "delete":
            del parent[key]
        elif kind == "nest":  # written as raw text: json.dumps itself recurses
            raws.append("[" * op["depth"] + json.dumps(parent[key]) + "]" * op["depth"])
            parent[key] = _RAW % (len(raws) - 1)
        elif kind == "raw":
            parent[key] = _RAW % len(raws)
            raws.append(op["text"])
        elif kind in ("add_key", "dup_key"):
            holder = parent if isinstance(parent, dict) else None
            if isinstance(parent[key], dict):
                holder = parent[key]
            if holder is None:
                continue
            if kind == "add_key":
                holder[op["key"]] = 1
            elif holder:
                marker = _DUP % len(dups)
                dups.append(next(iter(holder)))
                holder[marker] = copy.deepcopy(op["value"])
    out = json.dumps(doc, indent=1, allow_nan=True)
    for i, raw in enumerate(raws):
        out = out.replace(json.dumps(_RAW % i), raw)
    for i, k in enumerate(dups):
        out = out.replace(json.dumps(_DUP % i), json.dumps(k))
    return apply_byte_ops(out.encode(), byte_ops)


def apply_byte_ops(data: bytes, ops: list[dict]) -> bytes:
    for op in ops:
        kind = op["op"]
        pos = op.get("pos", 0) % (len(data) + 1)
        if kind == "bom":
            data = b"\xef\xbb\xbf" + data
        elif kind == "empty":
            data = b""
        elif kind == "utf16":
            data = data.decode("utf-8", "replace").encode("utf-16")
        elif kind == "crlf":
            data = data.replace(b"\n", b"\r\n")
        elif kind == "latin1":
            data = data[:pos] + "é".encode("latin-1") + data[pos:]
        elif kind == "invalid_utf8":
            data = data[:pos] + b"\xff\xfe\xc3" + data[pos:]
        elif kind == "nul":
            data = data[:pos] + b"\x00" + data[pos:]
        elif kind == "truncate":
            data = data[:pos]
    return data


def mutate_csv(text: str, ops: list[dict]) -> bytes:
    rows = [line.split(",") for line in text.splitlines()]
    byte_ops, sep = [], ","
    for op in ops:
        kind = op["op"]
        if kind in ("bom", "empty", "utf16", "crlf", "latin1", "nul", "truncate", "invalid_utf8"):
            byte_ops.append(op)
            continue
        body = rows[1:]
        if kind in ("set_cell", "drop_cell", "add_cell") and rows:
            r = rows[op["row"] % len(rows)]
            c = op["col"] % (len(r) + 1)
            if kind == "set_cell" and c < len(r):
                r[c] = op["value"]
            elif kind == "drop_cell" and c < len(r):
                del r[c]
            elif kind == "add_cell":
                r.insert(c, "1.0")
        elif kind == "shuffle":
            random.Random(op["row"]).shuffle(body)
            rows[1:] = body
        elif kind == "swap" and len(body) > 1:
            i = op["row"] % len(body)
            j = (i + 1) % len(body)
            body[i], body[j] = body[j], body[i]
            rows[1:] = body
        elif kind == "dup_row" and body:
            i = op["row"] % len(body)
            rows.insert(i + 1, list(body[i]))
        elif kind == "drop_rows":
            rows = rows[: 1 + op["row"] % (len(body) + 1)]
        elif kind == "keep_rows":
            rows = rows[:1] + body[op["row"] % (len(body) + 1) :]
        elif kind == "rename" and rows:
            rows[0][op["col"] % len(rows[0])] = op["value"]
        elif kind == "drop_col":
            rows = [r[:-1] for r in rows]
        elif kind == "add_col":
            rows = [r + (["extra"] if i == 0 else ["1.0"]) for i, r in enumerate(rows)]
        elif kind == "swap_cols":
            rows = [[r[1], r[0], *r[2:]] if len(r) > 1 else r for r in rows]
        elif kind == "time_scale":
            for r in rows[1:]:
                try:
                    r[0] = repr(float(r[0]) * 2)
                except ValueError:
                    pass
        elif kind == "scale_col" and rows:
            c = op["col"] % len(rows[0])
            for r in rows[1:]:
                try:
                    r[c] = repr(float(r[c]) * op["factor"])
                except (ValueError, IndexError):
                    pass
        elif kind == "semicolon":
            sep = ";"
        elif kind == "header_only":
            rows = rows[:1]
        elif kind == "no_header":
            rows = rows[1:]
    data = ("\n".join(sep.join(r) for r in rows) + "\n").encode()
    return apply_byte_ops(data, byte_ops)


# --------------------------------------------------------------------------- the sandbox


def make_sandbox(base: Base, case: dict, root: Path) -> Path:
    """Write the case's sandbox under `root`; returns the working folder."""
    work, outside = root / "work", root / "outside"
    outside.mkdir()
    (outside / "victim.csv").write_text(tiny_experiment()["iso_150.csv"])
    (outside / "secret.txt").write_text(SECRET + "\n")
    (outside / "dir").mkdir()
    (outside / "dir" / "keep.txt").write_text(SECRET + "\n")
    work.mkdir()
    shutil.copytree(base.folder / "tiny", work / "tiny")
    if case["cmd"] == "fit_classical":
        shutil.copytree(base.full_experiment(), work / "full")
    for name in ("p.json", "ref.csv", "study.json"):
        shutil.copy(base.folder / name, work / name)
    shutil.copy(work / "p.json", work / "plant.json")
    (work / "user").mkdir()
    (work / "user" / "thesis.txt").write_text("four years of work\n")
    (work / "notes.txt").write_text("my notes\n")
    cmd = command_of(case)
    kind = case["out"]
    if kind == "empty_dir":
        (work / "empty").mkdir()
    elif kind == "own" and cmd == "fit":
        d = json.loads((work / "p.json").read_text())
        d["fit"] = {"method": "classical", "loss": 0.0, "iterations": 0, "converged": True}
        (work / "own.json").write_text(json.dumps(d))
    elif kind in ("own", "other_cmd"):
        folder = work / ("own" if kind == "own" else "other")
        folder.mkdir()
        mark = {"command": cmd if kind == "own" else ("synth" if cmd != "synth" else "simulate"), "version": "0.1.0"}
        mark["files"] = ["old.txt"]  # what it wrote (a study's own folder lists none: filled in place)
        (folder / ".diffmuscle-output.json").write_text(json.dumps(mark))
        (folder / "old.txt").write_text("an old output\n")
    elif kind == "link_out":
        os.symlink(outside / "dir", work / "link_out")
    elif kind == "dangling":
        os.symlink(outside / "nothing", work / "dangling")
    apply_mutation(case, work, outside)
    return work


def apply_mutation(case: dict, work: Path, outside: Path) -> None:
    target, muts = case["target"], case["mutation"]
    exp = work / ("full" if case["cmd"] == "fit_classical" else "tiny")
    if target == "none":
        return
    if target in ("params", "plant", "study"):
        path = work / {"params": "p.json", "plant": "plant.json", "study": "study.json"}[target]
        path.write_bytes(mutate_json(path.read_text(), muts))
    elif target == "reference":
        path = work / "ref.csv"
        path.write_bytes(mutate_csv(path.read_text(), muts))
    elif target == "csv":
        sel, ops = muts
        meta = json.loads((exp / "experiment.json").read_text())
        trial = meta["trials"][sel % len(meta["trials"])]
        path = exp / trial["file"]
        path.write_bytes(mutate_csv(path.read_text(), ops))
    elif target == "experiment":
        jpath = exp / "experiment.json"
        if muts and muts[0]["op"] == "file":
            meta = json.loads(jpath.read_text())
            trials = meta["trials"]
            files = [t["file"] for t in trials]  # the valid files, before any op
            for op in muts:
                i = op["sel"] % len(trials)
                own, other = exp / files[i], files[(i + 1) % len(trials)]
                name = op["name"].replace("{OUTSIDE}", str(outside)).replace("{OTHER_UPPER}", other.upper())
                name = name.replace("{OTHER}", other)
                made = exp / name
                if name in ("sub/x.csv", "ünï.csv") and not os.path.lexists(made):
                    made.parent.mkdir(exist_ok=True)
                    shutil.copy(own, made)
                elif name in LINKS and not os.path.lexists(made):
                    target = {**LINKS, "link_in.csv": own.resolve()}[name]
                    os.symlink(outside / target if isinstance(target, str) else target, made)
                elif name == "fifo.csv" and not os.path.lexists(made):
                    os.mkfifo(made)
                trials[i]["file"] = name
            jpath.write_text(json.dumps(meta, indent=1))
        else:
            jpath.write_bytes(mutate_json(jpath.read_text(), muts))
    else:
        raise AssertionError(target)


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under `root` (links not followed): kind, mode, content hash."""
    snap = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = os.path.join(dirpath, name)
            info = os.lstat(p)
            rel = os.path.relpath(p, root)
            mode = stat.S_IMODE(info.st_mode)
            if stat.S_ISLNK(info.st_mode):
                snap[rel] = ("link", os.readlink(p))
            elif stat.S_ISREG(info.st_mode):
                with open(p, "rb") as f:
                    snap[rel] = ("file", mode, hashlib.sha256(f.read()).hexdigest())
            elif stat.S_ISDIR(info.st_mode):
                snap[rel] = ("dir", mode)
            else:
                snap[rel] = ("other", stat.S_IFMT(info.st_mode), mode)
    return snap


def written_region(root: Path, work: Path, out: str) -> str:
    """The path, relative to `root`, that the command may change: `out`, or
    the topmost of its folders that did not exist before the run."""
    path = Path(os.path.normpath(work / out))
    top = path
    while not os.path.lexists(top.parent) and top.parent != top:
        top = top.parent
    return os.path.relpath(top, root)


def _outside(snap: dict, region: str | None) -> dict:
    if region is None:
        return snap
    return {k: v for k, v in snap.items() if k != region and not k.startswith(region + os.sep)}


# --------------------------------------------------------------------------- the checks

_NON_FINITE = re.compile(r"(?<![A-Za-z_])(nan|-?inf(inity)?)(?![A-Za-z_])", re.IGNORECASE)


def _finite_json(x, where: str) -> None:
    if isinstance(x, float):
        assert math.isfinite(x), f"{where}: non-finite number {x}"
    elif isinstance(x, dict):
        for k, v in x.items():
            _finite_json(v, f"{where}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            _finite_json(v, f"{where}[{i}]")


def _reject_constant(name):
    raise AssertionError(f"JSON constant {name}")


def check_finite_file(path: Path) -> None:
    """No NaN or infinite number in a CSV or JSON result file."""
    text = path.read_text()
    if path.suffix == ".json":
        _finite_json(json.loads(text, parse_constant=_reject_constant), str(path))
    elif path.suffix == ".csv":
        for i, line in enumerate(text.splitlines()):
            for cell in line.split(","):
                try:
                    x = float(cell)
                except ValueError:
                    continue
                assert math.isfinite(x), f"{path}: line {i + 1}: non-finite cell {cell!r}"


def _fit_block(path: Path) -> dict:
    """The ``fit`` block of a parameter file that fit wrote ({} if none)."""
    try:
        block = json.loads(path.read_text()).get("fit")
    except (OSError, ValueError, AttributeError):
        return {}
    return block if isinstance(block, dict) else {}


def check_case(case: dict, root: Path, work: Path, before: dict, region: str | None, result: dict) -> None:
    """The module docstring's checks; `region` is `written_region` before
    the run (None: the command may change nothing)."""
    rc, stdout, stderr = result["rc"], result["stdout"], result["stderr"]
    shown = f"case {case}\nargv {argv_of(case)}\nrc {rc}\nstdout {stdout[-2000:]}\nstderr {stderr[-4000:]}"
    assert result.get("traceback") is None, f"{shown}\nexception escaped main:\n{result['traceback']}"
    assert "Traceback" not in stderr, shown
    # fit exits 1 when the gradient fit did not converge (or diverged: the start is returned); its
    # result is written, with converged false (README, "The command line")
    unconverged = rc == 1 and command_of(case) == "fit" and _fit_block(work / out_path(case)).get("converged") is False
    assert rc in (0, 2) or unconverged, shown
    assert SECRET not in stdout and SECRET not in stderr, f"{shown}\na message quotes a file's text"
    if rc == 2:
        assert "error" in stderr, f"{shown}\nexit 2 without an error message"
    prefix = f"diffmuscle {command_of(case)}: warning: "
    for line in stderr.splitlines():  # one line each, with the command's prefix (no Python source echo)
        if "warning" in line.lower():
            assert line.startswith(prefix), f"{shown}\na warning without the prefix {prefix!r}: {line!r}"
    out = out_path(case)
    kind = case["out"]
    if out is not None and region is None:
        assert rc == 2, f"{shown}\n--out {out} ({kind}, force {case['force']}) must be refused"
    after = snapshot(root)
    a, b = _outside(before, region), _outside(after, region)
    if a != b:
        changed = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        raise AssertionError(f"{shown}\nchanged outside --out: {changed[:20]}")
    if rc == 0 or unconverged:
        assert not _NON_FINITE.search(stdout), f"{shown}\nnon-finite number on stdout"
        if out is not None:
            target = work / out
            assert target.exists(), f"{shown}\nexit 0 but no output at {out}"
            files = [target] if target.is_file() else [p for p in target.rglob("*") if p.is_file()]
            for p in files:
                if p.suffix in (".csv", ".json"):
                    check_finite_file(p)


# --------------------------------------------------------------------------- running cases


class Worker:
    """`fuzz_worker.py` in a subprocess: runs cases through `cli.main`."""

    def __init__(self):
        self.log = tempfile.TemporaryFile()
        self.proc = None

    def _start(self):
        self.proc = subprocess.Popen(
            [sys.executable, str(WORKER)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            env=subprocess_env(),
            text=True,
        )
        self._read(CASE_TIMEOUT_S)

    def _read(self, timeout: float) -> dict:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.close()
            self.log.seek(0)
            tail = self.log.read()[-4000:].decode(errors="replace")
            raise AssertionError(f"the fuzz worker died or hung (timeout {timeout} s); its stderr:\n{tail}")
        return json.loads(line)

    def run(self, argv: list[str], cwd: Path) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        self.proc.stdin.write(json.dumps({"argv": argv, "cwd": str(cwd)}) + "\n")
        self.proc.stdin.flush()
        return self._read(CASE_TIMEOUT_S)

    def close(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc.stdin.close()
            self.proc.stdout.close()
            self.proc = None


def subprocess_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.pop("DIFFMUSCLE_DEBUG", None)
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def run_subprocess(argv: list[str], cwd: Path) -> dict:
    try:
        p = subprocess.run(
            [sys.executable, "-m", "diffmuscle", *argv],
            cwd=cwd,
            env=subprocess_env(),
            capture_output=True,
            timeout=CASE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as e:
        raise AssertionError(f"{argv}: no answer within {CASE_TIMEOUT_S} s") from e
    return {"rc": p.returncode, "stdout": p.stdout.decode(errors="replace"), "stderr": p.stderr.decode(errors="replace")}


@pytest.fixture(scope="module")
def worker():
    w = Worker()
    yield w
    w.close()
    w.log.close()


def run_case(base: Base, case: dict, runner) -> dict:
    """Build the sandbox, run the case, check it; returns the result."""
    root = Path(tempfile.mkdtemp(prefix="fuzz-case-", dir=base.folder.parent))  # in pytest's tmp tree
    try:
        work = make_sandbox(base, case, root)
        before = snapshot(root)
        out, kind = out_path(case), case["out"]
        may_write = out is not None and (kind in OPEN_OUT or (case["force"] and kind in FORCE_OUT))
        region = written_region(root, work, out) if may_write else None
        result = runner(argv_of(case), work)
        if currently_in_test_context():  # a @given test: count the exits (--hypothesis-show-statistics)
            event(f"{case['cmd']}: exit {result['rc']}")
            generic = re.search(r"error: (\w+(Error|Exception)): ", result["stderr"])
            if generic:  # allowed (one line, exit 2), but a library error that names no file, field or option
                event(f"{case['cmd']}: a library {generic.group(1)} reached the command line")
        check_case(case, root, work, before, region, result)
        if case.get("twice") and result["rc"] == 0 and out is not None:
            # the same command again: its output is now its own earlier output, which it may replace
            before = snapshot(root)
            result = runner(argv_of(case), work)
            check_case(case, root, work, before, region, result)
        return result
    finally:
        _rmtree(root)


def _rmtree(root: Path) -> None:
    for dirpath, dirnames, _ in os.walk(root):  # a case may leave a folder unreadable
        for d in dirnames:
            p = os.path.join(dirpath, d)
            if not os.path.islink(p):
                os.chmod(p, 0o700)
    shutil.rmtree(root, ignore_errors=True)


# --------------------------------------------------------------------------- strategies of cases


@st.composite
def cases(draw, commands=COMMANDS):
    # about half the cases leave the inputs, or the output path, valid: the
    # command then gets past its checks and runs, and its outputs are checked
    cmd = draw(st.sampled_from(commands))
    target = draw(st.one_of(st.just("none"), st.sampled_from(INPUTS[cmd])))
    if target == "experiment":
        mutation = draw(experiment_mutations)
    elif target in ("csv",):
        mutation = list(draw(csv_mutations))
    elif target == "reference":
        mutation = draw(st.lists(CSV_OPS, min_size=1, max_size=2))
    elif target == "none":
        mutation = None
    else:
        mutation = draw(json_mutations)
    names = draw(st.one_of(st.just([]), st.lists(st.sampled_from(sorted(FLAGS[cmd])), min_size=1, max_size=2, unique=True)))
    flags = [(name, draw(st.sampled_from(FLAGS[cmd][name]))) for name in names]
    outs = OUT_KINDS + (("none",) if cmd == "control" else ())
    out = draw(st.one_of(st.just("new"), st.sampled_from(outs)))
    if out in ("input", "input2"):  # a flag naming another input would make the path a mere user's file
        flags = [f for f in flags if f[0] not in INPUT_FLAGS]
    force = draw(st.booleans())
    c = {"cmd": cmd, "target": target, "mutation": mutation, "flags": flags, "out": out, "force": force}
    if draw(st.integers(0, 3)) == 0:  # run it again on its own output (a study resumes it)
        c["twice"] = True
    return c


def case(cmd, target="none", mutation=None, flags=(), out="new", force=False) -> dict:
    """An explicit case (for @example and the regression tests)."""
    return {"cmd": cmd, "target": target, "mutation": mutation, "flags": list(flags), "out": out, "force": force}


FAST = settings(
    max_examples=16,  # the default run stays near half a minute; -m slow runs hundreds
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
    print_blob=True,
    database=None,
    phases=[Phase.explicit, Phase.generate, Phase.shrink],  # no explain phase: it reruns failing cases for minutes
)


# --------------------------------------------------------------------------- the tests


@FAST
@given(c=cases())
@example(c=case("simulate", "experiment", [{"op": "file", "sel": 0, "name": "../../outside/victim.csv"}]))
@example(c=case("simulate", out="user_dir"))
@example(c=case("control", out="user_file", force=True))
@example(c=case("simulate", out="user_dir", force=True))  # --force replaced the user's folder before 2026-12-24
@example(c=case("study", out="user_file", force=True))  # and study deleted the user's file up front
@example(c=case("synth", out="other_cmd", force=True))
@example(c=case("study", flags=[("--max-memory-mb", ["nan"])]))
@example(c=case("fit_gradient", "params", [{"op": "set", "sel": 1, "value": 1e-310}]))  # a = 1e-310: diverges, exit 1
def test_fuzz_in_process(base, worker, c):
    run_case(base, c, worker.run)


@settings(FAST, max_examples=3)
@given(c=cases(commands=("simulate", "fit_gradient", "control", "study")))
@example(c=case("simulate", "params", [{"op": "nest", "sel": 0, "depth": 5000}], out="dot"))
def test_fuzz_subprocess(base, c):
    run_case(base, c, run_subprocess)


# The long runs draw new cases each time (a failure prints the blob that reproduces it).
@pytest.mark.slow
@settings(FAST, max_examples=SLOW_EXAMPLES, derandomize=False)
@given(c=cases())
def test_fuzz_in_process_long(base, worker, c):
    run_case(base, c, worker.run)


@pytest.mark.slow
@settings(FAST, max_examples=max(10, SLOW_EXAMPLES // 10), derandomize=False)
@given(c=cases())
def test_fuzz_subprocess_long(base, c):
    run_case(base, c, run_subprocess)


# --------------------------------------------------------------------------- regressions the fuzzer found


def test_fit_max_iter_below_one_is_refused(base, worker):
    """``fit --max-iter 0`` (or -1) took no step, wrote its start as the
    result and exited 1 ("not converged"); now exit 2 before any fit."""
    for value in ("0", "-1"):
        c = case("fit_gradient", flags=[("--max-iter", [value])])
        result = run_case(base, c, worker.run)
        assert result["rc"] == 2 and "--max-iter must be >= 1" in result["stderr"], result


@pytest.mark.parametrize("cmd, out", [("fit_gradient", "input"), ("fit_classical", "input2"), ("simulate", "input2")])
def test_force_never_replaces_a_trial_file(base, worker, cmd, out):
    """``fit tiny --out tiny/burst.csv --force`` replaced a trial CSV of the
    experiment it read with the fit (the rule refused only a path that is or
    contains an input, not a file inside an input folder). A trial CSV is
    the user's file, which diffmuscle never replaces."""
    result = run_case(base, case(cmd, out=out, force=True), worker.run)
    assert result["rc"] == 2, result
    assert "inside the input folder" in result["stderr"] or "never replaces what it did not create" in result["stderr"], result


def test_force_never_replaces_the_study_model(base, worker):
    """``study study.json --out p.json --force``, p.json the model the config
    names, replaced the user's parameter file by the study's folder: only
    the config was passed to the output rule as an input."""
    result = run_case(base, case("study", out="input2", force=True), worker.run)
    assert result["rc"] == 2 and "is the input" in result["stderr"], result


def test_fit_huge_starts_is_refused(base, worker):
    """``fit --starts 99999999999999999999`` ran one whole fit per start,
    for ever (the worker's case timed out); now exit 2 naming the bound."""
    c = case("fit_gradient", flags=[("--starts", ["99999999999999999999"])])
    result = run_case(base, c, worker.run)
    assert result["rc"] == 2 and "--starts must be from 1 to 1000" in result["stderr"], result


@pytest.mark.parametrize(
    "key, value, named",
    [
        (("draws",), 10**30, "draws:"),
        (("draws",), 10**9, "draws:"),
        (("seeds",), [10**30], "seeds:"),
        (("seeds",), [2**40], "seeds:"),  # would wrap around as the uint32 noise key
        (("noise_deg",), 10**400, "noise_deg:"),
        (("structure", "n_sub"), [10**30], "structure.n_sub:"),
        (("references", 0, "N"), 10**30, "references[0].N:"),
        (("references", 0, "step_deg"), 1e308, "references[0].step_deg:"),
        (("loads", "C_deg_per_Nm"), {"linspace": [100, 200, 1e300]}, "loads.C_deg_per_Nm.linspace:"),
        (("controllers", 0, "K"), 10**400, "controllers[0].K:"),
        (("errors", "a", "uniform"), [-(10**400), 0.1], "errors.a.uniform:"),
    ],
)
def test_study_config_sizes_name_the_key(tmp_path, key, value, named):
    """A study config's huge integers and sizes were an OverflowError or a
    NumPy ValueError ("Maximum allowed dimension exceeded") without the key;
    `parse_config` now bounds them and names the key."""
    from diffmuscle.io import InputError
    from diffmuscle.study import parse_config

    shutil.copy(ROOT / "fits" / "cat_soleus_default.json", tmp_path / "p.json")
    d = copy.deepcopy(STUDY)
    _parent(d, key)[key[-1]] = value
    with pytest.raises(InputError, match=re.escape(named)) as e:
        parse_config(d, "study.json", tmp_path)
    assert len(str(e.value)) < 400  # a 400-digit number is shortened


def test_study_size_is_bounded(tmp_path):
    from diffmuscle.io import InputError
    from diffmuscle.study import MAX_TRIALS, parse_config

    shutil.copy(ROOT / "fits" / "cat_soleus_default.json", tmp_path / "p.json")
    d = copy.deepcopy(STUDY)
    d["draws"] = 10**6
    d["loads"]["C_deg_per_Nm"] = {"linspace": [100, 400, 11]}
    with pytest.raises(InputError, match=f"more than the {MAX_TRIALS} allowed"):
        parse_config(d, "study.json", tmp_path)


def test_study_huge_draws_through_the_command(base, worker):
    mutation = [{"op": "raw", "sel": 3, "text": "1" * 40}]  # node 3 is "draws"
    result = run_case(base, case("study", "study", mutation), worker.run)
    assert result["rc"] == 2 and "draws: must be an integer from 1 to" in result["stderr"], result


def test_fit_warnings_carry_the_command_prefix(base, worker):
    """The fit's own warnings printed ``warning: ...`` without ``diffmuscle
    fit:`` (issue 12's leftover); `check_case` now checks every warning line."""
    result = run_case(base, case("fit_gradient", flags=[("--free", ["h2_s_per_deg"])]), worker.run)
    assert "diffmuscle fit: warning: parameter h2_s_per_deg is not identifiable" in result["stderr"], result


@pytest.mark.parametrize("cmd", ["synth", "fit_gradient"])
def test_negative_seed_names_the_option(base, worker, cmd):
    """``--seed -1`` ended in numpy's "ValueError: expected non-negative
    integer" (synth: blamed on the truth file); now the option is named."""
    result = run_case(base, case(cmd, flags=[("--seed", ["-1"])]), worker.run)
    assert result["rc"] == 2 and "--seed must be an integer >= 0" in result["stderr"], result


def test_study_huge_memory_bound_runs(base, worker):
    """``study --max-memory-mb 1e308`` (finite, > 0, so allowed) overflowed
    to inf in `chunk_rows_for_memory` and ended in "ValueError: cannot
    convert float NaN to integer"; a chunk is now at most `MAX_TRIALS` rows."""
    result = run_case(base, case("study", flags=[("--max-memory-mb", ["1e308"])]), worker.run)
    assert result["rc"] == 0, result
