"""training/cli.py: flags generated from a config dataclass, and the one --theta convention."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from training.cli import (
    add_config_arguments,
    add_theta_argument,
    config_from_args,
    option,
    parse_thetas,
    positive_int,
)
from training.errors import CLIError


@dataclass(frozen=True)
class _Config:
    steps: int = option(100, "game steps in all", type=positive_int)
    rate: float = option(0.5, "learning rate")
    grid: tuple[float, ...] = option((-5.0, 0.0, 10.0), "acceleration grid [m/s²]")
    plots: bool = option(True, "draw the figures")
    name: str | None = option(None, "a label")
    internal: int = 7  # no help text: not a flag

    def __post_init__(self) -> None:
        if self.rate > 1:
            raise ValueError(f"rate must be <= 1 (got {self.rate})")


class _Raise(argparse.ArgumentParser):
    def error(self, message):
        raise CLIError(message)


def _parse(argv: list[str]) -> tuple[argparse.Namespace, argparse.ArgumentParser]:
    p = _Raise(prog="x")
    add_config_arguments(p, _Config)
    return p.parse_args(argv), p


def test_defaults_come_from_the_dataclass():
    args, p = _parse([])
    assert config_from_args(_Config, args) == _Config()
    text = p.format_help()
    for flag, default in [("--steps", "100"), ("--rate", "0.5"), ("--grid", "-5.0 0.0 10.0"), ("--name", "none")]:
        assert flag in text and f"(default: {default})" in text
    assert "--no-plots" in text and "--internal" not in text


def test_given_flags_override_and_types_follow_the_annotations():
    args, _ = _parse(["--steps", "3", "--grid", "1", "2", "--no-plots", "--name", "run", "--rate", "0.25"])
    c = config_from_args(_Config, args)
    assert c == _Config(steps=3, rate=0.25, grid=(1.0, 2.0), plots=False, name="run")
    assert isinstance(c.grid, tuple) and isinstance(c.steps, int)


def test_flags_override_a_preset_and_extra_sets_non_flags():
    base = _Config(steps=9, rate=0.1)
    args, _ = _parse(["--rate", "0.2"])
    assert config_from_args(_Config, args, base=base, internal=1) == _Config(steps=9, rate=0.2, internal=1)


@pytest.mark.parametrize("argv", [["--rate", "nan"], ["--rate", "inf"], ["--steps", "0"], ["--steps", "1.5"]])
def test_bad_words_are_refused_by_the_parser(argv):
    with pytest.raises(CLIError, match=argv[0]):
        _parse(argv)


def test_the_dataclass_check_is_reported_with_the_flag():
    args, _ = _parse(["--rate", "2"])
    with pytest.raises(CLIError, match=r"^--rate: must be <= 1 \(got 2.0\)"):
        config_from_args(_Config, args)


def test_theta_takes_several_words_or_repeats_and_parses_every_spelling():
    p = _Raise(prog="x")
    add_theta_argument(p)
    args = p.parse_args(["--theta", "a_a", "1,5", "--theta", "na,a", "a_a"])
    assert parse_thetas(args.theta) == ("a_a", "a_na", "na_a")
    assert parse_thetas(p.parse_args([]).theta) == ("a_a", "a_na", "na_a", "na_na")
    with pytest.raises(CLIError, match=r"^--theta: "):
        parse_thetas(["2,3"])


def test_single_theta_takes_exactly_one_word():
    p = _Raise(prog="x")
    add_theta_argument(p, many=False, default="na_na")
    assert parse_thetas(p.parse_args(["--theta", "a,na"]).theta) == ("a_na",)
    assert "(default: na_na)" in p.format_help()
    with pytest.raises(CLIError):
        p.parse_args(["--theta", "a_a", "na_na"])


def _pair(text: str) -> tuple[str, float]:
    key, _, value = text.partition("=")
    return key, float(value)


@dataclass(frozen=True)
class _Preset:
    weights: dict[str, float] | None = option(None, "weight by name", type=_pair, flag="--weight", shown="the preset's")
    lr: float = option(0.1, "learning rate")
    lr_final: float = option(0.01, "final learning rate")

    def __post_init__(self) -> None:
        if self.lr_final > 1:
            raise ValueError(f"lr_final must be <= 1 (got {self.lr_final})")


def test_dict_fields_take_key_value_words_and_a_shown_default():
    p = _Raise(prog="x")
    add_config_arguments(p, _Preset)
    args = p.parse_args(["--weight", "a=1", "b=2.5"])
    assert config_from_args(_Preset, args).weights == {"a": 1.0, "b": 2.5}
    assert "(default: the preset's)" in p.format_help() and "(default: none)" not in p.format_help()


def test_a_check_names_the_flag_of_its_own_field_not_of_a_field_named_like_its_prefix():
    p = _Raise(prog="x")
    add_config_arguments(p, _Preset)
    with pytest.raises(CLIError, match=r"^--lr-final: must be <= 1"):
        config_from_args(_Preset, p.parse_args(["--lr", "0.2", "--lr-final", "2"]))


@dataclass(frozen=True)
class _Sizes:
    n_states: int = option(4, "states drawn")
    n_q: int = option(1, "states with exact Q")
    seed: int = option(0, "seed")
    grid: tuple[float, ...] = (0.0,)  # not a flag

    def __post_init__(self) -> None:
        if self.n_q > self.n_states:
            raise ValueError(f"_Sizes.n_q must be <= _Sizes.n_states = {self.n_states} (got {self.n_q})")
        if self.seed < 0:
            raise ValueError(f"_Sizes.seed must be >= 0 (got {self.seed}; _Sizes.grid {self.grid})")


def test_a_message_naming_class_fields_names_their_flags():
    p = _Raise(prog="x")
    add_config_arguments(p, _Sizes)
    with pytest.raises(CLIError, match=r"^--n-q must be <= --n-states = 2 \(got 3\)$"):
        config_from_args(_Sizes, p.parse_args(["--n-states", "2", "--n-q", "3"]))
    # a field that is not a flag keeps its name: there is no flag to point at
    with pytest.raises(CLIError, match=r"^--seed must be >= 0 \(got -1; _Sizes\.grid \(0\.0,\)\)$"):
        config_from_args(_Sizes, p.parse_args(["--seed", "-1"]))


def test_a_required_theta_has_no_default():
    p = _Raise(prog="x")
    add_theta_argument(p, many=False, required=True)
    assert parse_thetas(p.parse_args(["--theta", "na_na"]).theta) == ("na_na",)
    assert "(default" not in p.format_help()
    with pytest.raises(CLIError, match="--theta"):
        p.parse_args([])
