"""N games of the intersection stepped together in numpy array code: the native vectorised env.

:class:`VectorIntersectionEnv` runs ``num_envs`` independent games of the PettingZoo env
(:class:`intersection_env.IntersectionParallelEnv`) at once. Every transition, reward and
observation comes from the game core :mod:`intersection_env.game` (:func:`~intersection_env.game.step_rows`,
:func:`~intersection_env.game.observation`, :func:`~intersection_env.game.initial_state`), so each game
equals a PettingZoo env step for step, bit for bit (tests/test_vector_env.py); docs/vector_env.md.

Auto-reset is *same-step* (SB3's convention, gymnasium's ``AutoresetMode.SAME_STEP``): the ``step`` call in
which a game ends returns that game's first observation of its next episode; its last observation is in
``infos["final_observation"]`` and ``infos["_final_observation"]`` marks the games that ended.

Seeding: game i of ``reset(seed=s)`` draws its initial states from its own generator, the one
``parallel_env().reset(seed=game_seed(s, i))`` creates, and continues with it at every auto-reset as
that env does at ``reset()`` without a seed.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from numpy.typing import ArrayLike, NDArray

from .environment import IntersectionParallelEnv, check_theta
from .game import check_reward_mode, initial_state, observation_from_state, step_rows
from .params import ACTION_TYPES, AGENTS, DEFAULT_PARAMS, GameParams
from .rewards import _both_inside, _gap

__all__ = ["AUTORESET_MODE", "INFO_KEYS", "VectorIntersectionEnv", "game_seed"]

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

_BUFFER_EPISODES = 32
"""Initial states drawn ahead per game (one generator call per 32 episodes: the same stream as one per episode)."""


def game_seed(seed: int, index: int) -> int:
    """The PettingZoo env seed of game ``index`` of ``reset(seed=seed)``: a 64-bit integer from numpy's SeedSequence.

    ``SeedSequence(seed, spawn_key=(index,))``: independent streams for every (seed, index), and game i's
    seed does not depend on the number of games.
    """
    return int(np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(1, np.uint64)[0])


def _two_square(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(x² rounded, its exact rounding error): Dekker's splitting, exact for |x| < 1 (no overflow or underflow)."""
    p = x * x
    c = 134217729.0 * x  # 2^27 + 1
    hi = c - (c - x)
    lo = x - hi
    return p, ((hi * hi - p) + 2.0 * hi * lo) + lo * lo


def _hypot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """√(a² + b²) of non-negative finite arrays, rounded as CPython's ``math.hypot`` rounds it.

    The PettingZoo env's distance is ``math.hypot`` of the two gaps (:func:`rewards.car_distance_scalar`);
    ``np.hypot`` (libm) differs from it in the last bit for about 0.6 % of inputs. These are the steps of
    CPython's algorithm for two numbers (scale by a power of two, exact squares and sums, one
    differential correction), so the distance info is bit-identical; tests/test_vector_env.py checks
    it against ``math.hypot``. Not for subnormal inputs or ratios beyond 1e150 (gaps are neither).
    """
    top = np.maximum(a, b)
    scale = np.ldexp(1.0, -np.frexp(top)[1])
    sq_a, err_a = _two_square(a * scale)
    sq_b, err_b = _two_square(b * scale)
    s1 = 1.0 + sq_a
    s2 = s1 + sq_b
    frac1 = (0.0 + err_a) + err_b
    frac2 = (0.0 + ((1.0 - s1) + sq_a)) + ((s1 - s2) + sq_b)
    with np.errstate(invalid="ignore", divide="ignore"):  # top = 0: 0/0 below, replaced by 0
        h = np.sqrt(s2 - 1.0 + (frac1 + frac2))
        sq_h, err_h = _two_square(h)
        s3 = s2 - sq_h
        frac2 += (s2 - s3) - sq_h
        frac1 -= err_h
        h += (s3 - 1.0 + (frac1 + frac2)) / (2.0 * h)
        h /= scale
    h[top == 0.0] = 0.0
    return h


class VectorIntersectionEnv:
    """``num_envs`` games of the PettingZoo env stepped together, with same-step auto-reset (docs/vector_env.md).

    Parameters
    ----------
    num_envs : int >= 1
        Number of games N.
    theta : pair name ("a_na", ...) or 2 positive numbers
        True (θ1, θ2) of every game, as ``parallel_env(theta=...)`` accepts (default "na_na" = (5, 5)).
    reward_mode : "sampled" or "integrated"
        As the PettingZoo env (docs/game.md).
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

    Attributes: ``num_envs``, ``num_agents`` (2), ``agents`` (:data:`AGENTS`), ``observation_dim`` (7),
    ``action_grid`` ((A,) float64, None for continuous actions), ``params``, ``theta`` ((2,) float64),
    ``reward_mode``, ``action_type``, ``single_observation_space``, ``single_action_space`` and
    ``state_space`` (the PettingZoo env's spaces of one car and of :meth:`global_state` rows).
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
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1; got {num_envs!r}")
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
        self._theta = theta_pair
        self.theta = np.array(theta_pair)
        self.theta.setflags(write=False)
        self.action_grid = None if template.action_grid is None else np.array(template.action_grid)
        self.single_observation_space = template.observation_space(AGENTS[0])
        self.single_action_space = template.action_space(AGENTS[0])
        self.state_space = template.state_space
        self._x0_bounds = (template.initial_position_bound, template.initial_speed_bound)
        self._x0 = None if x0 is None else self._check_x0(x0, "x0")
        self._seed = self._check_seed(seed)
        self._n_steps = params.n_steps
        self._rngs: list[np.random.Generator] | None = None
        self._buffer: NDArray[np.float64] | None = None  # (K, N, 4) initial states drawn ahead
        self._buffer_pos = np.zeros(self.num_envs, dtype=np.int64)
        self._g: NDArray[np.float64] | None = None  # (7, N) global states (d1, v1, d2, v2, t, u1_prev, u2_prev)
        self._k = np.zeros(self.num_envs, dtype=np.int64)  # steps taken in each game's episode

    # ------------------------------------------------------------------ state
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
        seed = self._check_seed(seed)
        x0 = None if x0 is None else self._check_x0(x0, "x0")
        # --- validated: from here on nothing can fail
        if seed is not None:
            self._seed_games(seed)
        elif self._rngs is None:
            self._seed_games(self._seed if self._seed is not None else int(np.random.SeedSequence().entropy))
        n = self.num_envs
        self._g = self._fresh(np.arange(n)) if x0 is None else np.zeros((7, n))
        if x0 is not None:
            self._g[:4] = np.broadcast_to(x0, (n, 4)).T
        self._k = np.zeros(n, dtype=np.int64)
        infos = {
            "applied_action": np.zeros((n, 2)),
            "reward_effort": np.zeros((n, 2)),
            "reward_collision": np.zeros(n),
            "reward_terminal": np.zeros((n, 2)),
            **self._contact_infos(self._g[0], self._g[2]),
            "_final_observation": np.zeros(n, dtype=bool),
        }
        return observation_from_state(self._g.T), infos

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
        """
        g = self._require_reset()
        u = self._parse_actions(actions)  # (N, 2) float64, a new array
        # --- validated: from here on nothing can fail
        p, n = self.params, self.num_envs
        k = self._k + 1
        ended = k >= self._n_steps
        last = bool(ended[0]) if ended.all() or not ended.any() else ended
        (nd1, nv1, nd2, nv2), (e1, e2), collision, (t1, t2), (r1, r2) = step_rows(
            g[0], g[1], g[2], g[3], u[:, 0], u[:, 1], self._theta, p, last, self.reward_mode
        )
        new = np.empty((7, n))  # component-major: the core's inputs are contiguous rows
        new[0], new[1], new[2], new[3] = nd1, nv1, nd2, nv2
        new[4] = p.horizon * (k / self._n_steps)  # as the env: exactly T at the end
        new[5:7] = u.T
        rewards, effort, terminal = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
        rewards[:, 0], rewards[:, 1] = r1, r2
        effort[:, 0], effort[:, 1] = e1, e2
        terminal[:, 0], terminal[:, 1] = t1, t2
        infos = {
            "applied_action": u,
            "reward_effort": effort,
            "reward_collision": collision,
            "reward_terminal": terminal,
            **self._contact_infos(nd1, nd2),
            "_final_observation": ended,
        }
        obs = observation_from_state(new.T)
        self._g, self._k = new, k
        if last is not False:  # same-step autoreset of the games that ended
            infos["final_observation"] = obs
            games = np.flatnonzero(ended)
            if games.size == n:  # every game ends at T together (episodes have one length): no copies
                self._g, self._k = self._fresh(games), np.zeros(n, dtype=np.int64)
                obs = observation_from_state(self._g.T)
            else:
                self._g, self._k, obs = new.copy(), k.copy(), obs.copy()
                obs[games] = self._reset_games(games)
        return obs, rewards, ended, np.zeros(n, dtype=bool), infos

    def reset_games(self, games: ArrayLike) -> NDArray[np.float32]:
        """Start the next episode of ``games`` only (M game indices; the others go on); their observations (M, 2, 7).

        Each game draws its next initial state from its own generator, as a reset of that game alone would
        (for partial resets, e.g. TorchRL's ``_reset`` mask). Needs a :meth:`reset` first; indices outside
        [0, num_envs) are a ``ValueError``.
        """
        if self._g is None:
            raise RuntimeError("call reset() before reset_games()")
        idx = np.asarray(games)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"games must be a 1-D array of game indices (integers); got {games!r}")
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_envs):
            raise ValueError(f"game indices must be in [0, {self.num_envs}); got {idx.min()}…{idx.max()}")
        return self._reset_games(idx.astype(np.int64))

    def _reset_games(self, games: NDArray[np.int64]) -> NDArray[np.float32]:
        self._g[:, games] = self._fresh(games)
        self._k[games] = 0
        return observation_from_state(self._g[:, games].T)

    # --------------------------------------------------------------- helpers
    def _contact_infos(self, d1: NDArray[np.float64], d2: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        p = self.params
        return {
            "collision": _both_inside(d1, d2, p).astype(np.float64),
            "distance": _hypot(_gap(d1, p, np.maximum), _gap(d2, p, np.maximum)),
        }

    def _seed_games(self, seed: int) -> None:
        self._rngs = [seeding.np_random(game_seed(seed, i))[0] for i in range(self.num_envs)]
        self._buffer = None
        self._buffer_pos[:] = 0

    def _fresh(self, games: NDArray[np.int64]) -> NDArray[np.float64]:
        """(7, M) global states of ``games`` at the start of their next episode (t = 0, no previous actions)."""
        out = np.zeros((7, games.size))
        out[:4] = self._initial_states(games).T
        return out

    def _initial_states(self, games: NDArray[np.int64]) -> NDArray[np.float64]:
        """(M, 4) the next episode's initial states of ``games``: the constructor's x0, else each game's next draw."""
        if self._x0 is not None:
            return np.broadcast_to(self._x0, (self.num_envs, 4))[games]
        k_ahead = _BUFFER_EPISODES
        if self._buffer is None:
            self._buffer = np.empty((k_ahead, self.num_envs, 4))
            self._buffer_pos[:] = k_ahead
        stale = games[self._buffer_pos[games] >= k_ahead]
        for i in stale.tolist():  # initial_state(rng, size=K) is the same stream as K calls of initial_state(rng)
            self._buffer[:, i] = initial_state(self._rngs[i], self.params, size=k_ahead)
        self._buffer_pos[stale] = 0
        pos = self._buffer_pos[games]
        self._buffer_pos[games] = pos + 1
        return self._buffer[pos, games]

    def _parse_actions(self, actions: Any) -> NDArray[np.float64]:
        """(N, 2) float64 accelerations to apply (a new array), or a ValueError saying what is accepted."""
        a = np.asarray(actions)
        if a.shape == (self.num_envs, 2, 1):
            a = a[..., 0]
        if self.action_grid is None:
            if a.shape != (self.num_envs, 2):
                self._refuse(f"got shape {a.shape}")
            if a.dtype.kind not in "iuf":
                self._refuse(f"got dtype {a.dtype}")
            a = a.astype(np.float64, copy=False)
            if not np.isfinite(a).all():
                bad = np.argwhere(~np.isfinite(a))[0]
                self._refuse(f"got {a[tuple(bad)]} at game {bad[0]}, car {bad[1] + 1}")
            return np.clip(a, self.params.u_min, self.params.u_max)
        if a.shape != (self.num_envs, 2):
            self._refuse(f"got shape {a.shape}")
        if a.dtype.kind not in "iu":
            self._refuse(f"got dtype {a.dtype}")
        bad_index = (a < 0) | (a >= len(self.action_grid))
        if bad_index.any():
            bad = np.argwhere(bad_index)[0]
            self._refuse(f"got {a[tuple(bad)]} at game {bad[0]}, car {bad[1] + 1}")
        return self.action_grid[a]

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

    @staticmethod
    def _check_seed(seed: Any) -> int | None:
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer; got {seed!r}")
        return None if seed is None else int(seed)

    def _require_reset(self) -> NDArray[np.float64]:
        if self._g is None:
            raise RuntimeError("call reset() before step() or reading the state")
        return self._g

    def __repr__(self) -> str:
        return (
            f"VectorIntersectionEnv(num_envs={self.num_envs}, theta={self._theta}, reward_mode={self.reward_mode!r}, "
            f"action_type={self.action_type!r})"
        )
