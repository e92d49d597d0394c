"""The command line: a light top level, the chosen command's module only, and every bad input one line, exit 2."""

import subprocess
import sys
import types
from pathlib import Path

import pytest

import training.__main__ as cli
from training.__main__ import COMMANDS, command_module, main

ROOT = Path(__file__).resolve().parent.parent
HEAVY = (
    "torch",
    "numpy",
    "scipy",
    "matplotlib",
    "training.evaluation.evaluate",
    "training.value_nets.fit",
    "training.dataset.generate",
)


def test_top_level_help_imports_no_command_module():
    code = (
        "import sys\n"
        "from training.__main__ import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT).stdout
    assert "evaluate" in out and "closed-loop" in out  # the help lists the commands
    assert out.strip().splitlines()[-1] == "[]"


def test_command_help_shows_its_flags(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--out", "--force", "--theta", "--prior", "--empathy", "--grid", "--models", "--no-plots"):
        assert flag in out


def test_every_command_is_registered_by_its_module():
    import argparse

    for command in COMMANDS:
        sub = argparse.ArgumentParser().add_subparsers()
        command_module(command).register(sub)
        assert command in sub.choices, f"{command_module(command).__name__} does not register {command!r}"


def _fake_module(monkeypatch, name, func):
    mod = types.ModuleType(name)

    def register(sub):
        sub.add_parser("boom").set_defaults(func=func)

    mod.register = register
    monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setitem(COMMANDS, "boom", (name, "a test command"))
    return mod


@pytest.mark.parametrize(
    "error", [ValueError("bad value\n  for --x"), FileNotFoundError(2, "No such file", "/nope"), cli.CLIError("bad")]
)
def test_command_errors_are_one_line_exit_2(monkeypatch, capsys, error):
    def func(args):
        raise error

    _fake_module(monkeypatch, "fake_cli_cmd", func)
    monkeypatch.delenv(cli.TRACEBACK_ENV, raising=False)
    assert main(["boom"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and captured.out == ""
    if isinstance(error, ValueError):
        assert lines[0] == "error: bad value for --x"


def test_traceback_switch_and_bugs_stay_visible(monkeypatch):
    def bad_input(args):
        raise ValueError("bad value")

    _fake_module(monkeypatch, "fake_cli_cmd", bad_input)
    monkeypatch.setenv(cli.TRACEBACK_ENV, "1")
    with pytest.raises(ValueError, match="bad value"):
        main(["boom"])
    monkeypatch.delenv(cli.TRACEBACK_ENV)

    def bug(args):
        raise TypeError("a genuine bug")

    _fake_module(monkeypatch, "fake_cli_cmd", bug)
    with pytest.raises(TypeError, match="genuine bug"):
        main(["boom"])


@pytest.fixture
def no_sweep(monkeypatch):
    """Fail the test if the evaluation gets as far as a sweep."""
    import training.evaluation.engine as engine

    def refuse(*args, **kwargs):
        raise AssertionError("the sweep started")

    monkeypatch.setattr(engine, "run", refuse)
    monkeypatch.delenv(cli.TRACEBACK_ENV, raising=False)


def _bad_evaluate_inputs(tmp: Path) -> list[tuple[list[str], str]]:
    (tmp / "empty").mkdir()
    (tmp / "afile").write_text("x")
    (tmp / "fake_models").mkdir()
    for pair in ("a_a", "a_na", "na_a", "na_na"):
        (tmp / "fake_models" / f"{pair}.pt").write_bytes(b"not a torch file")
    return [
        (["--models", str(tmp / "missing")], "--models"),
        (["--models", str(tmp / "empty")], "--models"),
        (["--models", str(tmp / "afile")], "--models"),
        (["--models", str(tmp / "fake_models")], "--models"),
        (["--grid", "100"], "--grid"),
        (["--grid", "nan"], "--grid"),
        (["--grid", "fast"], "--grid"),
        (["--grid", "0", "0"], "--grid"),
        (["--theta", "a_b"], "--theta"),
        (["--theta", "2,3"], "--theta"),
        (["--theta", "a_a", "1,1"], "--theta"),
        (["--prior", "maybe"], "--prior"),
        (["--empathy", "kind"], "--empathy"),
        (["--empathy", "e,kind"], "--empathy"),
        (["--d-values", "inf"], "--d-values"),
        (["--epsilon", "2"], "--epsilon"),
        (["--out", str(tmp / "afile")], "--out"),
    ]


def test_bad_evaluate_input_is_one_line_before_any_sweep(tmp_path, capsys, no_sweep):
    for flags, flag in _bad_evaluate_inputs(tmp_path):
        out = tmp_path / "out"
        args = ["evaluate", "--no-progress", *(["--out", str(out)] if "--out" not in flags else []), *flags]
        assert main(args) == 2, flags
        captured = capsys.readouterr()
        lines = captured.err.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {flag}"), (flags, captured.err)
        assert not out.exists(), flags  # nothing written
    assert (tmp_path / "afile").read_text() == "x"


def test_numbers_and_names_both_accepted_for_theta(tmp_path):
    import argparse

    from training.evaluation.evaluate import config_from_args, register

    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    args = sub.choices["evaluate"].parse_args(["--theta", "1,5", "na_a", "--empathy", "e,ne", "--grid", "-5", "10"])
    cfg = config_from_args(args)
    assert cfg.thetas == ("a_na", "na_a") and cfg.empathy == ("e_ne",) and cfg.action_grid == (-5.0, 10.0)


def test_empathy_alone_says_not_tested(tmp_path, capsys):
    from agents.value_net import MODEL_DIR

    if not (Path(MODEL_DIR) / "a_a.pt").exists():
        pytest.skip("shipped value networks are not in agents/models")
    args = ["evaluate", "--empathy", "e_e", "--d-values", "15", "--no-plots", "--no-progress", "--out", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "H1: " in out and "not tested (needs e_e and ne_ne with a wrong-belief prior" in out
    assert "H2: " in out and "not tested (needs e_e and ne_ne with a right-belief prior" in out
    assert "NOT supported" not in out


def test_evaluate_seed_names_a_shipped_network_set(capsys, tmp_path):
    assert main(["evaluate", "--seed", "99", "--no-plots", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seed" in err[0] and "seed99" in err[0]
    assert main(["evaluate", "--seed", "1", "--models", str(tmp_path), "--out", str(tmp_path / "e")]) == 2
    assert "give one of them" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize(
    ("argv", "start"),
    [
        (["marl", "--algo", "dqn"], "error: --algo: invalid choice: 'dqn'"),
        (["marl", "--steps", "1e4"], "error: --steps: invalid"),
        (["marl", "--theta", "a_a", "na_na"], "error: unrecognized arguments: na_na"),  # one pair only
        (["marl", "--select", "3"], "error: unrecognized arguments: 3"),  # a switch takes no word
        (["marl-report", "--best-response", "some"], "error: --best-response: invalid choice: 'some'"),
        (["evaluate", "--seed", "x"], "error: --seed: invalid int value: 'x'"),
        (["evaluate", "--no-such-flag"], "error: unrecognized arguments: --no-such-flag"),
        (["bogus"], "error: <command>: invalid choice: 'bogus'"),
    ],
)
def test_argument_errors_are_one_error_line(argv, start, capsys):
    """argparse's own errors go through the one error handler: exit 2, one line on stderr, no usage block."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith(start), err


@pytest.mark.parametrize(
    ("command", "settings"),
    [("marl", "training.marl.train:MARLTrainConfig"), ("marl-report", "training.marl.yardstick:YardstickOptions")],
)
def test_marl_help_shows_every_setting_with_its_dataclass_default(command, settings, capsys, monkeypatch):
    import dataclasses
    import importlib

    monkeypatch.setenv("COLUMNS", "1000")  # no line wrapping (it splits words at hyphens)
    module, name = settings.split(":")
    cls = getattr(importlib.import_module(module), name)
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "docs/" not in text and ".md" not in text
    assert "--theta T" in text
    shown = 0
    for field in dataclasses.fields(cls):
        if field.name == "theta":
            continue
        default = field.default
        default = " ".join(map(str, default)) if isinstance(default, tuple) else str(default).replace("None", "none")
        flag = "--" + field.name.replace("_", "-")
        assert flag in text and f"{' '.join(field.metadata['cli_help'].split())} (default: {default})" in text, flag
        shown += 1
    assert shown == len(dataclasses.fields(cls)) - (command == "marl")


def test_evaluate_and_study_flags_are_the_eval_config_fields(capsys, monkeypatch):
    """The harness's flags are generated from EvalConfig: each named field is a flag whose help is the field's,
    a repeated flag adds to a tuple field, and the parsed flags build the preset with those fields replaced."""
    import argparse
    import dataclasses

    from training.cli import flag_name
    from training.evaluation import evaluate, study
    from training.evaluation.config import EvalConfig

    monkeypatch.setenv("COLUMNS", "1000")
    fields = {f.name: f for f in dataclasses.fields(EvalConfig)}
    for command, names in (("evaluate", evaluate._FLAGS), ("study", study._FLAGS)):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        for name in names:
            help_text = " ".join(fields[name].metadata["cli_help"].split())
            assert f"{flag_name(fields[name])}" in text and help_text in text, (command, name)
    sub = argparse.ArgumentParser().add_subparsers()
    evaluate.register(sub)
    study.register(sub)
    args = sub.choices["evaluate"].parse_args(["--theta", "a_a", "--theta", "1,5", "--epsilon", "0.1", "--no-plots"])
    assert evaluate.config_from_args(args) == EvalConfig(thetas=("a_a", "a_na"), epsilon=0.1, plots=False)
    args = sub.choices["study"].parse_args(["--quick", "--seeds", "1", "--workers", "1"])
    assert study.config_from_args(args) == EvalConfig.preset("quick", seeds=(1,), workers=1)


def test_every_command_prints_its_help(capsys):
    """argparse formats help text with %: a help line with a bare % breaks --help (train-costate's did)."""
    from training.__main__ import COMMANDS, command_parser

    for command in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            command_parser(command).parse_args([command, "--help"])
        assert exit_.value.code == 0, command
        assert "usage:" in capsys.readouterr().out, command
