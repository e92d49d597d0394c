"""N games of the intersection stepped together in numpy array code: the native vectorised env.

:class:`VectorIntersectionEnv` runs ``num_envs`` independent games of the PettingZoo env
(:class:`intersection_env.IntersectionParallelEnv`) at once. Every transition, reward and
observation comes from the game core :mod:`intersection_env.game` (:func:`~intersection_env.game.step_rows`,
:func:`~intersection_env.game.observation`, :func:`~intersection_env.game.initial_state`), so each game
equals a PettingZoo env step for step, bit for bit.

Auto-reset is *same-step* (SB3's convention, gymnasium's ``AutoresetMode.SAME_STEP``): the ``step`` call in
which a game ends returns that game's first observation of its next episode; its last observation is in
``infos["final_observation"]`` and ``infos["_final_observation"]`` marks the games that ended.

Seeding: game i of ``reset(seed=s)`` draws its initial states from the stream of the generator
``parallel_env().reset(seed=game_seed(s, i))`` creates, and continues with it at every auto-reset as
that env does at ``reset()`` without a seed. The N streams are held as arrays (numpy's SeedSequence and
PCG64 computed for all games at once, 32 bytes per game), checked against numpy's own generators once per
process; where they would differ the env uses one numpy generator per game instead.
"""

from __future__ import annotations

import numbers
import sys
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import theta_draw
from .environment import IntersectionParallelEnv, check_theta
from .game import OBS_INDEX, check_reward_mode, step_rows
from .params import ACTION_TYPES, AGENTS, DEFAULT_PARAMS, GameParams
from .rewards import body_distance, both_in_physical_zone, crossing_gap
from .streams import ArrayStreams, GeneratorStreams, check_seed, game_seed, game_streams

__all__ = ["AUTORESET_MODE", "INFO_KEYS", "MAX_NUM_ENVS", "VectorIntersectionEnv", "game_seed"]

AUTORESET_MODE = "same-step"
"""A game that ends is reset inside the same ``step`` call (its last observation in ``infos["final_observation"]``)."""

INFO_KEYS: dict[str, str] = {
    "applied_action": "(N, 2) accelerations applied after clipping [m/s²] (0 after reset)",
    "reward_effort": "(N, 2) −dt·u_i² of the step",
    "reward_collision": "(N,) the step's collision term (shared by both cars)",
    "reward_terminal": "(N, 2) c_i(x_K) on the last step, else 0",
    "collision": "(N,) 1.0 where the car bodies overlap at the new state, else 0.0",
    "distance": "(N,) distance between the car bodies at the new state [m]",
}
"""The numeric infos of the PettingZoo env, as arrays over the games (per car or shared)."""

_CHUNK = 4096
"""Games per pass of the game core in a step. Its temporaries are then arrays of 32 KB that the allocator
reuses from step to step (and that stay in cache); arrays of 128 KB and more would be mapped from the OS
and page-faulted in afresh at every step."""

MAX_NUM_ENVS = 2**22
"""Largest ``num_envs`` accepted (4,194,304 games)."""


def _refcount(slots: list[NDArray], i: int) -> int:
    return sys.getrefcount(slots[i])


def _calibrate() -> int | None:
    """What :func:`_refcount` gives for an array only its list refers to (it differs between Python versions),
    or None when reference counts cannot tell that from an array held elsewhere (then nothing is reused)."""
    if not hasattr(sys, "getrefcount"):
        return None
    slots = [np.empty(0)]
    alone = _refcount(slots, 0)
    held = slots[0]  # one reference more
    tells = _refcount(slots, 0) == alone + 1
    del held
    return alone if tells else None


_LIST_ONLY = _calibrate()


class _Recycled:
    """The arrays a step hands out, reused by a later step only once nothing else refers to them.

    A variable, a container, a view of the array and a tensor sharing its memory all hold a reference
    (CPython's reference count tells), so an array a caller still holds is never overwritten; one it
    dropped is filled again instead of a new one being allocated (each new array of some 100 KB would
    be page-faulted in afresh once the allocator has returned the last one to the OS). Up to
    :attr:`SLOTS` arrays per name; where reference counts cannot tell (other interpreters) every array is new.
    """

    SLOTS = 3

    def __init__(self) -> None:
        self._slots: dict[str, list[NDArray]] = {}

    def array(self, name: str, shape: tuple[int, ...], dtype: type = np.float64) -> NDArray:
        """An array of ``shape`` and ``dtype`` (contents undefined) that nothing outside refers to."""
        if _LIST_ONLY is None:
            return np.empty(shape, dtype)
        slots = self._slots.get(name)
        if slots is None:
            slots = self._slots[name] = []
        for i in range(len(slots)):
            if _refcount(slots, i) <= _LIST_ONLY:
                return slots[i]
        slots.append(np.empty(shape, dtype))
        if len(slots) > self.SLOTS:
            del slots[0]  # the oldest stays with whoever holds it
        return slots[-1]


def _theta_generator(seed: int) -> np.random.Generator:
    """The generator of the per-episode θ draws of games seeded with ``seed`` (a stream of its own)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0x7468657461])))


class VectorIntersectionEnv:
    """``num_envs`` games of the PettingZoo env stepped together, with same-step auto-reset.

    Parameters
    ----------
    num_envs : int in [1, MAX_NUM_ENVS]
        Number of games N (at most :data:`MAX_NUM_ENVS`).
    theta : pair name ("a_na", ...) or 2 positive numbers
        True (θ1, θ2) of every game, as ``parallel_env(theta=...)`` accepts (default "na_na" = (5, 5)).
    reward_mode : "sampled" or "integrated"
        As the PettingZoo env: the paper's dt·f(x_k, u_k), or ∫ f over the step.
    action_type : "continuous" or "discrete"
        Continuous actions are accelerations [m/s²] (finite; clipped to [u_min, u_max] like the env);
        discrete actions index ``action_grid``.
    params : GameParams, optional
        The game (default :data:`DEFAULT_PARAMS`).
    x0 : array (4,) or (N, 4), optional
        Initial joint state(s) (d1, v1, d2, v2) of every episode (|d| ≤ 1000 m, |v| ≤ 100 m/s), instead of
        drawing d_i ~ U[d0_low, d0_high], v_i = v0 from the games' generators.
    seed : int >= 0, optional
        Seed of the first ``reset()`` that is given none (see :func:`game_seed`).
    action_grid : sequence of accelerations, optional
        Discrete actions' accelerations (default the env's grid); only with ``action_type="discrete"``.
    theta_distribution : ThetaDistribution, name or sequence of θ pairs, optional
        Domain randomisation: every episode of every game draws its true (θ1, θ2) from it
        (:func:`intersection_env.theta_draw.theta_distribution`) with a generator seeded with the games'
        seed, so ``reset(seed=...)`` fixes them; ``episode_theta`` holds each game's current pair. Without it
        every game has ``theta``.

    Attributes: ``num_envs``, ``num_agents`` (2), ``agents`` (:data:`AGENTS`), ``observation_dim`` (7),
    ``action_grid`` ((A,) float64, None for continuous actions), ``params``, ``theta`` ((2,) float64) and
    ``reward_mode`` (both assignable, validated), ``action_type``, ``single_observation_space``,
    ``single_action_space`` and ``state_space`` (the PettingZoo env's spaces of one car and of
    :meth:`global_state` rows).
    """

    num_agents = 2
    observation_dim = 7
    agents = AGENTS

    def __init__(
        self,
        num_envs: int,
        theta: Any = "na_na",
        reward_mode: str = "sampled",
        action_type: str = "continuous",
        params: GameParams | None = None,
        x0: ArrayLike | None = None,
        seed: int | None = None,
        action_grid: ArrayLike | None = None,
        theta_distribution: Any = None,
    ) -> None:
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, numbers.Integral)
            or not 1 <= num_envs <= MAX_NUM_ENVS
        ):
            raise ValueError(f"num_envs must be an integer in [1, {MAX_NUM_ENVS:,}] (MAX_NUM_ENVS); got {num_envs!r}")
        params = DEFAULT_PARAMS if params is None else params
        if not isinstance(params, GameParams):
            raise ValueError(f"params must be a GameParams instance or None; got {type(params).__name__}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}; got {action_type!r}")
        check_reward_mode(reward_mode)
        theta_pair = check_theta(theta, "theta")
        # the PettingZoo env validates the rest and owns the spaces: one home for both
        template = IntersectionParallelEnv(
            params, theta=theta_pair, action_type=action_type, action_grid=action_grid, reward_mode=reward_mode
        )
        self.num_envs = int(num_envs)
        self.params = params
        self.reward_mode = reward_mode
        self.action_type = action_type
        self.theta = theta_pair
        self.action_grid = None if template.action_grid is None else np.array(template.action_grid)
        self.single_observation_space = template.observation_space(AGENTS[0])
        self.single_action_space = template.action_space(AGENTS[0])
        self.state_space = template.state_space
        self._x0_bounds = (template.initial_position_bound, template.initial_speed_bound)
        self._x0 = None if x0 is None else self._check_x0(x0, "x0")
        self._seed = check_seed(seed)
        self.theta_distribution = theta_draw.theta_distribution(theta_distribution)
        self._theta_rng: np.random.Generator | None = None
        self._theta_rows: NDArray[np.float64] | None = None  # (N, 2) per-game θ of this episode (distribution)
        self._n_steps = params.n_steps
        self._streams: ArrayStreams | GeneratorStreams | None = None  # the games' generators
        # (7, N) global states (d1, v1, d2, v2, t, u1_prev, u2_prev), updated in place by every step
        self._g: NDArray[np.float64] | None = None
        self._g32: NDArray[np.float32] | None = None  # (7, N) scratch: _g rounded to float32 (observations)
        self._k = np.zeros(self.num_envs, dtype=np.int64)  # steps taken in each game's episode
        self._out = _Recycled()
        self._chunks = [slice(a, min(a + _CHUNK, self.num_envs)) for a in range(0, self.num_envs, _CHUNK)]

    # ------------------------------------------------------------------ state
    @property
    def theta(self) -> NDArray[np.float64]:
        """(2,) float64 true (θ1, θ2) of every game (read-only). Assigning a pair as the constructor takes
        it (validated) changes the game from the next step on."""
        return self._theta_array

    @theta.setter
    def theta(self, value: Any) -> None:
        pair = check_theta(value, "theta")
        array = np.array(pair)
        array.setflags(write=False)
        self._theta, self._theta_array = pair, array
        if getattr(self, "theta_distribution", None) is not None:  # a fixed θ replaces the per-episode draw
            self.theta_distribution, self._theta_rows = None, None

    @property
    def episode_theta(self) -> NDArray[np.float64]:
        """(N, 2) float64 true (θ1, θ2) of each game's current episode (a copy): the draws of ``theta_distribution``,
        else ``theta`` in every row."""
        if self._theta_rows is None:
            return np.tile(self._theta_array, (self.num_envs, 1))
        return self._theta_rows.copy()

    @property
    def reward_mode(self) -> str:
        """ "sampled" or "integrated"; assigning one (validated) changes the rewards from the next step on."""
        return self._reward_mode

    @reward_mode.setter
    def reward_mode(self, value: str) -> None:
        self._reward_mode = check_reward_mode(value)

    @property
    def state(self) -> NDArray[np.float64]:
        """(N, 4) float64 joint states (d1, v1, d2, v2) [m, m/s] (a copy)."""
        return self._require_reset()[:4].T.copy()

    @property
    def time(self) -> NDArray[np.float64]:
        """(N,) t = T·k/K [s] of each game's current step (exactly T at an episode's end, as the env)."""
        return self._require_reset()[4].copy()

    @property
    def step_count(self) -> NDArray[np.int64]:
        """(N,) steps taken in each game's current episode."""
        return self._k.copy()

    def global_state(self) -> NDArray[np.float64]:
        """(N, 7) float64: the PettingZoo env's ``state()`` of each game, (d1, v1, d2, v2, t, u1_prev, u2_prev)."""
        return self._require_reset().T.copy()

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, x0: ArrayLike | None = None
    ) -> tuple[NDArray[np.float32], dict[str, NDArray]]:
        """Start a new episode in every game.

        ``seed``: reseed every game (game i from :func:`game_seed` (seed, i)); without one the games'
        generators continue (the first reset uses the constructor's seed, else fresh entropy).
        ``x0`` (4,) or (N, 4): this episode's initial states (later episodes use the constructor's x0 or draws).
        Returns observations (N, 2, 7) float32 and infos (:data:`INFO_KEYS`, at the initial state).
        """
        seed = check_seed(seed)
        x0 = None if x0 is None else self._check_x0(x0, "x0")
        # --- validated: from here on nothing can fail
        if seed is not None:
            self._streams = game_streams(seed, self.num_envs)
            self._theta_rng = _theta_generator(seed)
        elif self._streams is None:
            fresh = self._seed if self._seed is not None else int(np.random.SeedSequence().entropy)
            self._streams = game_streams(fresh, self.num_envs)
            self._theta_rng = _theta_generator(fresh)
        n = self.num_envs
        if self._g is None:
            self._g, self._g32 = np.empty((7, n)), np.empty((7, n), dtype=np.float32)
        if x0 is None:
            self._start_episodes(None)
        else:
            self._g[:4] = np.broadcast_to(x0, (n, 4)).T
            self._g[4:] = 0.0
            self._draw_theta(None)
        self._k[:] = 0
        infos = {
            "applied_action": np.zeros((n, 2)),
            "reward_effort": np.zeros((n, 2)),
            "reward_collision": np.zeros(n),
            "reward_terminal": np.zeros((n, 2)),
            "collision": np.empty(n),
            "distance": np.empty(n),
            "_final_observation": np.zeros(n, dtype=bool),
        }
        for rows in self._chunks:
            self._contact_into(self._g[0, rows], self._g[2, rows], infos["collision"][rows], infos["distance"][rows])
        return self._observe("obs"), infos

    def step(
        self, actions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, NDArray]]:
        """Advance every game by one decision step; games that end are reset in the same call.

        ``actions`` (N, 2): accelerations [m/s²] (continuous; finite, clipped to [u_min, u_max]) or
        integer indices into ``action_grid`` (discrete); column j is car j+1's.
        Returns observations (N, 2, 7) float32 (an ended game's first of the next episode), rewards
        (N, 2) float64, terminated (N,) (True at T), truncated (N,) (always False) and infos
        (:data:`INFO_KEYS` of the step, plus ``_final_observation`` (N,) and, when a game ended,
        ``final_observation`` (N, 2, 7) whose rows are valid where ``_final_observation``).

        The arrays are the caller's: a later step overwrites one only once nothing refers to it any more
        (then it refills it rather than allocate a new one; see :class:`_Recycled`).
        """
        g = self._require_reset()
        u = self._parse_actions(actions)  # (N, 2) float64, the applied_action info
        # --- validated: from here on nothing can fail
        p, n, k, out = self.params, self.num_envs, self._k, self._out
        k += 1
        ended = np.greater_equal(k, self._n_steps, out=out.array("ended", (n,), np.bool_))
        last = bool(ended[0]) if ended.all() or not ended.any() else ended
        rewards, effort, terminal = (out.array(name, (n, 2)) for name in ("rewards", "effort", "terminal"))
        collision, contact, distance = (out.array(name, (n,)) for name in ("collision", "contact", "distance"))
        per_game = self._theta_rows
        for rows in self._chunks:  # the core on slices of the games: small temporaries that stay in cache
            theta = self._theta if per_game is None else (per_game[rows, 0], per_game[rows, 1])
            (nd1, nv1, nd2, nv2), (e1, e2), coll, (t1, t2), (r1, r2) = step_rows(
                g[0, rows],
                g[1, rows],
                g[2, rows],
                g[3, rows],
                u[rows, 0],
                u[rows, 1],
                theta,
                p,
                last if last is True or last is False else last[rows],
                self.reward_mode,
            )
            g[0, rows], g[1, rows], g[2, rows], g[3, rows] = nd1, nv1, nd2, nv2  # in place: the core has read them
            rewards[rows, 0], rewards[rows, 1] = r1, r2
            effort[rows, 0], effort[rows, 1] = e1, e2
            terminal[rows, 0], terminal[rows, 1] = t1, t2
            collision[rows] = coll
            self._contact_into(nd1, nd2, contact[rows], distance[rows])
        np.divide(k, self._n_steps, out=g[4])
        g[4] *= p.horizon  # as the env: T·(k/K), exactly T at the end
        g[5:7] = u.T
        infos = {
            "applied_action": u,
            "reward_effort": effort,
            "reward_collision": collision,
            "reward_terminal": terminal,
            "collision": contact,
            "distance": distance,
            "_final_observation": ended,
        }
        obs = self._observe("final_observation" if last is not False else "obs")
        if last is not False:  # same-step autoreset of the games that ended
            infos["final_observation"] = obs
            if last is True:  # every game ends at T together (episodes have one length)
                self._start_episodes(None)
                k[:] = 0
                obs = self._observe("obs")
            else:
                obs = obs.copy()
                obs[ended] = self._reset_games(np.flatnonzero(ended))
        truncated = out.array("truncated", (n,), np.bool_)
        truncated[...] = False
        return obs, rewards, ended, truncated, infos

    def reset_games(self, games: ArrayLike) -> NDArray[np.float32]:
        """Start the next episode of ``games`` only (M game indices; the others go on); their observations (M, 2, 7).

        Each game draws its next initial state from its own generator, as a reset of that game alone would
        (for partial resets, e.g. TorchRL's ``_reset`` mask). Needs a :meth:`reset` first; indices outside
        [0, num_envs) or named twice are a ``ValueError`` (and change nothing).
        """
        if self._g is None:
            raise RuntimeError("call reset() before reset_games()")
        idx = np.asarray(games)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"games must be a 1-D array of game indices (integers); got {games!r}")
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_envs):
            raise ValueError(f"game indices must be in [0, {self.num_envs}); got {idx.min()}…{idx.max()}")
        unique, counts = np.unique(idx, return_counts=True)
        if (counts > 1).any():
            raise ValueError(
                f"game indices must be distinct (each game is reset once); got {unique[counts > 1].tolist()} "
                "more than once"
            )
        return self._reset_games(idx.astype(np.int64))

    def _reset_games(self, games: NDArray[np.int64]) -> NDArray[np.float32]:
        """Start the next episode of the distinct ``games``; their observations (M, 2, 7)."""
        self._start_episodes(games)
        self._k[games] = 0
        return self._g[:, games].T.astype(np.float32)[..., OBS_INDEX].reshape(games.size, 2, 7)

    # --------------------------------------------------------------- helpers
    def _contact_into(
        self,
        d1: NDArray[np.float64],
        d2: NDArray[np.float64],
        collision: NDArray[np.float64],
        distance: NDArray[np.float64],
    ) -> None:
        """The contact infos of positions d1, d2 (M,) written into ``collision`` and ``distance`` (M,)."""
        p = self.params
        collision[...] = both_in_physical_zone(d1, d2, p)
        distance[...] = body_distance(crossing_gap(d1, p, np.maximum), crossing_gap(d2, p, np.maximum), np.sqrt)

    def _start_episodes(self, games: NDArray[np.int64] | None) -> None:
        """Put ``games`` (distinct indices; None: all) at the start of their next episode: the constructor's x0,
        else each game's next draw; t = 0, no previous actions."""
        g = self._g
        if self._x0 is not None:
            x0 = np.broadcast_to(self._x0, (self.num_envs, 4))
            states = x0.T if games is None else x0[games].T
        else:
            states = self._streams.initial_states(games, self.params)
        if games is None:
            g[:4], g[4:] = states, 0.0
        else:
            g[:4, games], g[4:, games] = states, 0.0
        self._draw_theta(games)

    def _draw_theta(self, games: NDArray[np.int64] | None) -> None:
        """Draw the next episode's θ of ``games`` (None: all) from the distribution, if there is one."""
        dist = self.theta_distribution
        if dist is None:
            return
        if self._theta_rows is None:
            self._theta_rows = np.empty((self.num_envs, 2))
        if games is None:
            self._theta_rows[:] = dist.sample(self._theta_rng, self.num_envs)
        else:
            self._theta_rows[games] = dist.sample(self._theta_rng, len(games))

    def _observe(self, name: str) -> NDArray[np.float32]:
        """(N, 2, 7) float32: ``game.observation_from_state`` of every game's global state (a recycled ``name``)."""
        np.copyto(self._g32, self._g, casting="same_kind")  # each entry rounded to float32 once
        rows = self._out.array(name, (14, self.num_envs), np.float32)  # (component, game): the old layout
        np.take(self._g32, OBS_INDEX, axis=0, out=rows, mode="clip")  # valid indices: "clip" writes directly
        return rows.T.reshape(self.num_envs, 2, 7)

    def _parse_actions(self, actions: Any) -> NDArray[np.float64]:
        """(N, 2) float64 accelerations to apply (a recycled array), or a ValueError saying what is accepted."""
        a = np.asarray(actions)
        if a.shape == (self.num_envs, 2, 1):
            a = a[..., 0]
        if self.action_grid is None:
            if a.shape != (self.num_envs, 2):
                self._refuse(f"got shape {a.shape}")
            if a.dtype.kind not in "iuf":
                self._refuse(f"got dtype {a.dtype}")
            if a.dtype.kind == "f" and not (np.isfinite(a.min()) and np.isfinite(a.max())):  # NaN propagates
                bad = np.argwhere(~np.isfinite(a))[0]
                self._refuse(f"got {float(a[tuple(bad)])} at game {bad[0]}, car {bad[1] + 1}")
            u = self._out.array("applied_action", (self.num_envs, 2))
            np.copyto(u, a)  # float64 first, then clipped (the env's order)
            return np.clip(u, self.params.u_min, self.params.u_max, out=u)
        if a.shape != (self.num_envs, 2):
            self._refuse(f"got shape {a.shape}")
        if a.dtype.kind not in "iu":
            self._refuse(f"got dtype {a.dtype}")
        if a.min() < 0 or a.max() >= len(self.action_grid):
            bad = np.argwhere((a < 0) | (a >= len(self.action_grid)))[0]
            self._refuse(f"got {a[tuple(bad)]} at game {bad[0]}, car {bad[1] + 1}")
        return np.take(self.action_grid, a, out=self._out.array("applied_action", (self.num_envs, 2)), mode="clip")

    def _refuse(self, what: str) -> None:
        n = self.num_envs
        if self.action_grid is None:
            accepted = f"a float array of shape ({n}, 2): finite accelerations [m/s²] of (car_1, car_2) per game"
        else:
            accepted = (
                f"an integer array of shape ({n}, 2): indices in [0, {len(self.action_grid) - 1}] into action_grid "
                f"{tuple(self.action_grid.tolist())} of (car_1, car_2) per game"
            )
        raise ValueError(f"actions must be {accepted}; {what}")

    def _check_x0(self, x0: ArrayLike, what: str) -> NDArray[np.float64]:
        d_b, v_b = self._x0_bounds
        accepted = (
            f"an array of shape (4,) or ({self.num_envs}, 4) of finite (d1, v1, d2, v2) with |d| <= {d_b:g} m "
            f"and |v| <= {v_b:g} m/s"
        )
        try:
            arr = np.array(x0, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be {accepted}; got {x0!r}") from None
        if arr.shape not in ((4,), (self.num_envs, 4)):
            raise ValueError(f"{what} must be {accepted}; got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{what} must be {accepted}; got non-finite entries")
        if np.abs(arr[..., 0::2]).max() > d_b or np.abs(arr[..., 1::2]).max() > v_b:
            raise ValueError(f"{what} must be {accepted}; got entries out of bounds")
        arr.setflags(write=False)
        return arr

    def _require_reset(self) -> NDArray[np.float64]:
        if self._g is None:
            raise RuntimeError("call reset() before step() or reading the state")
        return self._g

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the arrays kept for reuse (an unpickled env starts with none)."""
        state = self.__dict__.copy()
        state["_out"] = _Recycled()
        return state

    def __repr__(self) -> str:
        return (
            f"VectorIntersectionEnv(num_envs={self.num_envs}, theta={self._theta}, reward_mode={self.reward_mode!r}, "
            f"action_type={self.action_type!r})"
        )
