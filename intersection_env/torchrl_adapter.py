"""The vectorised env as a TorchRL ``EnvBase`` with batch size [N] and the agent group "car".

Importing this module imports torch, tensordict and torchrl; :mod:`intersection_env.adapters` exposes
:class:`TorchRLIntersectionEnv` and :func:`~intersection_env.adapters.torchrl_env` without importing them first.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .streams import check_seed
from .vector import VectorIntersectionEnv

__all__ = ["TorchRLIntersectionEnv"]


class TorchRLIntersectionEnv(EnvBase):
    """TorchRL ``EnvBase`` of a :class:`VectorIntersectionEnv`: batch [N], group "car" of 2 agents.

    Keys (the layout of TorchRL's PettingZoo wrapper): ("car", "observation") [N, 2, 7] float32;
    ("car", "action") [N, 2, 1] float32 accelerations [m/s²] (floating dtypes such as bfloat16 are
    converted exactly) or [N, 2] int64 indices into ``action_grid``; ("car", "reward") [N, 2, 1] float64 (the
    game's rewards as computed, not rounded on their way to a learner's returns);
    ("car", "done" / "terminated" / "truncated") [N, 2, 1] and the root ones [N, 1]; "state" [N, 7],
    the global state (d1, v1, d2, v2, t, u1†, u2†) = car_1's observation, for centralised critics.

    The vector env resets a game in the ``step`` where it ends; the step returns its last
    observation (TorchRL's "next"), and the ``reset`` TorchRL then calls for it (``_reset`` mask)
    hands out the new episode's. A reset asked for a game in mid-episode draws a new episode for it.
    Picklable (a copy goes on from the same state).
    """

    def __init__(self, vec: VectorIntersectionEnv, device: Any = "cpu") -> None:
        if not isinstance(vec, VectorIntersectionEnv):
            raise ValueError(f"vec must be a VectorIntersectionEnv; got {type(vec).__name__}")
        super().__init__(device=device, batch_size=torch.Size([vec.num_envs]))
        self.vec = vec
        n = vec.num_envs
        box = vec.single_observation_space
        low = torch.as_tensor(box.low).expand(n, 2, 7)
        high = torch.as_tensor(box.high).expand(n, 2, 7)
        obs = Bounded(low, high, shape=(n, 2, 7), dtype=torch.float32, device=device)
        state = Bounded(low[:, 0], high[:, 0], shape=(n, 7), dtype=torch.float32, device=device)
        self.observation_spec = Composite(
            car=Composite(observation=obs, shape=(n, 2), device=device), state=state, shape=(n,), device=device
        )
        if vec.action_grid is None:
            p = vec.params
            action = Bounded(p.u_min, p.u_max, shape=(n, 2, 1), dtype=torch.float32, device=device)
        else:
            action = Categorical(len(vec.action_grid), shape=(n, 2), dtype=torch.int64, device=device)
        self.action_spec = Composite(
            car=Composite(action=action, shape=(n, 2), device=device), shape=(n,), device=device
        )
        self.reward_spec = Composite(
            car=Composite(
                reward=Unbounded(shape=(n, 2, 1), dtype=torch.float64, device=device), shape=(n, 2), device=device
            ),
            shape=(n,),
            device=device,
        )

        def flags(*shape):
            return {
                k: Categorical(2, shape=shape, dtype=torch.bool, device=device)
                for k in ("done", "terminated", "truncated")
            }

        self.done_spec = Composite(
            **flags(n, 1), car=Composite(**flags(n, 2, 1), shape=(n, 2), device=device), shape=(n,), device=device
        )
        self._obs: np.ndarray | None = None  # the vector env's current observation (N, 2, 7)
        self._ended = np.zeros(n, dtype=bool)  # games the vector env reset since the last reset()
        self._pending_seed: int | None = None

    def _set_seed(self, seed: int | None) -> None:
        """Seed the next reset (game i from ``game_seed(seed, i)``); a bad seed is a ValueError and changes nothing."""
        seed = check_seed(seed)
        self._pending_seed = seed
        self._obs = None  # the next reset starts every game from the seed

    def _out(self, obs: np.ndarray, terminated=None, truncated=None, rewards=None) -> TensorDict:
        n = self.vec.num_envs
        zeros = np.zeros(n, dtype=bool)
        terminated = zeros if terminated is None else terminated
        truncated = zeros if truncated is None else truncated
        done = terminated | truncated
        t = {k: torch.as_tensor(v).view(n, 1) for k, v in (("terminated", terminated), ("truncated", truncated))}
        t["done"] = torch.as_tensor(done).view(n, 1)
        car = {"observation": torch.as_tensor(obs)}
        for key, value in t.items():
            car[key] = value.unsqueeze(1).expand(n, 2, 1).clone()
        if rewards is not None:
            car["reward"] = torch.as_tensor(rewards, dtype=torch.float64).view(n, 2, 1)
        return TensorDict(
            {**t, "car": TensorDict(car, batch_size=(n, 2)), "state": torch.as_tensor(obs[:, 0])},
            batch_size=(n,),
            device=self.device,
        )

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        mask = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(self.vec.num_envs, -1).any(-1)
            elif ("car", "_reset") in tensordict.keys(include_nested=True):
                mask = tensordict.get(("car", "_reset")).reshape(self.vec.num_envs, -1).any(-1)
        if self._obs is None or mask is None or (bool(mask.all()) and not self._ended.any()):
            self._obs, _ = self.vec.reset(seed=self._pending_seed)
            self._pending_seed = None
        else:  # games that ended were reset by the vector env's step; others asked for are reset now
            again = np.flatnonzero(mask.cpu().numpy() & ~self._ended)
            if again.size:
                self._obs = self._obs.copy()
                self._obs[again] = self.vec.reset_games(again)
        self._ended = np.zeros(self.vec.num_envs, dtype=bool)
        return self._out(self._obs.astype(np.float32, copy=False))

    def _actions(self, action: torch.Tensor) -> np.ndarray:
        """("car", "action") as a numpy array for the vector env (which checks shape and values)."""
        action = action.detach()
        continuous = self.vec.action_grid is None
        if continuous and action.is_floating_point() and action.dtype not in (torch.float32, torch.float64):
            action = action.to(torch.float32)  # bfloat16, float16, float8: exact in float32
        try:
            return action.cpu().numpy()
        except (TypeError, RuntimeError):
            accepted = "floating accelerations [m/s²]" if continuous else "integer indices into action_grid"
            raise ValueError(
                f"('car', 'action') must hold {accepted}; got dtype {action.dtype}, which has no numpy equivalent"
            ) from None

    def _step(self, tensordict) -> TensorDict:
        obs, rewards, terminated, truncated, infos = self.vec.step(self._actions(tensordict.get(("car", "action"))))
        self._obs = obs
        ended = terminated | truncated
        self._ended = self._ended | ended
        last = obs
        if ended.any():
            last = np.where(ended[:, None, None], infos["final_observation"], obs)
        return self._out(last, terminated=terminated, truncated=truncated, rewards=rewards)
