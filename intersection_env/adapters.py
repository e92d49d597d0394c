"""The vectorised env as MARL libraries take it: an SB3 ``VecEnv`` and a TorchRL ``EnvBase``.

- :func:`sb3_vec_env` / :class:`SB3VecEnv` (module :mod:`intersection_env.sb3_adapter`): 2N sub-envs,
  each car one sub-env (sub-env 2i is game i's car_1, 2i+1 its car_2), every car seeing its ego-first
  observation, so one shared policy drives both.
- :func:`torchrl_env` / :class:`TorchRLIntersectionEnv` (module :mod:`intersection_env.torchrl_adapter`):
  batch size [N], the group "car" with keys ("car", "observation") [N, 2, 7], ("car", "action"),
  ("car", "reward") [N, 2, 1], ("car", "done" / "terminated" / "truncated") [N, 2, 1], the root "done" /
  "terminated" / "truncated" [N, 1] and the global "state" [N, 7] for centralised critics (the layout of
  TorchRL's PettingZoo wrapper).

Both classes are top-level (importable by name, picklable). stable_baselines3 and torchrl are imported
only when a class is first asked for (``from intersection_env.adapters import SB3VecEnv`` or a factory
call), so ``intersection_env`` and this module need neither.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .vector import VectorIntersectionEnv

if TYPE_CHECKING:
    from .sb3_adapter import SB3VecEnv
    from .torchrl_adapter import TorchRLIntersectionEnv

__all__ = ["SB3VecEnv", "TorchRLIntersectionEnv", "sb3_vec_env", "torchrl_env"]

_CLASSES = {"SB3VecEnv": ".sb3_adapter", "TorchRLIntersectionEnv": ".torchrl_adapter"}


def __getattr__(name: str) -> Any:
    """The adapter classes, their module (and so their library) imported at first use."""
    if name in _CLASSES:
        return getattr(importlib.import_module(_CLASSES[name], __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_CLASSES])


def sb3_vec_env(num_envs: int, info_keys: tuple[str, ...] = (), **kwargs: Any) -> SB3VecEnv:
    """An SB3 ``VecEnv`` over ``VectorIntersectionEnv(num_envs, **kwargs)``: 2·num_envs sub-envs, one per car.

    Same-step auto-reset with ``infos[j]["terminal_observation"]`` (and ``"TimeLimit.truncated"``) as SB3
    expects; rewards float32 (2N,), dones (2N,) (a game's two cars end together). ``info_keys``: numeric
    infos (:data:`~intersection_env.vector.INFO_KEYS`) copied into every car's info dict (a Python loop
    over 2N dicts per key, so none by default). Wrap it in ``VecMonitor`` for episode statistics and in
    ``VecNormalize`` for the reward scaling the collision penalty calls for.
    """
    from .sb3_adapter import SB3VecEnv

    return SB3VecEnv(VectorIntersectionEnv(num_envs, **kwargs), info_keys=info_keys)


def torchrl_env(num_envs: int, device: Any = "cpu", **kwargs: Any) -> TorchRLIntersectionEnv:
    """A TorchRL ``EnvBase`` over ``VectorIntersectionEnv(num_envs, **kwargs)`` with batch size [num_envs].

    Observations, rewards and the state are float32 tensors; continuous actions are ("car", "action")
    [N, 2, 1] float32 accelerations [m/s²], discrete ones [N, 2] int64 indices into ``action_grid``.
    """
    from .torchrl_adapter import TorchRLIntersectionEnv

    return TorchRLIntersectionEnv(VectorIntersectionEnv(num_envs, **kwargs), device=device)
