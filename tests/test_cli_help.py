"""The command line explains itself: every command has a description and every
option of every command (the benchmarks' own included) a help text; `--quiet`
silences notes and progress but not warnings; `study --example` runs the
examples shipped with the package."""

import argparse
import importlib
import json

import pytest

from diffmuscle import cli, io
from diffmuscle.commands.bench import BENCHES
from diffmuscle.study import build_table, read_config


def _parsers():
    """(command path, parser) for every parser of `diffmuscle`, with each
    benchmark's own options added as `bench NAME` adds them when chosen."""
    found = []

    def walk(parser, path):
        found.append((path, parser))
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    if path == ("bench",):
                        importlib.import_module(f"diffmuscle.bench.{name}").add_arguments(sub)
                        sub._bench_module = None  # added here, not again when parsed
                    walk(sub, (*path, name))

    walk(cli.build_parser(), ())
    return found


def test_every_option_of_every_command_has_help():
    parsers = _parsers()
    paths = {path for path, _ in parsers}
    assert {(c,) for c in cli.COMMANDS} <= paths and {("bench", b) for b in BENCHES} <= paths
    missing = []
    for path, parser in parsers:
        if path and not (parser.description or "").strip():
            missing.append(f"{' '.join(path)}: no description")
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                missing += [f"{' '.join(path)} {c.dest}: no help" for c in action._choices_actions if not (c.help or "").strip()]
            elif not (action.help or "").strip() or action.help == argparse.SUPPRESS:
                missing.append(f"{' '.join(path) or 'diffmuscle'} {'/'.join(action.option_strings) or action.dest}: no help")
    assert missing == []


def test_help_points_to_the_model_document():
    text = "\n".join(p.format_help() for _, p in _parsers())
    assert "MODEL.md" not in text
    assert text.count("docs/model.md") >= 4  # parameter files (simulate, synth, control), experiment, study config


def test_fit_free_help_names_every_free_parameter():
    """The help is written out (it may not import JAX to ask the fit); it must
    keep up with `identify.fit.FREE_NAMES` and its velocity kinds."""
    from diffmuscle.identify.fit import APPLIES, FREE_NAMES

    fit_parser = dict(_parsers())[("fit",)]
    actions = {a.dest: a for a in fit_parser._actions}
    assert all(name in actions["free"].help for name in FREE_NAMES), actions["free"].help
    assert set(actions["velocity"].choices) == set(APPLIES)


@pytest.fixture(scope="module")
def experiment_dir(exp, tmp_path_factory):
    folder = tmp_path_factory.mktemp("quiet") / "exp"
    io.write_experiment(folder, exp)
    return folder


def _fit(capsys, experiment_dir, out, *flags):
    rc = cli.main(["fit", str(experiment_dir), "--out", str(out), "--method", "classical", *flags])
    return rc, capsys.readouterr()


def test_fit_quiet_prints_no_notes(capsys, experiment_dir, tmp_path):
    rc, loud = _fit(capsys, experiment_dir, tmp_path / "loud.json")
    assert rc == 0 and loud.err.count("note: ") >= 5 and "wrote" in loud.err
    rc, quiet = _fit(capsys, experiment_dir, tmp_path / "quiet.json", "--quiet")
    assert rc == 0
    assert quiet.err == ""
    assert quiet.out == loud.out  # the result table is the same
    assert json.loads((tmp_path / "quiet.json").read_text())["fit"]["notes"]  # the notes are kept in the file


@pytest.mark.filterwarnings("default")  # as on the command line: warnings are printed, not raised
def test_fit_quiet_keeps_warnings(capsys, experiment_dir, tmp_path, truth):
    """A gradient fit from a start whose curve does not span the recorded
    pulse widths warns; --quiet keeps the warning and drops the rest."""
    d = io.params_to_dict(truth)
    d["recruitment"]["pulse_width_us"] = [w + 20.0 for w in d["recruitment"]["pulse_width_us"]]
    init = tmp_path / "init.json"
    init.write_text(json.dumps(d))
    argv = ["fit", str(experiment_dir), "--out", str(tmp_path / "g.json"), "--init", str(init), "--free", "a", "--quiet"]
    rc = cli.main(argv + ["--max-iter", "50"])
    err = capsys.readouterr().err
    assert rc in (0, 1)
    lines = err.splitlines()
    assert lines and all(line.startswith("diffmuscle fit: warning: ") for line in lines), lines
    assert not any("note:" in line or line.startswith("wrote") for line in lines)


def test_study_examples_are_shipped(capsys):
    assert "small" in io.shipped_examples()
    path = io.shipped_example_path("small")
    assert path.name == "study_small.json"
    assert build_table(read_config(path)).n_rows == 3 * 2 * 4 * 4  # C x f_n x draws x controllers
    assert cli.main(["study", "--example", "list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split("\t")[0] for line in listed] == io.shipped_examples()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["study", "--example", "nonesuch"], "examples: small"),
        (["study", "--example", "../fits/cat_soleus_default"], "no shipped example"),
        (["study"], "give a study config file or --example NAME"),
        (["study", "x.json", "--example", "small"], "not both"),
    ],
)
def test_study_example_refusals(capsys, argv, message):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.splitlines()) == 1
