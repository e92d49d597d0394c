"""The vectorised env as a Stable-Baselines3 ``VecEnv``: each car of each game one sub-env.

Importing this module imports stable_baselines3; :mod:`intersection_env.adapters` exposes
:class:`SB3VecEnv` and :func:`~intersection_env.adapters.sb3_vec_env` without importing it first.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from .streams import check_seed, game_seeds
from .vector import INFO_KEYS, VectorIntersectionEnv

__all__ = ["SB3VecEnv"]

SETTABLE_ATTRS: tuple[str, ...] = ("theta", "reward_mode")
"""Attributes ``set_attr`` changes: the game of every sub-env, validated by the vector env."""


class SB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` of a :class:`VectorIntersectionEnv` of N games: sub-env 2i + j (of 2N) is car j + 1 of game i.

    Every car sees its own ego-first observation (2N, 7) float32, so one shared policy drives both.
    Same-step auto-reset with ``infos[k]["terminal_observation"]`` and ``"TimeLimit.truncated"`` as SB3
    expects; rewards float32 (2N,), dones (2N,) (a game's two cars end together). ``info_keys``: numeric
    infos (:data:`~intersection_env.vector.INFO_KEYS`) copied into every car's info dict (a Python loop
    over 2N dicts per key, so none by default). All sub-envs share one game object: ``get_attr`` and
    ``env_method`` act on it, ``set_attr`` changes :data:`SETTABLE_ATTRS` of all sub-envs at once.
    Picklable (a copy goes on from the same state).
    """

    def __init__(self, vec: VectorIntersectionEnv, info_keys: Sequence[str] = ()) -> None:
        if not isinstance(vec, VectorIntersectionEnv):
            raise ValueError(f"vec must be a VectorIntersectionEnv; got {type(vec).__name__}")
        unknown = [k for k in info_keys if k not in INFO_KEYS]
        if unknown:
            raise ValueError(f"info_keys {unknown} unknown; accepted: {tuple(INFO_KEYS)}")
        self.vec = vec
        self.info_keys = tuple(info_keys)
        self.render_mode = None
        self._actions: np.ndarray | None = None
        super().__init__(2 * vec.num_envs, vec.single_observation_space, vec.single_action_space)

    def reset(self) -> np.ndarray:
        """Start every game (seeded by :meth:`seed` if it was called since the last reset); obs (2N, 7)."""
        obs, infos = self.vec.reset(seed=self._seeds[0])
        self.reset_infos = self._infos(infos, np.zeros(self.vec.num_envs, dtype=bool), None)
        self._reset_seeds()
        self._reset_options()
        return obs.reshape(self.num_envs, -1)

    def seed(self, seed: int | None = None) -> list[int]:
        """Seed the next reset: game i from :func:`~intersection_env.vector.game_seed` (seed, i).

        Returns each sub-env's game seed (2N ints). A bad seed is a ValueError and changes nothing.
        """
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, np.uint32)[0])
        seed = check_seed(seed)
        seeds = np.repeat(game_seeds(seed, self.vec.num_envs), 2).tolist()
        self._seeds = [seed] * self.num_envs
        return seeds

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        """The step of the actions given to :meth:`step_async`: obs (2N, 7), rewards, dones (2N,), infos."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions)")
        a = self._actions
        self._actions = None
        if a.shape not in ((self.num_envs,), (self.num_envs, 1)):
            raise ValueError(
                f"actions must have shape ({self.num_envs},) or ({self.num_envs}, 1), one per car "
                f"(sub-env 2i + j is car j + 1 of game i); got shape {a.shape}"
            )
        obs, rewards, terminated, truncated, infos = self.vec.step(a.reshape(self.vec.num_envs, 2))
        ended = terminated | truncated
        return (
            obs.reshape(self.num_envs, -1),
            rewards.reshape(-1).astype(np.float32),
            np.repeat(ended, 2),
            self._infos(infos, ended, infos.get("final_observation"), truncated),
        )

    def _infos(self, infos, ended, final, truncated=None) -> list[dict[str, Any]]:
        """One dict per car: the chosen numeric infos and, at an episode's end, SB3's two keys."""
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key in self.info_keys:
            value = infos[key]
            per_car = (value if value.ndim == 2 else np.repeat(value[:, None], 2, axis=1)).reshape(-1).tolist()
            for info, v in zip(out, per_car, strict=True):
                info[key] = v
        for i in np.flatnonzero(ended).tolist():
            for j in (0, 1):
                out[2 * i + j]["terminal_observation"] = final[i, j]
                out[2 * i + j]["TimeLimit.truncated"] = bool(truncated[i])
        return out

    def close(self) -> None:
        pass

    def _indices(self, indices: int | Iterable[int] | None) -> list[int]:
        """Sub-env indices as SB3 takes them (None: all; negative from the end), or an IndexError."""
        idx = list(self._get_indices(indices))
        bad = [i for i in idx if isinstance(i, bool) or not isinstance(i, numbers.Integral)]
        if bad:
            raise IndexError(f"sub-env indices must be integers; got {bad[0]!r}")
        out_of_range = [i for i in idx if not -self.num_envs <= i < self.num_envs]
        if out_of_range:
            raise IndexError(
                f"sub-env index {out_of_range[0]} out of range for {self.num_envs} sub-envs (2 cars of "
                f"{self.vec.num_envs} games)"
            )
        return [int(i) % self.num_envs for i in idx]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the one game object behind every sub-env (all cars share it), once per index."""
        idx = self._indices(indices)
        value = self.render_mode if attr_name == "render_mode" else getattr(self.vec, attr_name)
        return [value for _ in idx]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Change ``theta`` or ``reward_mode`` of every game from the next step on (validated; all sub-envs)."""
        idx = self._indices(indices)
        if attr_name not in SETTABLE_ATTRS:
            raise ValueError(f"set_attr can change {SETTABLE_ATTRS} (the game every sub-env plays); got {attr_name!r}")
        if sorted(set(idx)) != list(range(self.num_envs)):
            raise ValueError("the sub-envs (cars) share one game object: set_attr applies to all or none")
        setattr(self.vec, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call the method once on the shared game object; its result is repeated for every index."""
        idx = self._indices(indices)
        result = getattr(self.vec, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]
