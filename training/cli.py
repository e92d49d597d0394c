"""Command-line flags generated from the config dataclasses, and the one ``--theta`` convention.

A command's settings live in a frozen dataclass; each field that is a flag carries its help text in the field's
metadata (:func:`option`). :func:`add_config_arguments` turns those fields into argparse flags (name, type,
default and help from the field), and :func:`config_from_args` builds the dataclass back from the parsed
arguments, so a flag's default is always the dataclass default and its help is written once::

    @dataclass(frozen=True)
    class Config:
        steps: int = option(100, "game steps in all")
        grid: tuple[float, ...] = option((-5.0, 0.0, 3.0, 7.0, 10.0), "acceleration grid [m/s²]")
        plots: bool = option(True, "draw the figures")

    add_config_arguments(parser, Config)      # --steps N, --grid G [G ...], --plots / --no-plots
    config = config_from_args(Config, args)   # Config(...) with the values given, the defaults otherwise

Every command that takes θ pairs takes them the same way (:func:`add_theta_argument`): ``--theta T [T ...]``,
each T a pair name (``a_na``), two names (``a,na``) or two numbers (``1,5``); a command that plays one pair takes
exactly one. The flag may also be repeated (``--theta a_a --theta na_na``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from intersection_env.params import (
    HELD_OUT_THETA_PAIRS,
    THETA_LATTICE,
    THETA_PAIRS,
    paper_theta_pair,
    parse_theta_pair,
    theta_pair,
)
from training.errors import CLIError

__all__ = [
    "THETA_HELP",
    "THETA_SETS",
    "add_config_arguments",
    "add_theta_argument",
    "config_from_args",
    "finite_float",
    "flag_name",
    "non_negative_int",
    "option",
    "parse_thetas",
    "positive_float",
    "positive_int",
]

THETA_HELP = f"a pair name ({', '.join(THETA_PAIRS)}), two names such as a,na, or two numbers such as 1,5"
"""How a θ pair is written on the command line (car 1 first)."""

_HELP, _TYPE, _FLAG, _METAVAR, _CHOICES = "cli_help", "cli_type", "cli_flag", "cli_metavar", "cli_choices"
_SHOWN = "cli_shown"


def option(
    default: Any = dataclasses.MISSING,
    help: str = "",
    *,
    type: Callable[[str], Any] | None = None,
    flag: str | None = None,
    metavar: str | None = None,
    choices: Sequence[Any] | None = None,
    default_factory: Callable[[], Any] | Any = dataclasses.MISSING,
    shown: str | None = None,
) -> Any:
    """A dataclass field that is also a command-line flag (``--field-name`` unless ``flag`` is given).

    ``type`` parses one command-line word (default: from the field's annotation; a ``dict`` field needs one that
    turns a word into a (key, value) pair); ``choices`` limits the words; ``shown`` is the default as the help
    states it (default: the default's value), e.g. "the preset's" for a field that a preset fills in.
    """
    meta = {_HELP: help, _TYPE: type, _FLAG: flag, _METAVAR: metavar, _CHOICES: choices, _SHOWN: shown}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def flag_name(field: dataclasses.Field) -> str:
    """The flag of a config field: its ``flag`` metadata, else ``--`` and the name with dashes."""
    return field.metadata.get(_FLAG) or "--" + field.name.replace("_", "-")


def _annotation(cls: type, field: dataclasses.Field) -> Any:
    hints = typing.get_type_hints(cls)
    return hints.get(field.name, field.type)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None``, ``(tp, False)`` otherwise."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _word_parser(tp: Any) -> Callable[[str], Any]:
    if tp is bool:
        raise TypeError("bool fields are switches")
    if tp in (int, float, str):
        return {int: int, float: finite_float, str: str}[tp]
    raise TypeError(f"no command-line parser for {tp!r}: give option(type=...)")


def _default_text(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return " ".join(str(v) for v in value) if value else "none"
    return "none" if value is None else str(value)


def add_config_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    skip: Iterable[str] = (),
    only: Iterable[str] | None = None,
    shown: dict[str, str] | None = None,
) -> None:
    """Add one flag per :func:`option` field of dataclass ``cls`` (fields without help text are not flags).

    ``skip`` leaves fields out, ``only`` keeps just the fields it names; ``shown`` {field: text} overrides the
    default the help states (a command whose preset fills the field in). The parsed value is ``None`` when the
    flag is not given, so :func:`config_from_args` leaves the dataclass's own default (or a preset's) in place.
    ``bool`` fields become ``--x`` / ``--no-x``; ``tuple[T, ...]`` fields take one or more words (a repeated flag
    adds to them); ``dict`` fields one or more words, each a (key, value) pair; ``T | None`` fields take one word.
    """
    skip, keep, shown_by = set(skip), None if only is None else set(only), shown or {}
    for field in dataclasses.fields(cls):
        if field.name in skip or not field.metadata.get(_HELP) or (keep is not None and field.name not in keep):
            continue
        tp, _ = _strip_optional(_annotation(cls, field))
        default = field.default if field.default is not dataclasses.MISSING else None
        if field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        text = shown_by.get(field.name) or field.metadata.get(_SHOWN) or _default_text(default)
        kwargs: dict[str, Any] = {
            "dest": field.name,
            "default": None,
            "help": f"{field.metadata[_HELP]} (default: {text})".replace("%", "%%"),  # argparse formats help with %
        }
        if field.metadata.get(_METAVAR):
            kwargs["metavar"] = field.metadata[_METAVAR]
        if field.metadata.get(_CHOICES) is not None:
            kwargs["choices"] = list(field.metadata[_CHOICES])
        if tp is bool:
            parser.add_argument(flag_name(field), action=argparse.BooleanOptionalAction, **kwargs)
            continue
        word = field.metadata.get(_TYPE)
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            kwargs["type"] = word or _word_parser(args[0])
            many = len(args) == 2 and args[1] is Ellipsis
            kwargs["nargs"] = "+" if many else len(args)
            if many:
                kwargs["action"] = "extend"
        elif typing.get_origin(tp) is dict or tp is dict:
            if word is None:
                raise TypeError(f"{field.name}: a dict field needs option(type=...) giving a (key, value) pair")
            kwargs["type"], kwargs["nargs"] = word, "+"
        else:
            kwargs["type"] = word or _word_parser(tp)
        parser.add_argument(flag_name(field), **kwargs)


def config_from_args(cls: type, args: argparse.Namespace, base: Any = None, **extra: Any) -> Any:
    """The dataclass ``cls`` from parsed ``args``: the flags given override ``base`` (default: ``cls()``'s defaults).

    ``extra`` sets fields that are not flags. A ``ValueError`` of the dataclass's own checks is re-raised as a
    :class:`~training.errors.CLIError` naming the flag when the message names the field: when it starts with the
    field's name, or wherever it says ``<Class>.<field>`` (``Config.n_q must be <= Config.n_states`` becomes
    ``--n-q must be <= --n-states``).
    """
    given = {}
    for field in dataclasses.fields(cls):
        value = getattr(args, field.name, None)
        if value is not None and field.metadata.get(_HELP):
            tp, _ = _strip_optional(_annotation(cls, field))
            origin = typing.get_origin(tp)
            given[field.name] = tuple(value) if origin is tuple else dict(value) if dict in (origin, tp) else value
    given.update(extra)
    try:
        return dataclasses.replace(base, **given) if base is not None else cls(**given)
    except ValueError as err:
        message = str(err)
        for field in dataclasses.fields(cls):
            if field.name in given and message.startswith((f"{field.name} ", f"{field.name}:")):
                raise CLIError(f"{flag_name(field)}: {message.removeprefix(field.name).lstrip(': ')}") from None
        flags = {field.name: flag_name(field) for field in dataclasses.fields(cls) if field.metadata.get(_HELP)}
        named = re.compile(rf"\b{re.escape(cls.__name__)}\.(\w+)")
        raise CLIError(named.sub(lambda m: flags.get(m.group(1), m.group(0)), message)) from None


def finite_float(text: str) -> float:
    """A command-line word as a finite float (``nan`` and ``inf`` are refused)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"not a finite number: {text}")
    return value


finite_float.__name__ = "finite number"


def positive_float(text: str) -> float:
    """A command-line word as a finite float > 0."""
    value = finite_float(text)
    if value <= 0:
        raise ValueError(f"not > 0: {text}")
    return value


positive_float.__name__ = "number > 0"


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise ValueError(f"not >= {low}: {text}")
        return value

    parse.__name__ = f"whole number >= {low}"  # argparse names the type in its error
    return parse


positive_int = _int_at_least(1)
positive_int.__doc__ = "A command-line word as an integer >= 1."
non_negative_int = _int_at_least(0)
non_negative_int.__doc__ = "A command-line word as an integer >= 0 (a seed)."


THETA_SETS: dict[str, tuple[str, ...]] = {
    "lattice": tuple(n for n in THETA_LATTICE if theta_pair(n)[0] <= theta_pair(n)[1]),
    "held-out": HELD_OUT_THETA_PAIRS,
}
"""Words the data-set commands take for sets of θ pairs (``--theta lattice``): the lattice up to the swap of the
cars, and the held-out pairs."""


def add_theta_argument(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    many: bool = True,
    default: Sequence[str] | str | None = None,
    help: str | None = None,
    dest: str = "theta",
    required: bool = False,
) -> None:
    """The one ``--theta`` flag: ``--theta T [T ...]`` (``many``), else exactly one pair; see :data:`THETA_HELP`.

    Parse the words with :func:`parse_thetas`. ``default`` is shown in the help (``None``: every pair) unless the
    flag is ``required``.
    """
    shown = "all four" if default is None else _default_text(default)
    text = help or ("θ pairs, car 1 first" if many else "θ pair, car 1 first")
    text = f"{text}: {THETA_HELP}" + ("" if required else f" (default: {shown})")
    kwargs: dict[str, Any] = {"dest": dest, "metavar": "T", "default": None, "required": required, "help": text}
    if many:
        parser.add_argument("--theta", nargs="+", action="extend", **kwargs)
    else:
        parser.add_argument("--theta", **kwargs)


def parse_thetas(
    values: Sequence[str] | str | None, default: Sequence[str] | None = None, any_pair: bool = False
) -> tuple[str, ...]:
    """The θ-pair names of ``--theta`` words, in order, each once; ``default`` (the paper's four) when none are given.

    ``any_pair``: any θ pair in the accepted range (the data-set commands), and the words of :data:`THETA_SETS`
    (``lattice``: the 15 pairs θ1 <= θ2 of {1, …, 5}², the others being their mirror images; ``held-out``: the
    pairs off the lattice); else the paper's four only (what has per-pair networks). Raises
    :class:`~training.errors.CLIError` ``--theta: ...`` naming what is accepted.
    """
    parse = parse_theta_pair if any_pair else paper_theta_pair
    if values is None:
        return tuple(default if default is not None else THETA_PAIRS)
    words = [values] if isinstance(values, str) else list(values)
    names = []
    for word in words:
        if any_pair and word in THETA_SETS:
            names.extend(THETA_SETS[word])
            continue
        try:
            names.append(parse(word)[0])
        except ValueError as err:
            raise CLIError(f"--theta: {err}") from None
    return tuple(dict.fromkeys(names))
