"""The data-set commands' flags (solve, generate, gradients, visited, aggregate), generated from their configs."""

from __future__ import annotations

import inspect

import pytest

from intersection_env.nash import SolverSettings
from intersection_env.params import THETA_PAIRS
from training.__main__ import command_parser
from training.cli import config_from_args, parse_thetas
from training.dataset.aggregate import TRAIN_DEFAULTS, AggregateConfig
from training.dataset.generate import GenerateConfig, run_generate
from training.dataset.gradients import GradientsConfig, build_gradients
from training.dataset.visited import VisitedConfig, build_visited

COMMANDS = ("solve", "generate", "gradients", "visited", "aggregate")


def _defaults(function) -> dict:
    return {name: p.default for name, p in inspect.signature(function).parameters.items()}


def _parse(command: str, *flags: str):
    return command_parser(command).parse_args([command, *flags])


def test_without_flags_generate_and_gradients_run_with_their_functions_defaults():
    """The flags' defaults are those of the Python API the commands call (read from the functions' signatures)."""
    args = _parse("generate")
    config = config_from_args(GenerateConfig, args, thetas=parse_thetas(args.theta))
    api = _defaults(run_generate)
    assert config.thetas == THETA_PAIRS and config.split == (api["split"],)
    assert (config.workers, config.limit, config.backend, config.address) == (
        api["workers"],
        api["limit"],
        api["backend"],
        api["address"],
    )
    assert api["settings"] is None and config.solver_settings() == SolverSettings()
    assert args.out is None and args.force is api["force"] is False

    args = _parse("gradients")
    config = config_from_args(GradientsConfig, args, thetas=parse_thetas(args.theta))
    api = _defaults(build_gradients)
    assert (config.thetas, config.splits, config.workers) == (api["thetas"], api["splits"], api["workers"])
    assert args.data is None and args.no_progress is False


def test_without_flags_visited_and_aggregate_build_their_default_configs():
    args = _parse("visited")
    assert config_from_args(VisitedConfig, args) == VisitedConfig()
    assert args.workers == _defaults(build_visited)["workers"] and args.force is False
    args = _parse("aggregate")
    assert config_from_args(AggregateConfig, args, train=dict(TRAIN_DEFAULTS)) == AggregateConfig()


def test_flags_set_the_config_fields():
    args = _parse("visited", "--n-states", "7", "--n-x0", "0", "--n-q", "7", "--seed", "3", "--t-max", "0.5")
    assert config_from_args(VisitedConfig, args) == VisitedConfig(n_states=7, n_x0=0, n_q=7, seed=3, t_max=0.5)
    argv = ["--rounds", "3", "--n-states", "9", "--t-max", "1", "--seed", "4", "--base-splits", "train", "wide"]
    argv += ["--workers", "1", "--models", "m", "--out", "o", "--backend", "ray", "--address", "auto"]
    got = config_from_args(AggregateConfig, _parse("aggregate", *argv), train=dict(TRAIN_DEFAULTS))
    want = AggregateConfig(
        rounds=3, n_states=9, t_max=1.0, seed=4, base_splits=("train", "wide"), workers=1, models="m", out="o",
        backend="ray", address="auto",
    )  # fmt: skip
    assert got == want
    args = _parse("generate", "--split", "test", "wide", "--limit", "2", "--guesses", "paper_1", "--theta", "a,na")
    config = config_from_args(GenerateConfig, args, thetas=parse_thetas(args.theta))
    assert (config.thetas, config.split, config.limit, config.guesses) == (("a_na",), ("test", "wide"), 2, ("paper_1",))


def test_theta_is_one_pair_for_solve_and_repeatable_elsewhere():
    assert parse_thetas(_parse("solve", "--theta", "1,5", "--x0", "20", "18", "15", "18").theta) == ("a_na",)
    for command in ("generate", "gradients"):
        args = _parse(command, "--theta", "na_na", "1,1", "--theta", "na,a")
        assert parse_thetas(args.theta) == ("na_na", "a_a", "na_a")


@pytest.mark.parametrize("command", COMMANDS)
def test_every_flag_has_its_help_and_no_help_points_at_the_docs(command):
    parser = command_parser(command)
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    text = sub.format_help()
    assert "docs/" not in text and ".md" not in text
    for action in sub._actions:
        assert action.help, (command, action.option_strings)
