"""Where a command may write, and how: the output rule (no JAX in here).

**The rule.** diffmuscle never deletes or replaces a path it did not
create. A command's output path (``--out``) is one of:
- new: absent, or an empty folder;
- the same command's own earlier output: a folder holding the manifest
  `MANIFEST_NAME` (``.diffmuscle-output.json``, a JSON object
  ``{"command": "synth", "version": "0.1.0", "files": [...]}``) that names
  this command, or, for ``fit``, whose output is one file, a parameter JSON
  whose ``"fit"`` block has ``"method": "gradient"`` or ``"classical"``
  (what ``diffmuscle fit`` writes; the file's own content is its mark);
- with `force` (``--force``), another command's output, marked the same way.

A folder is replaced whole, so it may hold nothing that its manifest's
``"files"`` (every path the command wrote there) does not list: a file
that the user added to an output folder, or another command's output
written inside it (``fit --out exp/fit.json`` in synth's folder), is
refused, named, even with `force`. A folder whose manifest lists no files
(``study``'s, which a run fills in place, or an output of diffmuscle before
0.1.0's file lists) is replaced by nothing but its own command resuming it.
Anything else (a folder or file that diffmuscle did not write, a symbolic
link) is refused, whatever `force` says. `claim_output` refuses with an
`InputError` (the CLI's exit 2) before the command computes anything.

Never, even with `force`: the current folder or a folder that contains it
(replacing it is impossible: EBUSY), a path that is or contains one of
the command's inputs, an existing path inside an input folder (a trial file
of the experiment read, say) that is not the command's own output, or a
folder where one file is to be written. The nearest existing folder on the path must be a
folder that entries can be created in (tried, `probe_folder`: as root, `os.access` passes in
/proc), and each name still to be made must fit the file system's name length (`name_max`),
the last one with the `TEMP_NAME_EXTRA` bytes of its temporary.

**Writes** are atomic: `atomic_file` writes a temporary file in the same
folder and renames it; `atomic_dir` builds a temporary sibling folder, adds
the manifest, and renames it into place (an existing folder is moved aside
first and deleted only once the new one is in place). A failure leaves the
old output untouched and no temporary file or folder behind.

**Trial files** of an experiment folder follow `check_trial_file` (a plain
file name, no folder part) and `TrialFiles` / `check_trial_files` (unique,
also ignoring case); `check_inside` refuses a symbolic link that leads out of the folder.
Messages name the path and say what was expected; they never show what is
inside a file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from .errors import InputError

__all__ = [
    "InputError",
    "MANIFEST_NAME",
    "RESERVED_NAMES",
    "Output",
    "claim_output",
    "probe_folder",
    "name_max",
    "TEMP_NAME_EXTRA",
    "manifest",
    "read_manifest",
    "entries",
    "atomic_file",
    "atomic_dir",
    "check_trial_file",
    "check_trial_files",
    "TrialFiles",
    "check_inside",
    "add_force",
    "FORCE_HELP",
    "FIGURE_FORMATS",
    "figure_formats",
    "add_format_argument",
]

MANIFEST_NAME = ".diffmuscle-output.json"
# An experiment folder's own files, which no trial may name (compared ignoring case).
RESERVED_NAMES = ("experiment.json", MANIFEST_NAME)
_MAX_NAME_BYTES = 255  # the usual file-name limit (ext4, APFS, NTFS)
# What an atomic write's temporary adds to the final name: ".NAME." + tempfile's 8 random
# characters + ".tmp" (".old" for a folder moved aside): `atomic_file`, `atomic_dir`, `_swap_in`.
TEMP_NAME_EXTRA = 2 + 8 + 4
_MAX_MARK_BYTES = 1 << 24  # a mark (manifest or fit file) larger than 16 MiB is not one of ours
_FIT_METHODS = ("gradient", "classical")


# --------------------------------------------------------------------------- the manifest


def manifest(command: str, files: Iterable[str] | None = None) -> dict:
    """The manifest of `command`'s output: ``{"command": .., "version": ..}``
    and, for a folder written whole, ``"files"``: the sorted relative paths
    (POSIX) of everything the command wrote there (`entries`)."""
    from . import __version__  # late: the package's __init__ may still be running

    out = {"command": command, "version": __version__}
    if files is not None:
        out["files"] = sorted(files)
    return out


def entries(folder: str | os.PathLike) -> set[str]:
    """The relative paths (POSIX) of every file, folder and link under
    `folder`, the manifest excepted; links are not followed."""
    folder = Path(folder)
    out = set()
    for root, dirs, files in os.walk(folder):  # a link to a folder is listed in `dirs` and not walked
        for name in dirs + files:
            rel = (Path(root) / name).relative_to(folder).as_posix()
            if rel != MANIFEST_NAME:
                out.add(rel)
    return out


def _unlisted(folder: Path, m: dict) -> list[str] | None:
    """What `folder` holds that its manifest `m` does not list (sorted), or
    None where the manifest lists no files."""
    files = m.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    listed = set(files)
    return sorted(e for e in entries(folder) if e not in listed)


def _small_json(path: Path) -> object | None:
    """The JSON in a regular, not-linked file of at most 16 MiB, or None."""
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > _MAX_MARK_BYTES:
            return None
        return json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None


def read_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest in `folder` (an object with a string ``command``), or
    None if there is none or it is not one diffmuscle wrote."""
    d = _small_json(Path(folder) / MANIFEST_NAME)
    if isinstance(d, dict) and isinstance(d.get("command"), str):
        return d
    return None


def _is_fit_file(path: Path) -> bool:
    """Whether `path` is a parameter file written by ``diffmuscle fit``."""
    d = _small_json(path)
    return isinstance(d, dict) and isinstance(d.get("fit"), dict) and d["fit"].get("method") in _FIT_METHODS


# Commands whose output is one file, and how each recognises its own earlier output.
_FILE_MARKS = {"fit": _is_fit_file}


# --------------------------------------------------------------------------- atomic writes


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _is_cwd_or_above(path: Path) -> bool:
    """Whether `path` is the current folder or one that contains it."""
    real, cwd = path.resolve(), Path.cwd().resolve()
    return real == cwd or real in cwd.parents


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it to `path` on success.

    On an exception the temporary file is deleted and `path` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; give it the usual mode
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = True, command: str | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; move it to `path` on success.

    `command`: write its manifest (`MANIFEST_NAME`) into the folder. An
    existing `path` (folder, file or link) is refused unless `overwrite`;
    it is replaced only once the new folder is complete, and on any failure
    it is left in place. Which existing paths a command may replace is
    `claim_output`'s business; this only refuses the current folder and its
    parents, which cannot be replaced.
    """
    path = Path(os.path.abspath(path))  # "." and ".." resolved, links kept
    exists = os.path.lexists(path)
    if exists and not overwrite:
        raise InputError(f"{path}: exists")
    if _is_cwd_or_above(path):
        raise InputError(f"{path}: is the current folder or contains it, and cannot be replaced; choose a new folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if command is not None:
            (tmp / MANIFEST_NAME).write_text(json.dumps(manifest(command, entries(tmp))) + "\n")
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700; give it the usual mode
        if os.path.lexists(path):
            _swap_in(tmp, path)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def _swap_in(new: Path, path: Path) -> None:
    """Replace `path` by the folder `new`: move the old one aside, move the
    new one in, delete the old one; on a failure put the old one back."""
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    try:
        try:
            os.replace(path, old / "x")
        except OSError as e:
            raise InputError(f"{path}: cannot be replaced ({e.strerror}); nothing written") from None
        try:
            os.replace(new, path)
        except BaseException:
            os.replace(old / "x", path)
            raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


# --------------------------------------------------------------------------- claiming an output path


@dataclasses.dataclass(frozen=True)
class Output:
    """An output path that `claim_output` allowed `command` to write.

    `path`: absolute (links not followed). `kind`: ``"folder"`` or
    ``"file"``. `replaces`: what is there now and will be replaced
    (``None`` if the path is new). `other`: it is another command's output
    (`force` let it be replaced).
    """

    path: Path
    command: str
    kind: str
    replaces: str | None
    other: bool = False

    def folder(self) -> contextlib.AbstractContextManager[Path]:
        """`atomic_dir` for this folder, with the command's manifest."""
        return atomic_dir(self.path, overwrite=True, command=self.command)

    def mark(self) -> Path:
        """Make the folder and write the manifest now, for a command that
        fills its folder in place over a long run (``study``), so that a rerun
        after a crash finds its own output. Another command's output that
        `claim_output` was told (force) to replace, and found to hold only
        what that command wrote, is deleted first. **Returns:** the folder."""
        if self.other:
            if self.path.is_dir() and not self.path.is_symlink():
                shutil.rmtree(self.path)
            else:
                self.path.unlink()
        self.path.mkdir(parents=True, exist_ok=True)
        if (read_manifest(self.path) or {}).get("command") != self.command:
            with atomic_file(self.path / MANIFEST_NAME) as tmp:
                tmp.write_text(json.dumps(manifest(self.command)) + "\n")
        return self.path


def name_max(folder: str | os.PathLike) -> int:
    """The longest file name (bytes) the file system of the existing
    `folder` allows (``os.pathconf``'s ``PC_NAME_MAX``; 255 where it does
    not say, or on Windows)."""
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (AttributeError, ValueError, OSError):
        return _MAX_NAME_BYTES


def probe_folder(folder: str | os.PathLike, name: str = "probe", kind: str = "folder") -> str | None:
    """Whether entries can be created in the existing `folder`, found by
    trying: create a temporary named as an atomic write's temporary of
    `name` would be (``.NAME.XXXXXXXX.tmp``, `TEMP_NAME_EXTRA` bytes longer;
    a folder, or a file if `kind` is ``"file"``), then remove it, and only
    it. `os.access` alone passes for root where nothing can be made (/proc,
    /sys), and knows nothing of name lengths.

    **Returns:** None if it could, else the reason (the OS's words)."""
    try:
        if kind == "file":
            fd, probe = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
            os.close(fd)
            os.unlink(probe)
        else:
            os.rmdir(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=folder))
    except OSError as e:
        return e.strerror or str(e)
    return None


def _writable_folder(path: Path, label: str, kind: str = "folder") -> None:
    """Refuse (`InputError` naming `label`), before anything is computed, an
    output `path` whose write would fail at the end: the nearest existing
    folder above it is not a folder or cannot be written in (tried:
    `probe_folder`), or a name still to be made is longer than its file
    system allows (`name_max`), the last one counting the
    `TEMP_NAME_EXTRA` bytes of the temporary it is first written as."""
    parent = path.parent
    while not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{label}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{label}: cannot write in the folder {parent} (permission denied)")
    most = name_max(parent)
    *folders, last = path.relative_to(parent).parts
    for part in folders:
        if len(os.fsencode(part)) > most:
            raise InputError(
                f"{label}: the folder name {_shown(part)} is {len(os.fsencode(part))} bytes, more than the {most} that the "
                f"file system of {parent} allows; choose a shorter path"
            )
    size = len(os.fsencode(last))
    if size + TEMP_NAME_EXTRA > most:
        raise InputError(
            f"{label}: the name {_shown(last)} is {size} bytes; the file system of {parent} allows {most} per name, and "
            f"the output is first written under a temporary name {TEMP_NAME_EXTRA} bytes longer (.NAME.XXXXXXXX.tmp): "
            f"choose a name of at most {most - TEMP_NAME_EXTRA} bytes"
        )
    why = probe_folder(parent, last, kind)
    if why is not None:
        raise InputError(f"{label}: cannot write in the folder {parent} ({why}); nothing was computed")


def claim_output(
    path: str | os.PathLike,
    command: str,
    force: bool = False,
    *,
    kind: str = "folder",
    inputs: Iterable[str | os.PathLike | None] = (),
    option: str = "--out",
) -> Output:
    """Check that `command` may write its output at `path` (the module's rule).

    Call it before any computation; it writes nothing.

    **Arguments:**
    - `command`: the subcommand's name, as its manifest records it.
    - `force`: replace another command's output at `path` (``--force``),
      except the current folder or a folder containing it, the inputs,
      what exists inside an input folder, and a folder where `kind` is
      ``"file"``; never a path diffmuscle did not write.
    - `kind`: ``"folder"`` or ``"file"`` (only ``fit`` writes a file).
    - `inputs`: the paths the command reads (None entries are skipped);
      `path` may be neither one of them nor a folder holding one.
    - `option`: how messages name the path's option.

    **Returns:** an [`Output`][]. **Raises:** `InputError` naming the path
    and what was expected.
    """
    if kind not in ("folder", "file"):
        raise ValueError(f"kind must be folder or file, got {kind!r}")
    if str(path) == "":
        raise InputError(f"{option}: empty path")
    label = f"{option} {path}"
    if kind == "file" and str(path).endswith(("/", os.sep)):  # Path() would drop the separator and write a file
        raise InputError(
            f"{label}: ends with a path separator (a folder); name the file to write, such as {Path(path) / 'fit.json'}"
        )
    out = Path(os.path.abspath(path))
    real = out.resolve()
    if _is_cwd_or_above(out):
        raise InputError(f"{label}: is the current folder or contains it, which cannot be replaced; choose a new folder")
    in_input_folder = None  # an input folder that `path` lies in (its files may be inputs too)
    for inp in inputs:
        if inp is None or not os.path.lexists(inp):
            continue
        ri = Path(inp).resolve()
        if ri == real or real in ri.parents:
            what = "is" if ri == real else "contains"
            raise InputError(f"{label}: {what} the input {inp}; choose another output path")
        if ri in real.parents and ri.is_dir():
            in_input_folder = inp
    _writable_folder(out, label, kind)

    if not os.path.lexists(out):
        return Output(out, command, kind, None)
    own = None  # the command that wrote what is there, if diffmuscle did
    if out.is_symlink():
        what = "a symbolic link"
    elif out.is_dir():
        if not any(out.iterdir()):
            return Output(out, command, kind, "an empty folder")
        if kind == "file":
            # not even with force: replacing a folder by one file is never what was meant
            raise InputError(f"{label}: is a folder, not a file; name a file to write, such as {Path(path) / 'fit.json'}")
        m = read_manifest(out)
        if m is None:
            what = f"a folder that diffmuscle did not write (it has no {MANIFEST_NAME})"
        else:
            own = m["command"][:40]
            unlisted = _unlisted(out, m)
            if unlisted is None and not (own == command == "study"):  # a study resumes its folder in place
                raise InputError(
                    f"{label}: is the output of diffmuscle {own}, whose manifest does not list its files (written in place, "
                    "or by an older diffmuscle), so what else it holds cannot be told apart; diffmuscle never deletes what it "
                    "did not write: move it away yourself, or choose a new path"
                )
            if unlisted:
                shown = ", ".join(unlisted[:3]) + (f" and {len(unlisted) - 3} more" if len(unlisted) > 3 else "")
                raise InputError(
                    f"{label}: the output of diffmuscle {own} also holds {shown}, which diffmuscle {own} did not write "
                    "there; replacing the folder would delete it, so it is refused, even with --force: move it away, "
                    "or choose a new path"
                )
            what = f"the output of diffmuscle {own}"
    else:  # a file: its content is its mark, if a command that writes one file wrote it
        own = next((c for c, is_mark in _FILE_MARKS.items() if is_mark(out)), None)
        if own is None:
            what = "a file that diffmuscle did not write"
        else:
            what = f"the output of diffmuscle {own}" + (" (a file, not a folder)" if kind == "folder" else "")
    if own == command:
        return Output(out, command, kind, f"the earlier output of diffmuscle {command}")
    if own is None:
        raise InputError(
            f"{label}: exists and is {what}; diffmuscle never replaces what it did not create, even with --force: "
            "choose a new path, or move it away yourself"
        )
    if not force:
        raise InputError(
            f"{label}: exists and is {what}, not of {command}; refusing to overwrite it. Choose a new path, or add --force "
            "to replace it"
        )
    if in_input_folder is not None:
        # a trial CSV of the experiment being read, say: --force never replaces an input
        raise InputError(
            f"{label}: exists inside the input folder {in_input_folder}, whose files the command reads; "
            "--force does not replace them; choose another output path"
        )
    return Output(out, command, kind, what, other=True)


FORCE_HELP = (
    "replace another diffmuscle command's output at the output path (never a file or folder that diffmuscle did "
    "not write, the current folder, a folder containing it, or an input)"
)


def add_force(parser) -> None:
    """Add ``--force`` (see `claim_output`) to an argparse (sub)parser."""
    parser.add_argument("--force", action="store_true", help=FORCE_HELP)


# --------------------------------------------------------------------------- figure formats

# The files a figure can be written as (`diffmuscle.plots.save_figure`): PNG and the vector PDF, SVG.
FIGURE_FORMATS = ("png", "pdf", "svg")


def _format_list(text: str) -> tuple[str, ...]:
    """One ``--format`` value: a format or a comma list (argparse's `type`)."""
    import argparse

    names = tuple(s.strip().lower() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in FIGURE_FORMATS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown figure format {bad[0] if bad else text!r}; expected {', '.join(FIGURE_FORMATS)} or a comma list of them"
        )
    return names


def figure_formats(requested: Iterable | None = None) -> tuple[str, ...]:
    """The formats to write: ``"png"`` first, then each of `requested` once.

    `requested`: format names, comma lists or sequences of them (what a
    repeated ``--format`` collects); None or empty is PNG only.
    **Raises:** ValueError naming an unknown format.
    """
    import argparse

    out = ["png"]
    stack = [requested] if isinstance(requested, str) else list(requested or ())
    while stack:
        item = stack.pop(0)
        if isinstance(item, str):
            try:
                names = _format_list(item)
            except argparse.ArgumentTypeError as e:
                raise ValueError(str(e)) from None
        else:
            stack[:0] = list(item)
            continue
        out += [n for n in names if n not in out]
    return tuple(out)


def add_format_argument(parser) -> None:
    """Add ``--format`` to an argparse (sub)parser: ``args.formats``, a list
    of format tuples to give `figure_formats`."""
    parser.add_argument(
        "--format",
        dest="formats",
        action="append",
        type=_format_list,
        metavar="FMT",
        help="also write the figures as pdf and/or svg (vector), next to the PNG; repeat it or give a comma "
        "list, e.g. --format pdf,svg (default: PNG only)",
    )


# --------------------------------------------------------------------------- trial file names


def _shown(name: str) -> str:
    """`name` for a message: quoted, at most 80 characters."""
    text = repr(name)
    return text if len(text) <= 80 else text[:77] + "..."


def check_trial_file(name: object, where: str) -> str:
    """Check a trial's ``file``: a plain file name inside its experiment folder.

    Refused: a non-string, an empty name, ``.`` or ``..``, a name containing
    ``/``, ``\\``, ``:`` or a control character (so no folder part, no
    absolute or drive path), longer than 255 bytes, or one of the folder's
    own files (`RESERVED_NAMES`, ignoring case). `where` names the trial.

    **Returns:** `name`. **Raises:** `InputError`.
    """
    expected = "a plain file name inside the experiment folder, such as iso_090.csv"
    if not isinstance(name, str):
        raise InputError(f"{where}: must be {expected}, got a {type(name).__name__}")
    if name.strip() == "" or name in (".", ".."):
        raise InputError(f"{where}: must be {expected}, got {_shown(name)}")
    bad = sorted({c for c in name if c in "/\\:" or ord(c) < 32 or ord(c) == 127})
    if bad:
        shown = ", ".join(repr(c) for c in bad)
        raise InputError(f"{where}: must be {expected} (no folder part; {shown} not allowed), got {_shown(name)}")
    if len(name.encode("utf-8", "surrogatepass")) > _MAX_NAME_BYTES:
        raise InputError(f"{where}: must be {expected} of at most {_MAX_NAME_BYTES} bytes, got {len(name)} characters")
    if name.casefold() in (r.casefold() for r in RESERVED_NAMES):
        raise InputError(f"{where}: {_shown(name)} is the experiment folder's own file; name the trial's CSV otherwise")
    return name


class TrialFiles:
    """The trial files of one experiment, checked one trial at a time: each
    by `check_trial_file`, and none naming another's file, also ignoring
    case (case-insensitive file systems).

    `where`: the experiment (its folder or experiment.json), for messages.
    """

    def __init__(self, where: str):
        self.where = where
        self._seen: dict[str, str] = {}

    def add(self, label: str, name: object) -> str:
        """Check trial `label`'s file `name` (label as messages show it, e.g.
        ``"trials[2] (burst1)"``). **Returns:** `name`."""
        check_trial_file(name, f"{self.where}: {label}.file")
        key = name.casefold()
        if key in self._seen:
            raise InputError(
                f"{self.where}: {label}.file: {_shown(name)} is also the file of {self._seen[key]}; "
                "each trial needs a file of its own"
            )
        self._seen[key] = label
        return name


def check_trial_files(files: Iterable[tuple[str, object]], where: str) -> None:
    """Check ``(trial label, file)`` pairs all at once (see `TrialFiles`)."""
    checker = TrialFiles(where)
    for label, name in files:
        checker.add(label, name)


def check_inside(folder: str | os.PathLike, name: str, where: str) -> Path:
    """``folder / name``, refused if it is a symbolic link leading out of `folder`.

    **Returns:** the path (not resolved).
    """
    path = Path(folder) / name
    if path.is_symlink():
        target = path.resolve()
        home = Path(folder).resolve()
        if not target.is_relative_to(home) or target == home:
            raise InputError(
                f"{where}: {path} is a symbolic link leading out of the experiment folder; "
                "expected a file inside it (copy the file in instead)"
            )
    return path
