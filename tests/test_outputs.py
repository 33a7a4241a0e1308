"""The output rule (diffmuscle.outputs, issue 12): nothing a user has is lost,
nothing is written outside --out, trial files stay inside their folder.

Each refusal happens before any computation, so the commands run in-process
(`cli.main`) and cost little; the reruns and --force runs use the cheapest
commands (simulate on a tiny experiment, control with a 6-sample reference).
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import make_params
from hypothesis import given, settings
from hypothesis import strategies as st

from diffmuscle import io, outputs
from diffmuscle.cli import main
from diffmuscle.experiment import Experiment, Trial
from diffmuscle.outputs import MANIFEST_NAME, InputError, check_trial_file, check_trial_files, claim_output

REPO = Path(__file__).resolve().parent.parent
SECRET = "root:x:0:0:the-secret-line"


# --------------------------------------------------------------------------- helpers


def snapshot(folder: Path) -> dict[str, str]:
    """Every entry under `folder` (dot files too, links not followed): its
    relative path -> a hash of its bytes, 'dir', or its link target."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root) / name
            rel = str(p.relative_to(folder))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def tiny_experiment(files=("iso.csv", "burst.csv")) -> Experiment:
    """Two short trials (6 samples): isometric and imposed (named burst)."""
    n = 6
    t = np.arange(n) * 0.1
    pw = np.full(n, 120.0)
    return Experiment(
        0.1,
        (
            Trial("iso", "isometric", files[0], t, np.full(n, 100.0), np.zeros(n), pulse_width_us=pw),
            Trial("burst", "imposed", files[1], t, np.linspace(90.0, 95.0, n), np.zeros(n), pulse_width_us=pw),
        ),
    )


@pytest.fixture
def work(tmp_path):
    """A workspace: params.json, an experiment folder exp/, a reference CSV
    and a user's folder d/ holding thesis.txt."""
    io.write_params(tmp_path / "params.json", make_params())
    io.write_experiment(tmp_path / "exp", tiny_experiment())
    (tmp_path / "ref.csv").write_text("t_s,angle_deg\n" + "".join(f"{k * 0.1!r},95.0\n" for k in range(6)))
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "thesis.txt").write_text("three years of work\n")
    return tmp_path


def simulate_args(w: Path, out) -> list[str]:
    return ["simulate", "--params", str(w / "params.json"), "--experiment", str(w / "exp"), "--out", str(out)]


def control_args(w: Path, out) -> list[str]:
    return [
        "control",
        "--model",
        str(w / "params.json"),
        "--load",
        "C=200,zeta=2,f_n=1,phi_nom=95",
        "--controller",
        "pid",
        "--K",
        "0.02",
        "--reference",
        str(w / "ref.csv"),
        "--plant-kind",
        "discrete",
        "--out",
        str(out),
    ]


def refused(capsys, argv, *names) -> str:
    """Run the command; it must exit 2 with a message naming each of `names`."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for name in names:
        assert str(name) in err, err
    return err


# --------------------------------------------------------------------------- existing outputs


def folder_commands(w: Path, out) -> dict[str, list[str]]:
    return {
        "simulate": simulate_args(w, out),
        "synth": ["synth", "--truth", "cat_soleus_default", "--out", str(out), "--quiet"],
        "control": control_args(w, out),
        "reproduce": ["reproduce", "--quick", "--no-figures", "--out", str(out)],
    }


@pytest.mark.parametrize("command", ["simulate", "synth", "control", "reproduce"])
def test_a_foreign_folder_survives_every_folder_command(work, capsys, command):
    before = snapshot(work)
    refused(capsys, folder_commands(work, work / "d")[command], work / "d", "--force")
    assert snapshot(work) == before  # thesis.txt byte-identical, no temporary left anywhere
    # another command's output is refused too, and named
    (work / "d" / MANIFEST_NAME).write_text(json.dumps({"command": "bench", "version": "0"}))
    before = snapshot(work)
    refused(capsys, folder_commands(work, work / "d")[command], "output of diffmuscle bench")
    assert snapshot(work) == before


@pytest.mark.parametrize("command", ["simulate", "control"])
def test_rerun_on_own_output_and_force(work, capsys, command):
    args = {"simulate": simulate_args, "control": control_args}[command]
    out = work / "out"
    others = {k: v for k, v in snapshot(work).items()}
    assert main(args(work, out)) == 0
    assert json.loads((out / MANIFEST_NAME).read_text())["command"] == command
    first = snapshot(out)
    assert main(args(work, out)) == 0  # its own earlier output: replaced, same content
    assert snapshot(out) == first
    after = snapshot(work)
    assert {k: v for k, v in after.items() if not k.startswith("out")} == others  # nothing outside --out
    # --force never replaces a folder diffmuscle did not write
    before = snapshot(work)
    refused(capsys, [*args(work, work / "d"), "--force"], work / "d", "never replaces what it did not create")
    assert snapshot(work) == before
    # a file the user added to the command's own output: the rerun would delete it, so it is refused, named
    (out / "notes.txt").write_text("my notes\n")
    (out / "mine").mkdir()
    before = snapshot(work)
    for force in ([], ["--force"]):
        refused(capsys, [*args(work, out), *force], "mine, notes.txt", "did not write")
    assert snapshot(work) == before
    capsys.readouterr()


def test_force_replaces_another_commands_output_and_only_that(work, capsys):
    """``--force`` lets a command replace another diffmuscle command's
    output (its manifest lists every file it wrote), nothing else."""
    out = work / "out"
    assert main(control_args(work, out)) == 0
    listed = json.loads((out / MANIFEST_NAME).read_text())["files"]
    assert listed and set(listed) == outputs.entries(out)  # every path it wrote
    refused(capsys, simulate_args(work, out), "output of diffmuscle control, not of simulate", "--force")
    assert main([*simulate_args(work, out), "--force"]) == 0
    assert json.loads((out / MANIFEST_NAME).read_text())["command"] == "simulate"
    # a manifest that lists no files (an older diffmuscle's, or written by hand): nothing tells the user's files apart
    legacy = work / "legacy"
    legacy.mkdir()
    (legacy / MANIFEST_NAME).write_text(json.dumps({"command": "simulate", "version": "0.0.9"}))
    (legacy / "data.csv").write_text("mine\n")
    before = snapshot(work)
    for force in ([], ["--force"]):
        refused(capsys, [*simulate_args(work, legacy), *force], "does not list its files")
    assert snapshot(work) == before
    capsys.readouterr()


def test_simulate_does_not_turn_a_users_file_into_a_folder(work, capsys):
    (work / "f.json").write_text('{"mine": 1}\n')
    before = snapshot(work)
    for force in ([], ["--force"]):
        refused(capsys, [*simulate_args(work, work / "f.json"), *force], work / "f.json", "a file that diffmuscle did not write")
    assert snapshot(work) == before


def test_study_refuses_a_folder_it_did_not_write(work, capsys):
    d = work / "d"
    (d / "results.csv").write_text("my,results\n")
    (d / "plots").mkdir()
    (d / "plots" / "fig.png").write_bytes(b"\x89PNG mine")
    before = snapshot(work)
    refused(capsys, ["study", str(REPO / "examples" / "study_small.json"), "--out", str(d), "--quiet"], d)
    assert snapshot(work) == before
    # not even with --force; its own folder (marked when a run starts) is accepted: the library's claim
    with pytest.raises(InputError, match="never replaces what it did not create"):
        claim_output(d, "study", force=True)
    own = work / "own"
    claim_output(own, "study").mark()
    assert claim_output(own, "study").replaces == "the earlier output of diffmuscle study"
    # filled in place, a study's folder lists no files: no other command replaces it, not even with force
    for force in (False, True):
        with pytest.raises(InputError, match="output of diffmuscle study, whose manifest does not list its files"):
            claim_output(own, "synth", force=force)


def test_study_marks_its_folder_and_resumes_it(tmp_path, capsys):
    config = {
        "model": "cat_soleus_default",
        "loads": {"C_deg_per_Nm": 200, "zeta": 1, "f_n_hz": 1, "phi_nom_deg": 85},
        "structure": {"plant": ["discrete"]},
        "controllers": [{"name": "B", "kind": "compensator"}],
        "references": [{"name": "step", "kind": "step", "N": 20}],
    }
    (tmp_path / "c.json").write_text(json.dumps(config))
    argv = ["study", str(tmp_path / "c.json"), "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]
    assert main(argv) == 0
    assert outputs.read_manifest(tmp_path / "o")["command"] == "study"
    first = (tmp_path / "o" / "results.csv").read_bytes()
    assert main(argv) == 0  # its own folder: resumed
    assert (tmp_path / "o" / "results.csv").read_bytes() == first
    capsys.readouterr()


def test_out_dot_and_its_parents_are_refused_without_leftovers(work, capsys, monkeypatch):
    monkeypatch.chdir(work / "d")
    before = snapshot(work)
    for out in (".", "..", str(work)):
        for force in ([], ["--force"]):
            refused(capsys, ["synth", "--truth", "cat_soleus_default", "--out", out, "--quiet", *force], "current folder")
    assert snapshot(work) == before  # no ..*.old/ folder, thesis.txt intact
    with pytest.raises(InputError, match="current folder"):
        with outputs.atomic_dir(".") as tmp:
            (tmp / "x").write_text("x")
    assert snapshot(work) == before


def test_out_may_not_be_or_hold_an_input(work, capsys):
    before = snapshot(work)
    refused(capsys, [*simulate_args(work, work), "--force"], "contains the input")
    refused(capsys, [*simulate_args(work, work / "exp"), "--force"], "is the input")
    assert snapshot(work) == before


def test_fit_refuses_before_fitting(work, capsys, monkeypatch):
    (work / "mine.json").write_text('{"notes": "mine"}\n')
    before = snapshot(work)
    fit = ["fit", str(work / "exp"), "--quiet", "--out"]
    refused(capsys, [*fit, str(work / "mine.json")], work / "mine.json", "did not write")
    io.write_params(work / "plain.json", make_params())  # a parameter file, but no fit wrote it
    before = snapshot(work)
    refused(capsys, [*fit, str(work / "plain.json")], "plain.json")
    refused(capsys, [*fit, str(work / "d"), "--force"], "is a folder, not a file")
    refused(capsys, [*fit, str(work / "exp" / "iso.csv" / "fit.json")], "is not a folder")
    assert snapshot(work) == before
    # fit's own output (a parameter file with a fit block) may be replaced
    io.write_params(work / "fit.json", make_params(), fit={"method": "classical", "loss": 1.0})
    assert claim_output(work / "fit.json", "fit", kind="file").replaces == "the earlier output of diffmuscle fit"
    # a folder it cannot write in is refused before the fit (root ignores modes: simulate that)
    monkeypatch.setattr(outputs.os, "access", lambda path, mode: False)
    refused(capsys, [*fit, str(work / "new.json")], "cannot write in the folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_fit_refuses_a_read_only_folder(work, capsys):
    ro = work / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        refused(capsys, ["fit", str(work / "exp"), "--quiet", "--out", str(ro / "fit.json")], "cannot write in the folder")
    finally:
        ro.chmod(0o755)


def test_library_claims(tmp_path):
    assert claim_output(tmp_path / "new", "synth").replaces is None
    (tmp_path / "empty").mkdir()
    assert claim_output(tmp_path / "empty", "synth").replaces == "an empty folder"
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    with pytest.raises(InputError, match="symbolic link"):
        claim_output(tmp_path / "link", "synth")
    out = outputs.claim_output(tmp_path / "o", "reproduce")
    with out.folder() as tmp:
        (tmp / "a.txt").write_text("a")
    assert outputs.read_manifest(tmp_path / "o")["command"] == "reproduce"
    assert claim_output(tmp_path / "o", "reproduce").replaces.startswith("the earlier output")


def test_a_failed_swap_puts_the_old_folder_back(tmp_path, monkeypatch):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "old.txt").write_text("old")
    real = os.replace
    calls = []

    def flaky(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # the new folder moving in
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(outputs.os, "replace", flaky)
    with pytest.raises(OSError):
        with outputs.atomic_dir(tmp_path / "o") as tmp:
            (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]
    assert [p.name for p in (tmp_path / "o").iterdir()] == ["old.txt"]


def test_the_module_is_pure_of_jax():
    tree = ast.parse((REPO / "diffmuscle" / "outputs.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & {"jax", "jaxlib", "equinox", "optax", "numpy"}


# --------------------------------------------------------------------------- trial files

BAD_FILES = ["../../victim.txt", "{abs}", "sub/x.csv", "..", ".", "", "a\\b.csv", "c:x.csv", "Experiment.JSON", MANIFEST_NAME]


def _point_trial_at(folder: Path, i: int, name: str) -> None:
    meta = json.loads((folder / "experiment.json").read_text())
    meta["trials"][i]["file"] = name
    (folder / "experiment.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("name", BAD_FILES)
def test_a_trial_file_must_be_a_plain_name(work, name):
    victim = work / "victim.txt"
    victim.write_text(SECRET + "\n")
    name = name.replace("{abs}", str(victim))
    _point_trial_at(work / "exp", 1, name)
    with pytest.raises(InputError) as e:
        io.read_experiment(work / "exp")
    assert "trials[1] (burst).file" in str(e.value)
    assert SECRET not in str(e.value)
    # and the writer refuses it before writing anything
    with pytest.raises(InputError, match="trial 'burst'"):
        io.write_experiment(work / "w", tiny_experiment(("iso.csv", name)))
    assert not (work / "w").exists()
    assert victim.read_text() == SECRET + "\n"


def test_simulate_never_writes_outside_out(work, capsys):
    victim = work / "victim.txt"
    victim.write_text(SECRET + "\n")
    _point_trial_at(work / "exp", 1, "../victim.txt")
    before = snapshot(work)
    err = refused(capsys, simulate_args(work, work / "out"), "trials[1] (burst).file", "../victim.txt")
    assert SECRET not in err
    assert snapshot(work) == before


def test_a_link_out_of_the_folder_is_refused(work):
    (work / "outside.csv").write_text((work / "exp" / "burst.csv").read_text())
    (work / "exp" / "burst.csv").unlink()
    (work / "exp" / "burst.csv").symlink_to(work / "outside.csv")
    with pytest.raises(InputError, match=r"trials\[1\] \(burst\).file: .*symbolic link leading out"):
        io.read_experiment(work / "exp")
    # a link to a file inside the folder is fine
    (work / "exp" / "burst.csv").unlink()
    (work / "exp" / "copy.csv").write_text((work / "outside.csv").read_text())
    (work / "exp" / "burst.csv").symlink_to("copy.csv")
    assert io.read_experiment(work / "exp").trial("burst").n_samples == 6


@pytest.mark.parametrize("second", ["iso.csv", "ISO.csv"])
def test_two_trials_may_not_share_a_file(work, second):
    _point_trial_at(work / "exp", 1, second)
    with pytest.raises(InputError, match=r"trials\[1\] \(burst\).file: .* is also the file of trials\[0\] \(iso\)"):
        io.read_experiment(work / "exp")
    with pytest.raises(InputError, match="is also the file of trial 'iso'"):
        io.write_experiment(work / "w", tiny_experiment(("iso.csv", second)))
    assert not (work / "w").exists()


def test_a_repeated_column_is_refused_and_named(work):
    """A trial CSV naming a column twice: which copy is meant cannot be
    told (the first was used, the second dropped, exit 0: an audit,
    2026-12-24), so it is refused, naming the file and the position."""
    text = (work / "exp" / "burst.csv").read_text().splitlines()
    (work / "exp" / "burst.csv").write_text("\n".join([text[0] + ",t_s", *(row + ",9" for row in text[1:])]) + "\n")
    with pytest.raises(InputError, match=r"burst.csv \(trial 'burst'\): repeated column\(s\) at position 5 of the header") as e:
        io.read_experiment(work / "exp")
    assert "each once" in str(e.value)


def test_messages_never_echo_a_files_text(work):
    text = (work / "exp" / "burst.csv").read_text().splitlines()
    (work / "exp" / "burst.csv").write_text("\n".join([SECRET, *text[1:]]) + "\n")
    with pytest.raises(InputError, match="missing column") as e:
        io.read_experiment(work / "exp")
    assert SECRET not in str(e.value)
    (work / "exp" / "burst.csv").write_text("\n".join([text[0] + "," + SECRET, *text[1:]]) + "\n")
    with pytest.raises(InputError, match="unknown column") as e:
        io.read_experiment(work / "exp")
    assert SECRET not in str(e.value)
    (work / "exp" / "burst.csv").write_text("\n".join([text[0], "0.0,zqsecret,x,0", *text[2:]]) + "\n")
    with pytest.raises(InputError, match="not a number") as e:
        io.read_experiment(work / "exp")
    assert "zqsecret" not in str(e.value)
    (work / "ref.csv").write_text(SECRET + "\n0.0,1\n")
    with pytest.raises(InputError, match="header must be") as e:
        io.read_reference_csv(work / "ref.csv", 0.1)
    assert SECRET not in str(e.value)


# A name is accepted only if it is one path component naming a new entry of its
# folder, not the folder's own files; built from path syntax, always refused.
_path_like = st.one_of(
    st.text(max_size=30),
    st.builds(
        lambda a, sep, b: a + sep + b,
        st.text(max_size=10),
        st.sampled_from(["/", "\\", "../", "..\\", "/..", ":", "\x00", "\n"]),
        st.text(max_size=10),
    ),
    st.sampled_from(["", ".", "..", " ", "experiment.json", "EXPERIMENT.json", MANIFEST_NAME]),
)


@settings(max_examples=300, deadline=None)
@given(_path_like)
def test_trial_file_rule_property(name):
    try:
        check_trial_file(name, "t")
    except InputError as e:
        assert "t:" in str(e)
        return
    assert Path(name).parts == (name,) and os.path.basename(name) == name
    assert name not in ("", ".", "..") and not os.path.isabs(name)
    assert not any(c in name for c in "/\\:\x00")
    assert name.casefold() not in ("experiment.json", MANIFEST_NAME)
    assert (Path("/x") / name).resolve().parent == Path("/x").resolve()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from(["a.csv", "A.csv", "b.csv", "B.CSV", "c.csv"]), min_size=1, max_size=5))
def test_trial_files_unique_property(names):
    pairs = [(f"trials[{i}]", n) for i, n in enumerate(names)]
    unique = len({n.casefold() for n in names}) == len(names)
    if unique:
        check_trial_files(pairs, "e")
    else:
        with pytest.raises(InputError, match="is also the file of"):
            check_trial_files(pairs, "e")


def test_study_replaces_another_commands_output_whole(work, capsys):
    """``study --force`` over another command's output deletes that output
    (it holds only what its manifest lists) before filling the folder in
    place, instead of mixing the two; over a user's folder it is refused."""
    out = work / "out"
    assert main(simulate_args(work, out)) == 0
    capsys.readouterr()
    with pytest.raises(InputError, match="not of study"):
        claim_output(out, "study")
    claim_output(out, "study", force=True).mark()
    assert outputs.entries(out) == set() and outputs.read_manifest(out)["command"] == "study"
    assert claim_output(out, "study").replaces == "the earlier output of diffmuscle study"


def test_a_plant_on_a_trial_without_a_load_is_refused(work):
    """A plant moves a load: on an isometric trial it was read and written
    back, and ignored (a load there is refused; an audit, 2026-12-24)."""
    meta = json.loads((work / "exp" / "experiment.json").read_text())
    meta["trials"][0]["plant"] = {"kind": "continuous", "n_sub": 10}
    (work / "exp" / "experiment.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"trials\[0\] \(iso\)\.plant: only load trials take a plant \(isometric trial\)"):
        io.read_experiment(work / "exp")


def test_a_fit_output_ending_in_a_separator_is_refused(work, capsys):
    """``fit --out newf/`` wrote a file named ``newf``: a path ending in a
    separator names a folder, and fit writes one file."""
    argv = ["fit", str(work / "exp"), "--out", str(work / "newf") + "/", "--quiet"]
    refused(capsys, argv, "ends with a path separator", "fit.json")
    assert not (work / "newf").exists()


# --------------------------------------------------------------------------- the probe of --out


def _no_computation(monkeypatch):
    """Make the commands' computations fail loudly: a refusal must come first."""
    import diffmuscle.reproduce

    def computed(*a, **k):
        raise AssertionError("computed before --out was refused")

    monkeypatch.setattr(diffmuscle.reproduce, "run_reproduce", computed)
    monkeypatch.setattr("diffmuscle.commands.control.parse_load", computed)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
@pytest.mark.parametrize("command", ["reproduce", "control"])
def test_out_in_proc_is_refused_before_computing(work, capsys, monkeypatch, command):
    """As root `os.access` passes in /proc: `reproduce --quick --out /proc/x` computed 55 s, then failed with
    FileNotFoundError naming its temporary (an audit, 2026-12-25). The check now tries to create an entry."""
    _no_computation(monkeypatch)
    out = Path("/proc") / "diffmuscle-out"
    argv = folder_commands(work, out)[command]
    err = refused(capsys, argv, f"--out {out}: cannot write in the folder /proc (")
    assert "AssertionError" not in err and ".tmp" not in err
    assert not out.exists()


def test_a_name_too_long_for_its_temporary_is_refused(work, capsys, monkeypatch):
    """A 250-byte --out name computed, then failed with Errno 36 on its temporary ``.NAME.XXXXXXXX.tmp``,
    14 bytes longer (an audit, 2026-12-25; 250 where NAME_MAX is 255)."""
    _no_computation(monkeypatch)
    before = snapshot(work)
    most, extra = os.pathconf(work, "PC_NAME_MAX"), 14  # ".NAME." + 8 random characters + ".tmp"
    long = work / ("a" * (most - 5))
    for command in ("reproduce", "control"):
        refused(
            capsys,
            folder_commands(work, long)[command],
            f"the name '{'a' * 76}... is {most - 5} bytes; the file system of {work} allows {most} per name",
            f"temporary name {extra} bytes longer",
            f"at most {most - extra} bytes",
        )
    # a folder still to be made whose own name is too long
    refused(capsys, folder_commands(work, work / ("b" * (most + 1)) / "out")["control"], f"is {most + 1} bytes, more than")
    with pytest.raises(InputError, match=f"is {most - 5} bytes"):
        claim_output(long, "fit", kind="file")
    assert snapshot(work) == before  # the probes removed what they made, and nothing else
    # the longest allowed name is written, temporary and all
    fits = work / ("c" * (most - extra))
    with claim_output(fits, "synth").folder() as tmp:
        (tmp / "x.txt").write_text("x")
    assert (fits / "x.txt").read_text() == "x"
    assert (outputs.name_max(work), outputs.TEMP_NAME_EXTRA) == (most, extra)


def test_the_probe_removes_only_its_own_entry(tmp_path, monkeypatch):
    """The probe's temporary is the real one's length, and removing it leaves a look-alike of the user's."""
    made = []
    real = outputs.tempfile.mkdtemp

    def mkdtemp(**kw):
        made.append(real(**kw))
        return made[-1]

    monkeypatch.setattr(outputs.tempfile, "mkdtemp", mkdtemp)
    (tmp_path / ".x.keep.tmp").mkdir()  # a user's folder of a temporary-like name
    assert outputs.probe_folder(tmp_path, "x") is None
    assert len(made) == 1 and Path(made[0]).name.startswith(".x.") and len(Path(made[0]).name) == len("x") + 14
    assert [p.name for p in tmp_path.iterdir()] == [".x.keep.tmp"]
    assert outputs.probe_folder(tmp_path / "missing") is not None  # the OS's reason, not an exception
