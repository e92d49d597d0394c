"""A policy learned by multi-agent PPO (``python -m training marl``), as a policy object for one car.

The learned network is shared by both cars (IPPO and MAPPO both train one actor): it reads a car's own
ego-first observation (the env's 7 floats: own d, own v, other d, other v, t, own u†, other u†) plus the
two θ of the game, known to both cars (complete information), and returns that car's acceleration.

:class:`MARLPolicy` is what :mod:`agents.policies`'s game-theoretic policies are to the evaluation:
``act(obs)`` on the 7-float observation returns ``np.array([u], float32)`` (continuous) or the grid
index (discrete), ``reset()`` starts an episode (the policy is memoryless: nothing to reset), so it
drives a car of the PettingZoo env, a :class:`intersection_env.single_agent.SingleCarEnv` opponent or
either seat of the evaluation. :meth:`MARLPolicy.act_batch` decides for many games at once
(observations (..., 7) or both cars' (..., 2, 7)), the path of the trainer and ``marl-report``.

A trained policy is a directory: ``policy.pt`` (the actor's torch state dict) and ``policy.json``
(everything needed to rebuild it: architecture, θ pair, action type and grid, the observation
normalisation, the game constants, and how it was trained). :meth:`MARLPolicy.save` /
:meth:`MARLPolicy.load` round-trip it exactly. Loading treats both files as untrusted: ``policy.pt`` is
read with ``torch.load(weights_only=True)`` (it never runs code), the architecture in ``policy.json`` is
bounded (:data:`MAX_HIDDEN_WIDTH`, :data:`MAX_HIDDEN_LAYERS`, :data:`MAX_ACTIONS`) before anything is
allocated, and every defect is one ``ValueError`` naming the file and the problem.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from agents.atomic import atomic_write
from intersection_env.params import (
    ACTION_TYPES,
    AGENTS,
    DEFAULT_ACTION_GRID,
    DEFAULT_PARAMS,
    GameParams,
    paper_theta_pair,
)

__all__ = [
    "FORMAT_NAME",
    "MARL_POLICY_DIR",
    "MAX_ACTIONS",
    "MAX_HIDDEN_LAYERS",
    "MAX_HIDDEN_WIDTH",
    "OBS_CENTER",
    "OBS_SCALE",
    "MARLPolicy",
    "PolicyConfig",
    "PolicyNet",
    "check_hidden",
    "features",
    "load_matching",
    "load_untrusted",
    "read_config",
    "read_state_dict",
    "shipped_policy_dirs",
]

FORMAT_NAME = "intersection-marl-policy"
FORMAT_VERSION = 1
MARL_POLICY_DIR = Path(str(resources.files("agents") / "marl_policies")).resolve()
"""The shipped learned policies, one directory ``<algo>_<theta>`` each (``agents/marl_policies``, package data)."""

OBS_CENTER: tuple[float, ...] = (40.0, 18.0, 40.0, 18.0, 1.5, 0.0, 0.0)
"""Centre of each observation entry (own d, own v, other d, other v, t, own u†, other u†) [m, m/s, s, m/s²]."""
OBS_SCALE: tuple[float, ...] = (20.0, 5.0, 20.0, 5.0, 1.5, 5.0, 5.0)
"""Scale of each entry: positions run 15 → ~70 m, speeds stay near 18 m/s, t ∈ [0, 3] s, u ∈ [−5, 10] m/s²."""
GAP_SCALE = 5.0
"""The gap own d − other d enters as a feature of its own, divided by 5 m: who goes first hinges on
metres of gap, a 20th of the positions' normalised range, which a small network resolves slowly."""
THETA_CENTER, THETA_SCALE = 3.0, 2.0
"""θ ∈ {1, 5} enters the network as (θ − 3)/2 ∈ {−1, +1}."""
N_FEATURES = len(OBS_CENTER) + 3
MAX_HIDDEN_WIDTH = 4096
"""Largest hidden layer width accepted (from a file or in code): a 4096-wide layer is 64 MB of float32."""
MAX_HIDDEN_LAYERS = 8
"""Most hidden layers accepted: with :data:`MAX_HIDDEN_WIDTH`, at most ~0.5 GB of weights."""
MAX_ACTIONS = 256
"""Most discrete actions (grid values) accepted."""
MAX_JSON_BYTES = 1 << 20
"""Largest ``policy.json`` read (a real one is ~1 KB)."""


def _short(x: Any, limit: int = 60) -> str:
    text = repr(x)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(x: Any, whole: bool = False) -> bool:
    kinds = (int, np.integer) if whole else (int, float, np.integer, np.floating)
    return isinstance(x, kinds) and not isinstance(x, (bool, np.bool_))


def check_hidden(hidden: Any) -> tuple[int, ...]:
    """``hidden`` as a tuple of layer widths, or a ``ValueError``: 1 … :data:`MAX_HIDDEN_LAYERS` whole numbers
    in [1, :data:`MAX_HIDDEN_WIDTH`] (checked before any network is allocated)."""
    ok = isinstance(hidden, (list, tuple)) and 1 <= len(hidden) <= MAX_HIDDEN_LAYERS
    if not ok or not all(_is_number(h, whole=True) and 1 <= h <= MAX_HIDDEN_WIDTH for h in hidden):
        raise ValueError(
            f"hidden must be 1 to {MAX_HIDDEN_LAYERS} whole-number layer widths in [1, {MAX_HIDDEN_WIDTH}]; "
            f"got {_short(hidden)}"
        )
    return tuple(int(h) for h in hidden)


def _grid(grid: Any) -> tuple[float, ...]:
    """The action grid as a tuple of floats, or a ``ValueError``: 1 … :data:`MAX_ACTIONS` finite accelerations."""
    ok = isinstance(grid, (list, tuple)) and 1 <= len(grid) <= MAX_ACTIONS and all(_is_number(u) for u in grid)
    if not ok or not all(math.isfinite(u) for u in grid):
        raise ValueError(f"action_grid must be 1 to {MAX_ACTIONS} finite accelerations [m/s²]; got {_short(grid)}")
    return tuple(float(u) for u in grid)


def features(obs: ArrayLike, own_theta: ArrayLike, other_theta: ArrayLike) -> torch.Tensor:
    """Network input of observations (..., 7), float32 (..., 10): the normalised entries, the gap and the two θ.

    (obs − OBS_CENTER)/OBS_SCALE, (own d − other d)/GAP_SCALE, (own θ − 3)/2, (other θ − 3)/2.

    ``own_theta`` / ``other_theta`` broadcast against obs[..., 0] (θ of the observing car and of the other).
    """
    x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
    if x.shape[-1:] != (len(OBS_CENTER),):
        raise ValueError(f"observations must have shape (..., 7); got {tuple(x.shape)}")
    center = torch.tensor(OBS_CENTER, dtype=torch.float32)
    scale = torch.tensor(OBS_SCALE, dtype=torch.float32)
    own = torch.as_tensor(np.array(np.broadcast_to(np.asarray(own_theta, dtype=np.float32), x.shape[:-1])))
    other = torch.as_tensor(np.array(np.broadcast_to(np.asarray(other_theta, dtype=np.float32), x.shape[:-1])))
    th = (torch.stack([own, other], dim=-1) - THETA_CENTER) / THETA_SCALE
    gap = (x[..., 0:1] - x[..., 2:3]) / GAP_SCALE
    return torch.cat([(x - center) / scale, gap, th], dim=-1)


@dataclass(frozen=True)
class PolicyConfig:
    """Everything :class:`PolicyNet` and :class:`MARLPolicy` are rebuilt from (``policy.json``)."""

    theta: str = "na_na"
    """θ pair the policy was trained for (car 1 first)."""
    action_type: str = "continuous"
    action_grid: tuple[float, ...] = DEFAULT_ACTION_GRID
    """Accelerations [m/s²] of the discrete actions (used when ``action_type="discrete"``)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor (tanh): 1 … MAX_HIDDEN_LAYERS of them, each ≤ MAX_HIDDEN_WIDTH."""
    action_scale: float = 5.0
    """Continuous: u = action_scale · a [m/s²] for the network's output a (a = 0 coasts); clipped to [u_min, u_max]."""
    params: dict[str, float] = field(default_factory=DEFAULT_PARAMS.to_dict)
    """Game constants (GameParams.to_dict()) the policy was trained under."""
    algo: str = "ippo"
    training: dict[str, Any] = field(default_factory=dict)
    """How the policy was trained (command-line settings, steps, seconds); informative only."""

    def __post_init__(self) -> None:
        name, _ = paper_theta_pair(self.theta)
        object.__setattr__(self, "theta", name)
        if self.action_type not in ACTION_TYPES:
            raise ValueError(f"unknown action_type {self.action_type!r}; accepted: {', '.join(ACTION_TYPES)}")
        object.__setattr__(self, "action_grid", _grid(self.action_grid))
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        scale = self.action_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (0 < scale < math.inf):
            raise ValueError(f"action_scale must be a finite number > 0; got {scale!r}")
        if not isinstance(self.algo, str) or not self.algo:
            raise ValueError(f"algo must be a name (ippo, mappo); got {self.algo!r}")
        if not isinstance(self.training, dict):
            raise ValueError(f"training must be a JSON object; got {type(self.training).__name__}")
        if not isinstance(self.params, dict):
            raise ValueError(f"params must be a JSON object of game constants; got {type(self.params).__name__}")
        try:
            GameParams.from_dict(self.params)  # validates
        except (TypeError, ValueError) as err:
            raise ValueError(f"params: {err}") from None

    @property
    def game_params(self) -> GameParams:
        return GameParams.from_dict(self.params)

    @property
    def n_outputs(self) -> int:
        """1 (the mean action) for continuous actions, the grid size (logits) for discrete ones."""
        return 1 if self.action_type == "continuous" else len(self.action_grid)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["action_grid"], d["hidden"] = list(self.action_grid), list(self.hidden)
        return d


class PolicyNet(nn.Module):
    """The shared actor: features (..., 10) → mean action (..., 1) and log std (1,), or logits (..., A)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = N_FEATURES
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        out = nn.Linear(width, config.n_outputs)
        with torch.no_grad():  # small last layer: the initial policy is close to coasting / uniform
            out.weight.mul_(0.01)
            out.bias.zero_()
        self.body = nn.Sequential(*layers, out)
        self.log_std = nn.Parameter(torch.full((1,), math.log(0.5))) if config.action_type == "continuous" else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class MARLPolicy:
    """One car driven by a learned shared actor (see the module docstring).

    Parameters
    ----------
    net : PolicyNet
        The actor (shared, read-only: :meth:`for_agent` copies share it).
    config : PolicyConfig
    agent : {"car_1", "car_2"}
        The car this object drives in :meth:`act` (its own θ and the other's are taken from ``config.theta``).
    """

    def __init__(self, net: PolicyNet, config: PolicyConfig, agent: str = "car_1") -> None:
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; accepted: {', '.join(AGENTS)}")
        self.net, self.config, self.agent = net.eval(), config, agent
        self.index = AGENTS.index(agent)
        self.params = config.game_params
        self.theta = paper_theta_pair(config.theta)[1]
        self.grid = np.asarray(config.action_grid, dtype=np.float64)
        self.action_type = config.action_type

    def for_agent(self, agent: str) -> MARLPolicy:
        """The same learned actor driving ``agent``."""
        return MARLPolicy(self.net, self.config, agent)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (nothing to do: the policy is a function of the current observation)."""

    # ------------------------------------------------------------------ acting
    def accelerations(self, obs: ArrayLike, car: ArrayLike | None = None) -> NDArray[np.float64]:
        """Deterministic accelerations [m/s²] for observations (..., 7) of cars ``car`` (0/1, broadcast).

        ``car`` defaults to this object's car; for both cars' observations (..., 2, 7) pass ``car=[0, 1]``.
        Continuous: clip(action_scale · mean); discrete: the grid value of the largest logit (ties: first).
        """
        obs = np.asarray(obs, dtype=np.float32)
        car = np.asarray(self.index if car is None else car, dtype=np.intp)
        theta = np.asarray(self.theta, dtype=np.float32)
        with torch.no_grad():
            out = self.net(features(obs, theta[car], theta[1 - car])).numpy().astype(np.float64)
        if self.action_type == "continuous":
            p = self.params
            return np.clip(self.config.action_scale * out[..., 0], p.u_min, p.u_max)
        return self.grid[np.argmax(out, axis=-1)]

    def act_batch(self, obs: ArrayLike, car: ArrayLike | None = None) -> NDArray:
        """Env actions for observations (..., 7): float32 (..., 1) accelerations, or int grid indices (...)."""
        u = self.accelerations(obs, car)
        if self.action_type == "continuous":
            return u.astype(np.float32)[..., None]
        return np.abs(u[..., None] - self.grid).argmin(axis=-1)

    def act(self, observation: ArrayLike) -> NDArray[np.float32] | int:
        """This car's action for its 7-float observation: ``np.array([u], float32)`` or the grid index."""
        obs = np.asarray(observation, dtype=np.float32).reshape(-1)
        if obs.shape != (7,) or not np.isfinite(obs).all():
            raise ValueError(f"{self.agent}: observation must be 7 finite floats; got {np.asarray(observation)!r}")
        a = self.act_batch(obs)
        return a if self.action_type == "continuous" else int(a)

    def __call__(self, observation: ArrayLike) -> NDArray[np.float32] | int:
        return self.act(observation)

    # ------------------------------------------------------------- persistence
    def save(self, directory: str | Path) -> Path:
        """Write ``policy.pt`` and ``policy.json`` into ``directory`` (created), each atomically; returns it."""
        directory = Path(directory)
        buf = io.BytesIO()  # serialised first: a failed write is then an OSError, the old file left whole
        torch.save(self.net.state_dict(), buf)
        atomic_write(directory / "policy.pt", buf.getvalue())
        meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "config": self.config.to_dict()}
        atomic_write(directory / "policy.json", (json.dumps(meta, indent=1, allow_nan=False) + "\n").encode())
        return directory

    @classmethod
    def load(cls, directory: str | Path, agent: str = "car_1", params: GameParams | None = None) -> MARLPolicy:
        """The policy saved in ``directory`` driving ``agent``; refused under other game constants than ``params``.

        Raises ``FileNotFoundError`` when a file is missing and ``ValueError`` naming the file and the problem
        when one is damaged, of another format, names an architecture beyond the bounds, or does not match.
        """
        directory = Path(directory)
        meta_path, pt_path = directory / "policy.json", directory / "policy.pt"
        if not meta_path.is_file() or not pt_path.is_file():
            raise FileNotFoundError(f"{directory} is not a saved MARL policy (needs policy.json and policy.pt)")
        config = read_config(meta_path)
        if params is not None:
            diff = params.mismatch(config.params)
            if diff:
                raise ValueError(f"{directory} was trained under other game constants ({diff}); refusing to use it")
        net = PolicyNet(config)
        load_matching(net, read_state_dict(pt_path), pt_path)
        return cls(net, config, agent)

    def __repr__(self) -> str:
        return f"MARLPolicy({self.config.algo}, theta={self.config.theta!r}, agent={self.agent!r})"


def read_config(path: str | Path) -> PolicyConfig:
    """The :class:`PolicyConfig` in a ``policy.json``; ``ValueError`` naming the file when it is not a valid one."""
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_JSON_BYTES:
        raise ValueError(f"{path}: {size:,} bytes; a policy.json is at most {MAX_JSON_BYTES:,} bytes")
    try:
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not an {FORMAT_NAME} file (not UTF-8 JSON: {err})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: not an {FORMAT_NAME} file (a JSON {type(meta).__name__}, not an object)")
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f'{path}: not an {FORMAT_NAME} file (no "format": "{FORMAT_NAME}")')
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: {FORMAT_NAME} version {meta.get('format_version')!r}; accepted: {FORMAT_VERSION}")
    config = meta.get("config")
    if not isinstance(config, dict):
        raise ValueError(f'{path}: "config" must be a JSON object of the policy\'s settings; got {_short(config)}')
    names = [f.name for f in fields(PolicyConfig)]
    unknown = sorted(set(config) - set(names))
    if unknown:
        raise ValueError(f"{path}: unknown config key(s) {unknown}; accepted: {', '.join(names)}")
    try:
        return PolicyConfig(**config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {err}") from None


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict of tensors saved by ``torch.save``, loaded without running code (``weights_only=True``).

    ``ValueError`` naming the file when it is damaged, truncated, empty, holds Python objects other than
    tensors and plain containers (refused unread), or is not a mapping of names to tensors.
    """
    path = Path(path)
    obj = load_untrusted(path)
    if not isinstance(obj, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()):
        raise ValueError(f"{path}: not a state dict (a mapping of parameter names to tensors)")
    return obj


def load_untrusted(path: str | Path) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, every failure one ``ValueError`` naming the file."""
    import pickle
    import re
    import warnings

    path = Path(path)
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": noise next to the one error line
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"unsupported(?: global:)? GLOBAL (\S+)", str(err), re.IGNORECASE)
        if found:
            why = f"it holds a Python object ({found.group(1)}), not only tensors and plain data; refused unread"
        else:
            why = "not a torch.save file of tensors and plain data"
    except EOFError:
        why = "empty or truncated"
    except OSError as err:
        why = f"damaged or truncated ({err.strerror or _first_line(err)})"
    except Exception as err:  # any other parse failure of a file from outside: one message, not a traceback
        why = f"damaged or truncated ({type(err).__name__}: {_first_line(err)})"
    raise ValueError(f"{path}: cannot be read: {why}")


def load_matching(module: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """``module.load_state_dict(state)`` after checking names and shapes; ``ValueError`` naming ``path`` otherwise."""
    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if got != want:
        missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
        shapes = [f"{k} {got[k]} (expected {want[k]})" for k in want if k in got and got[k] != want[k]]
        parts = [f"missing {missing}"] * bool(missing) + [f"unexpected {extra}"] * bool(extra) + shapes[:3]
        raise ValueError(f"{path}: does not match the architecture in policy.json: {'; '.join(parts)}")
    bad = [k for k, v in state.items() if not v.is_floating_point() or not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{path}: parameters {bad[:3]} are not finite floating-point numbers")
    module.load_state_dict(state)


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return _short(lines[0], 120).strip("'\"") if lines else type(err).__name__


def shipped_policy_dirs(root: str | Path = MARL_POLICY_DIR) -> list[Path]:
    """Directories of saved policies under ``root`` (sorted; empty when there are none)."""
    root = Path(root)
    return sorted(p.parent for p in root.glob("*/policy.json")) if root.is_dir() else []
