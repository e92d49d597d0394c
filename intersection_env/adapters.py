"""The vectorised env as MARL libraries take it: an SB3 ``VecEnv`` and a TorchRL ``EnvBase`` (docs/vector_env.md).

- :func:`sb3_vec_env` / ``IntersectionSB3VecEnv``: 2N sub-envs, each car one sub-env (sub-env 2i is game i's
  car_1, 2i+1 its car_2), every car seeing its ego-first observation, so one shared policy drives both.
- :func:`torchrl_env` / ``IntersectionTorchRLEnv``: batch size [N], the group "car" with keys
  ("car", "observation") [N, 2, 7], ("car", "action"), ("car", "reward") [N, 2, 1], ("car", "done" /
  "terminated" / "truncated") [N, 2, 1], the root "done" / "terminated" / "truncated" [N, 1] and the global
  "state" [N, 7] for centralised critics (the layout of TorchRL's PettingZoo wrapper).

stable_baselines3 and torchrl are imported only when an adapter is built, so ``intersection_env`` needs neither.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .vector import INFO_KEYS, VectorIntersectionEnv, game_seed

__all__ = ["sb3_vec_env", "torchrl_env"]

_CLASSES: dict[str, type] = {}


def sb3_vec_env(num_envs: int, info_keys: tuple[str, ...] = (), **kwargs: Any):
    """An SB3 ``VecEnv`` over ``VectorIntersectionEnv(num_envs, **kwargs)``: 2·num_envs sub-envs, one per car.

    Same-step auto-reset with ``infos[j]["terminal_observation"]`` (and ``"TimeLimit.truncated"``) as SB3
    expects; rewards float32 (2N,), dones (2N,) (a game's two cars end together). ``info_keys``: numeric
    infos (:data:`~intersection_env.vector.INFO_KEYS`) copied into every car's info dict (a Python loop
    over 2N dicts per key, so none by default). Wrap it in ``VecMonitor`` for episode statistics and in
    ``VecNormalize`` for the reward scaling the collision penalty calls for.
    """
    return _sb3_class()(VectorIntersectionEnv(num_envs, **kwargs), info_keys=info_keys)


def torchrl_env(num_envs: int, device: Any = "cpu", **kwargs: Any):
    """A TorchRL ``EnvBase`` over ``VectorIntersectionEnv(num_envs, **kwargs)`` with batch size [num_envs].

    Observations, rewards and the state are float32 tensors; continuous actions are ("car", "action")
    [N, 2, 1] float32 accelerations [m/s²], discrete ones [N, 2] int64 indices into ``action_grid``.
    """
    return _torchrl_class()(VectorIntersectionEnv(num_envs, **kwargs), device=device)


# ----------------------------------------------------------------------------------------------- SB3
def _sb3_class() -> type:
    if "sb3" in _CLASSES:
        return _CLASSES["sb3"]
    from stable_baselines3.common.vec_env import VecEnv

    class IntersectionSB3VecEnv(VecEnv):
        """SB3 ``VecEnv`` of a :class:`VectorIntersectionEnv`: sub-env 2i + j is car j + 1 of game i."""

        def __init__(self, vec: VectorIntersectionEnv, info_keys: tuple[str, ...] = ()) -> None:
            unknown = [k for k in info_keys if k not in INFO_KEYS]
            if unknown:
                raise ValueError(f"info_keys {unknown} unknown; accepted: {tuple(INFO_KEYS)}")
            self.vec = vec
            self.info_keys = tuple(info_keys)
            self.render_mode = None
            self._actions: np.ndarray | None = None
            super().__init__(2 * vec.num_envs, vec.single_observation_space, vec.single_action_space)

        def reset(self) -> np.ndarray:
            seed = self._seeds[0]
            obs, infos = self.vec.reset(seed=seed)
            self.reset_infos = self._infos(infos, np.zeros(self.vec.num_envs, dtype=bool), None)
            self._reset_seeds()
            self._reset_options()
            return obs.reshape(self.num_envs, -1)

        def seed(self, seed: int | None = None) -> list[int | None]:
            """Seed the next reset: game i from :func:`game_seed` (seed, i); returns each sub-env's game seed."""
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1, np.uint32)[0])
            self._seeds = [seed] * self.num_envs
            return [game_seed(seed, j // 2) for j in range(self.num_envs)]

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = np.asarray(actions)

        def step_wait(self):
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
            dones = np.repeat(terminated | truncated, 2)
            final = infos.get("final_observation")
            return (
                obs.reshape(self.num_envs, -1),
                rewards.reshape(-1).astype(np.float32),
                dones,
                self._infos(infos, terminated | truncated, final, truncated),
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

        def get_attr(self, attr_name: str, indices=None) -> list[Any]:
            """The attribute of the one game object behind every sub-env (all cars share it)."""
            value = getattr(self.vec, attr_name) if attr_name != "render_mode" else self.render_mode
            return [value for _ in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
            if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
                raise ValueError("the sub-envs (cars) share one game object: set_attr applies to all or none")
            setattr(self.vec, attr_name, value)

        def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
            """Call the method once on the shared game object; its result is repeated for every index."""
            result = getattr(self.vec, method_name)(*method_args, **method_kwargs)
            return [result for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [False for _ in self._get_indices(indices)]

    _CLASSES["sb3"] = IntersectionSB3VecEnv
    return IntersectionSB3VecEnv


# -------------------------------------------------------------------------------------------- TorchRL
def _torchrl_class() -> type:
    if "torchrl" in _CLASSES:
        return _CLASSES["torchrl"]
    import torch
    from tensordict import TensorDict
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase

    class IntersectionTorchRLEnv(EnvBase):
        """TorchRL ``EnvBase`` of a :class:`VectorIntersectionEnv`: batch [N], group "car" of 2 agents.

        The vector env resets a game in the ``step`` where it ends; the step returns its last
        observation (TorchRL's "next"), and the ``reset`` TorchRL then calls for it (``_reset`` mask)
        hands out the new episode's. A reset asked for a game in mid-episode draws a new episode for it.
        ``state`` is the global state (d1, v1, d2, v2, t, u1†, u2†) = car_1's observation.
        """

        def __init__(self, vec: VectorIntersectionEnv, device: Any = "cpu") -> None:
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
                car=Composite(reward=Unbounded(shape=(n, 2, 1), device=device), shape=(n, 2), device=device),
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
                car["reward"] = torch.as_tensor(rewards, dtype=torch.float32).view(n, 2, 1)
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

        def _step(self, tensordict) -> TensorDict:
            action = tensordict.get(("car", "action")).detach().cpu().numpy()
            obs, rewards, terminated, truncated, infos = self.vec.step(action)
            self._obs = obs
            ended = terminated | truncated
            self._ended = self._ended | ended
            last = obs
            if ended.any():
                last = np.where(ended[:, None, None], infos["final_observation"], obs)
            return self._out(last, terminated=terminated, truncated=truncated, rewards=rewards)

    _CLASSES["torchrl"] = IntersectionTorchRLEnv
    return IntersectionTorchRLEnv
