"""PettingZoo environment of the two-car uncontrolled intersection.

A thin, seeded shell over the game's functional core :mod:`intersection_env.game`: the initial
state, every transition, reward and observation come from it, the same functions the rollout
engine, the agents' action values and the Nash solver's replay call. See
:class:`IntersectionParallelEnv` for the spec.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from .dynamics import clip_scalar
from .game import REWARD_MODES, check_reward_mode, observation_scalar, step_scalar
from .game import initial_state as random_initial_state
from .params import ACTION_TYPES, AGENTS, DEFAULT_ACTION_GRID, DEFAULT_PARAMS, GameParams, parse_theta_pair
from .rewards import car_distance_scalar, physical_collision_scalar

__all__ = [
    "AGENTS",
    "DEFAULT_ACTION_GRID",
    "DEFAULT_THETA",
    "ENV_ID",
    "MAX_INITIAL_POSITION",
    "MAX_INITIAL_SPEED",
    "RESET_OPTIONS",
    "REWARD_MODES",
    "IntersectionParallelEnv",
    "check_theta",
    "env",
    "parallel_env",
    "raw_env",
]

ENV_ID = "intersection_env/UncontrolledIntersection-v0"
"""Id of the environment in PettingZoo's registries (``pettingzoo.make("parallel", ENV_ID)``)."""

DEFAULT_THETA = (5.0, 5.0)
"""True aggressiveness (θ1, θ2) when none is given: both non-aggressive, the paper's cautious default."""

MAX_INITIAL_POSITION = 1000.0
"""Largest |d_i| [m] accepted in ``reset(options={"initial_state": ...})``."""

MAX_INITIAL_SPEED = 100.0
"""Largest |v_i| [m/s] accepted in ``reset(options={"initial_state": ...})``."""

RESET_OPTIONS = ("initial_state", "theta")
"""Keys understood in ``reset(options=...)``."""

RENDER_MODES = ("human", "rgb_array")


def _fmt(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


def _finite_vector(value: Any, length: int, what: str, accepted: str) -> tuple[float, ...]:
    """``value`` as ``length`` finite Python floats, or a ValueError saying what is accepted."""
    if isinstance(value, (str, bytes, Mapping)):
        raise ValueError(f"{what} must be {accepted}; got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {accepted}; got {value!r}") from None
    if arr.shape != (length,):
        raise ValueError(f"{what} must be {accepted}; got shape {arr.shape}: {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be {accepted}; got non-finite entries {value!r}")
    return tuple(arr.tolist())


def check_theta(value: Any, what: str) -> tuple[float, float]:
    """(θ1, θ2) as floats: 2 positive finite numbers, or a named pair such as "a_na" / ("a", "na").

    Anything else is a ``ValueError`` naming ``what`` and what is accepted (shared by the vector env)."""
    accepted = (
        "2 positive finite numbers (θ1, θ2), e.g. (1, 5), or a named pair such as 'a_na' or ('a', 'na'); "
        "1 = aggressive (a), 5 = non-aggressive (na)"
    )
    if isinstance(value, str) or (isinstance(value, (tuple, list)) and any(isinstance(v, str) for v in value)):
        try:
            return parse_theta_pair(value)[1]
        except ValueError:
            raise ValueError(f"{what} must be {accepted}; got {value!r}") from None
    theta = _finite_vector(value, 2, what, accepted)
    if min(theta) <= 0:
        raise ValueError(f"{what} must be {accepted}; got {_fmt(theta)}")
    return theta  # type: ignore[return-value]


class IntersectionParallelEnv(ParallelEnv):
    """Two cars at an uncontrolled intersection (Chen et al., ICRA 2021), as a PettingZoo ``ParallelEnv``.

    ## Description

    Car 1 drives along a horizontal road, car 2 along a vertical one; both roads have
    length R = 70 m and cross at R/2. Each car chooses its acceleration every dt = 0.05 s
    for T = 3 s (60 steps). A car wants to get its speed back to 18 m/s at T and to spend
    little effort, and pays a large penalty while *both* cars are inside their danger
    zones at once. How early a car starts to worry is its private aggressiveness θ
    (1 = aggressive, 5 = non-aggressive): car i's danger zone is
    d_i ∈ [R/2 − θ_i·W/2, R/2 + W/2 + L]. All physics and rewards are
    :mod:`intersection_env.game`.

    ## Action Space

    ``action_type="continuous"`` (default): ``Box(-5, 10, shape=(1,), float32)``, the
    acceleration [m/s²]. Arrays of shape ``(1,)`` or ``()`` and plain numbers are accepted;
    a finite value outside [−5, 10] is clipped to it (the game's admissible set) and the
    applied value is reported in ``infos[agent]["applied_action"]``.
    ``action_type="discrete"``: ``Discrete(len(action_grid))``, action k applies
    acceleration ``action_grid[k]``; default grid (−5, 0, 3, 7, 10) m/s².

    ## Observation Space

    ``Box(low, high, shape=(7,), float32)``, ego first (car 2 sees its own entries first):

    | index | observation                                   | unit | bounds        |
    | ----- | --------------------------------------------- | ---- | ------------- |
    | 0     | own position d (front, along own road)        | m    | ±d_max        |
    | 1     | own speed v                                   | m/s  | ±v_max        |
    | 2     | other car's position d                        | m    | ±d_max        |
    | 3     | other car's speed v                           | m/s  | ±v_max        |
    | 4     | time t = k·dt                                 | s    | [0, T]        |
    | 5     | own previous applied acceleration (0 at t=0)  | m/s² | [u_min, u_max]|
    | 6     | other's previous applied acceleration         | m/s² | [u_min, u_max]|

    The bounds can never be violated: d_max = D + V·T + U·T²/2 + 1 and v_max = V + U·T + 1
    with D = 1000 m and V = 100 m/s the largest accepted initial |d| and |v| and
    U = max(|u_min|, |u_max|). ``state()`` is the global state, float64, shape (7,):
    (d1, v1, d2, v2, t, u1_prev, u2_prev), with ``state_space`` of the same bounds.

    ## Rewards

    At step k (state x_k, applied actions u_k), car i receives
    r_i,k = dt·f_i(x_k, u_k; θ*) with f_i = −u_i² − b·C(x_k; θ*) (b = 1e4), plus the terminal
    reward c_i(x_60) = α·d_i − (v_i − 18)² on the last step (``reward_mode="sampled"``, the
    paper's, default). With ``reward_mode="integrated"`` the running part is ∫ f_i over the step
    under the step's constant accelerations instead (the effort term is the same, the collision
    term −b·∫C ds follows the cars through the zone's sharp edges).
    ``infos[agent]`` holds (all floats)
    ``applied_action``, ``reward_effort`` = −dt·u_i², ``reward_collision`` = −dt·b·C(x_k)
    (integrated: −b·∫C ds), ``reward_terminal`` (0 before the last step) — the reward is their sum — and
    ``collision`` (1.0 when the car bodies overlap at the new state, else 0.0) and ``distance``
    (between the car bodies at the new state, m). The episode return is the car's value v_i.

    ## Starting State

    d_i ~ U[15, 20] m (independently, from the env's seeded generator), v_i = 18 m/s, previous
    accelerations 0. ``reset(options={"initial_state": (d1, v1, d2, v2)})`` sets it exactly
    (|d| ≤ 1000 m, |v| ≤ 100 m/s); ``options={"theta": (θ1, θ2)}`` sets the true θ for that
    episode (else the constructor's). Other option keys are ignored with a warning (PettingZoo's
    ``api_test`` passes one), so a misspelt key is reported, not silently used.

    ## Episode End

    Both cars terminate together after T/dt = 60 steps (``terminations`` True, ``truncations``
    False); then ``agents`` is empty and ``step`` raises ``RuntimeError`` until ``reset``.
    Collisions do not end the episode: they are paid for through the collision term.

    ## Arguments

    ``params``: :class:`GameParams` (default :data:`DEFAULT_PARAMS`, the paper's game);
    ``dt``, ``horizon``: overrides of ``params.dt`` and ``params.horizon`` [s];
    ``theta``: default true (θ1, θ2), default (5, 5) (numbers, or a pair name such as "a_na");
    ``reward_mode``: "sampled" (default) or "integrated" (see Rewards);
    ``action_type``: "continuous" or "discrete";
    ``action_grid``: accelerations of the discrete actions (only with "discrete");
    ``render_mode``: None, "rgb_array" (``render()`` returns an H×W×3 uint8 image) or "human"
    (a matplotlib window; without a display it warns once and shows nothing).
    Bad arguments, actions and options raise ``ValueError`` and leave the env unchanged.
    """

    metadata = {  # noqa: RUF012 - PettingZoo's API declares it a class attribute
        "name": "uncontrolled_intersection_v0",
        "render_modes": list(RENDER_MODES),
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(
        self,
        params: GameParams = DEFAULT_PARAMS,
        *,
        dt: float | None = None,
        horizon: float | None = None,
        theta: Sequence[float] = DEFAULT_THETA,
        action_type: str = "continuous",
        action_grid: Sequence[float] | None = None,
        render_mode: str | None = None,
        reward_mode: str = "sampled",
    ) -> None:
        if not isinstance(params, GameParams):
            raise ValueError(f"params must be a GameParams instance; got {type(params).__name__}")
        overrides = {}
        for name, value in (("dt", dt), ("horizon", horizon)):
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"{name} must be a number of seconds or None; got {value!r}")
                overrides[name] = float(value)
        params = dataclasses.replace(params, **overrides) if overrides else params  # GameParams validates
        self._default_theta = check_theta(theta, "theta")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}; got {action_type!r}")
        if action_type == "continuous" and action_grid is not None:
            raise ValueError("action_grid is only used with action_type='discrete'; leave it None for 'continuous'")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}; got {render_mode!r}")
        grid = None
        if action_type == "discrete":
            accepted = f"a non-empty sequence of finite accelerations in [{params.u_min:g}, {params.u_max:g}] m/s²"
            raw = DEFAULT_ACTION_GRID if action_grid is None else action_grid
            try:
                arr = np.asarray(raw, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"action_grid must be {accepted}; got {raw!r}") from None
            if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"action_grid must be {accepted}; got {raw!r}")
            if arr.min() < params.u_min or arr.max() > params.u_max:
                raise ValueError(f"action_grid must be {accepted}; got {_fmt(arr.tolist())}")
            grid = tuple(arr.tolist())

        self.params = params
        """The game's constants (:class:`GameParams`)."""
        self.reward_mode = check_reward_mode(reward_mode)
        """How the running reward of a step is computed: "sampled" or "integrated"."""
        self.action_type = action_type
        self.action_grid: tuple[float, ...] | None = grid
        """Accelerations of the discrete actions [m/s²], or None for continuous actions."""
        self.render_mode = render_mode
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []

        # Spaces are built once; observation_space(agent) returns the same object every call.
        self.initial_position_bound = max(MAX_INITIAL_POSITION, abs(params.d0_low), abs(params.d0_high))
        self.initial_speed_bound = max(MAX_INITIAL_SPEED, abs(params.v0))
        u_abs, horizon_s = max(abs(params.u_min), abs(params.u_max)), params.horizon
        d_max = self.initial_position_bound + self.initial_speed_bound * horizon_s + 0.5 * u_abs * horizon_s**2 + 1.0
        v_max = self.initial_speed_bound + u_abs * horizon_s + 1.0
        low = [-d_max, -v_max, -d_max, -v_max, 0.0, params.u_min, params.u_min]
        high = [d_max, v_max, d_max, v_max, horizon_s, params.u_max, params.u_max]
        obs_space = gymnasium.spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
        self.state_space = gymnasium.spaces.Box(np.array(low), np.array(high), dtype=np.float64)
        if grid is None:
            act_space = gymnasium.spaces.Box(params.u_min, params.u_max, shape=(1,), dtype=np.float32)
        else:
            act_space = gymnasium.spaces.Discrete(len(grid))
        # one space object per agent, so that seeding one agent's space does not seed the other's
        self.observation_spaces = {a: obs_space if a == AGENTS[0] else _copy_space(obs_space) for a in AGENTS}
        self.action_spaces = {a: act_space if a == AGENTS[0] else _copy_space(act_space) for a in AGENTS}

        self._np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None
        # The episode's state as Python floats: the game model's *_scalar kernels then cost a few µs a step.
        self._x: tuple[float, float, float, float] | None = None  # joint state (d1, v1, d2, v2)
        self._theta: tuple[float, float] = self._default_theta
        self._n_steps = params.n_steps
        self._k = 0  # steps taken in this episode
        self._u_prev = (0.0, 0.0)
        self._renderer = None
        self._window = None

    # ------------------------------------------------------------------ API
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The observation space of ``agent`` (the same object on every call)."""
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        """The action space of ``agent`` (the same object on every call)."""
        return self.action_spaces[self._known(agent)]

    @property
    def np_random(self) -> np.random.Generator:
        """The env's random generator (seeded by ``reset(seed=...)``)."""
        if self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random()
        return self._np_random

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        if not isinstance(value, np.random.Generator):
            raise ValueError(f"np_random must be a numpy.random.Generator; got {type(value).__name__}")
        self._np_random, self._np_random_seed = value, -1

    @property
    def np_random_seed(self) -> int | None:
        """The seed of :attr:`np_random` (-1 when it was set from outside)."""
        return self._np_random_seed

    @property
    def theta(self) -> tuple[float, float]:
        """True aggressiveness (θ1, θ2) of the current episode."""
        return self._theta

    @property
    def step_count(self) -> int:
        """Steps taken in the current episode (0 after reset, T/dt at the end)."""
        return self._k

    @property
    def time(self) -> float:
        """t = k·dt [s], computed as T·k/n so that it is exactly T at the end."""
        return self.params.horizon * (self._k / self._n_steps)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, float]]]:
        """Start an episode.

        Parameters
        ----------
        seed : int >= 0, optional
            Reseeds the env's generator; the same seed gives the same episode.
        options : dict, optional
            ``initial_state``: (d1, v1, d2, v2) [m, m/s], finite, |d| ≤ 1000, |v| ≤ 100;
            ``theta``: (θ1, θ2), positive and finite. See the class docstring.

        Returns
        -------
        observations, infos
            Dicts keyed by agent; infos carry the same keys as after a step (terms 0).
        """
        initial_state, theta = self._parse_options(options)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer; got {seed!r}")
        # --- validated: from here on nothing can fail
        if seed is not None or self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random(None if seed is None else int(seed))
        if initial_state is None:
            self._x = tuple(random_initial_state(self._np_random, self.params).tolist())
        else:
            self._x = initial_state  # type: ignore[assignment]
        self._theta = self._default_theta if theta is None else theta
        self._k = 0
        self._u_prev = (0.0, 0.0)
        self.agents = list(AGENTS)
        d1, _, d2, _ = self._x
        collided = float(physical_collision_scalar(d1, d2, self.params))
        distance = car_distance_scalar(d1, d2, self.params)
        infos = {a: self._info(0.0, 0.0, 0.0, 0.0, collided, distance) for a in AGENTS}
        if self.render_mode == "human":
            self.render()
        return self._observations(), infos

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance both cars by one decision step.

        Parameters
        ----------
        actions : dict
            One action per live agent (``car_1`` and ``car_2``): an acceleration [m/s²]
            (continuous) or an index into ``action_grid`` (discrete).

        Returns
        -------
        observations, rewards, terminations, truncations, infos
            Dicts keyed by agent (see the class docstring).
        """
        if not self.agents:
            raise RuntimeError(
                "the episode is over (or reset() was never called): call reset() before step(); "
                f"an episode has {self.params.n_steps} steps"
            )
        if type(actions) is not dict and not isinstance(actions, Mapping):
            raise ValueError(
                f"actions must be a dict {{agent: action}} for agents {AGENTS}; got {type(actions).__name__}"
            )
        if len(actions) != 2 or AGENTS[0] not in actions or AGENTS[1] not in actions:
            unknown = [a for a in actions if a not in AGENTS]
            missing = [a for a in AGENTS if a not in actions]
            raise ValueError(
                f"actions must have exactly one entry per live agent {AGENTS}; "
                f"unknown agent(s): {unknown}, missing agent(s): {missing}"
            )
        raw = (self.parse_action(AGENTS[0], actions[AGENTS[0]]), self.parse_action(AGENTS[1], actions[AGENTS[1]]))
        # --- validated: from here on nothing can fail
        p = self.params
        u1, u2 = clip_scalar(raw[0], p), clip_scalar(raw[1], p)
        self._k += 1
        done = self._k >= self._n_steps
        x, (r_eff1, r_eff2), r_coll, (term1, term2), (r1, r2) = step_scalar(
            self._x, u1, u2, self._theta, p, done, self.reward_mode
        )
        self._x = x
        self._u_prev = (u1, u2)
        d1, _, d2, _ = x
        collided = 1.0 if physical_collision_scalar(d1, d2, p) else 0.0
        distance = car_distance_scalar(d1, d2, p)
        info1 = self._info(u1, r_eff1, r_coll, term1, collided, distance)
        info2 = self._info(u2, r_eff2, r_coll, term2, collided, distance)
        c1, c2 = AGENTS
        rewards = {c1: r1, c2: r2}
        terminations = {c1: done, c2: done}
        truncations = {c1: False, c2: False}
        observations = self._observations()
        if done:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, {c1: info1, c2: info2}

    def state(self) -> NDArray[np.float64]:
        """Global state (d1, v1, d2, v2, t, u1_prev, u2_prev), float64 shape (7,)."""
        x = self._require_reset()
        return np.array([*x, self.time, *self._u_prev])

    def render(self) -> NDArray[np.uint8] | None:
        """An H×W×3 uint8 image ("rgb_array"), or draw into a matplotlib window ("human")."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        x = self._require_reset()
        from .render import HumanWindow, IntersectionRenderer  # matplotlib only when rendering

        if self._renderer is None:
            self._renderer = IntersectionRenderer(self.params)
        frame = self._renderer.frame(x, self.time, self._theta)
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = HumanWindow(title="uncontrolled intersection", fps=self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        """Close the human-mode window, if any."""
        if self._window is not None:
            self._window.close()
            self._window = None

    # -------------------------------------------------------------- helpers
    def parse_action(self, agent: str, action: Any) -> float:
        """The acceleration [m/s²] an action asks for (before clipping), or a ValueError naming ``agent``.

        Continuous: a finite number, or an array of shape (1,) or (); discrete: an integer index
        into ``action_grid``. Does not change the env.
        """
        if self.action_grid is None:
            if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
                value = action.item()  # the common case, e.g. action_space.sample()
            elif type(action) is float:
                value = action
            else:
                value = self._number(agent, action)
            if not math.isfinite(value):
                raise ValueError(
                    f"action for {agent} must be a finite acceleration in [{self.params.u_min:g}, "
                    f"{self.params.u_max:g}] m/s² (others are clipped); got {value}"
                )
            return value
        grid = self.action_grid
        if type(action) is int or (isinstance(action, (int, np.integer)) and not isinstance(action, (bool, np.bool_))):
            index = int(action)
        elif isinstance(action, np.ndarray) and action.shape in ((), (1,)) and action.dtype.kind in "iu":
            index = int(action.reshape(-1)[0])
        else:
            index = None
        if index is None or not 0 <= index < len(grid):
            raise ValueError(
                f"action for {agent} must be an integer index in [0, {len(grid) - 1}] into action_grid "
                f"{_fmt(grid)}; got {action!r}"
            )
        return grid[index]

    def _number(self, agent: str, action: Any) -> float:
        accepted = "a number or an array of shape (1,) (acceleration in m/s²)"
        if isinstance(action, (bool, np.bool_, str, bytes)) or action is None:
            raise ValueError(f"action for {agent} must be {accepted}; got {action!r}")
        try:
            arr = np.asarray(action)
        except Exception:
            raise ValueError(f"action for {agent} must be {accepted}; got {action!r}") from None
        if arr.dtype.kind not in "iuf":
            raise ValueError(f"action for {agent} must be {accepted}; got {action!r} (dtype {arr.dtype})")
        if arr.shape not in ((), (1,)):
            raise ValueError(f"action for {agent} must be {accepted}; got shape {arr.shape}")
        return float(arr.reshape(-1)[0])

    def _parse_options(self, options: Any) -> tuple[tuple[float, ...] | None, tuple[float, float] | None]:
        if options is None:
            return None, None
        if not isinstance(options, Mapping):
            raise ValueError(f"options must be None or a dict with keys {RESET_OPTIONS}; got {type(options).__name__}")
        unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
        if unknown:
            warnings.warn(
                f"reset options {unknown} are not understood and were ignored; accepted keys: {RESET_OPTIONS}",
                stacklevel=3,
            )
        initial_state = theta = None
        if options.get("initial_state") is not None:
            d_b, v_b = self.initial_position_bound, self.initial_speed_bound
            accepted = f"4 finite numbers (d1, v1, d2, v2) with |d| <= {d_b:g} m and |v| <= {v_b:g} m/s"
            initial_state = _finite_vector(options["initial_state"], 4, "options['initial_state']", accepted)
            d1, v1, d2, v2 = initial_state
            if max(abs(d1), abs(d2)) > d_b or max(abs(v1), abs(v2)) > v_b:
                raise ValueError(f"options['initial_state'] must be {accepted}; got {_fmt(initial_state)}")
        if options.get("theta") is not None:
            theta = check_theta(options["theta"], "options['theta']")
        return initial_state, theta

    def _observations(self) -> dict[str, NDArray[np.float32]]:
        obs1, obs2 = observation_scalar(self._x, self.params.horizon * (self._k / self._n_steps), self._u_prev)
        return {AGENTS[0]: obs1, AGENTS[1]: obs2}

    @staticmethod
    def _info(applied, effort, collision, terminal, collided, distance) -> dict[str, float]:
        # a fresh dict every call: wrappers (SuperSuit) mutate infos in place
        return {
            "applied_action": applied,
            "reward_effort": effort,
            "reward_collision": collision,
            "reward_terminal": terminal,
            "collision": collided,
            "distance": distance,
        }

    def _known(self, agent: str) -> str:
        if agent not in self.action_spaces:
            raise ValueError(f"unknown agent {agent!r}; agents are {AGENTS}")
        return agent

    def _require_reset(self) -> tuple[float, float, float, float]:
        if self._x is None:
            raise RuntimeError("call reset() first")
        return self._x


def _copy_space(space: gymnasium.spaces.Space) -> gymnasium.spaces.Space:
    if isinstance(space, gymnasium.spaces.Box):
        return gymnasium.spaces.Box(space.low, space.high, dtype=space.dtype)
    return gymnasium.spaces.Discrete(space.n)


class _CheckedOrderEnforcingWrapper(OrderEnforcingWrapper):
    """PettingZoo's OrderEnforcingWrapper that also checks each action when it is given.

    Without it, a bad action of car_1 would be stored by the AEC layer and only refused at
    car_2's turn. Subclassing (rather than adding a wrapper) keeps attribute access one layer deep.
    """

    def step(self, action: Any) -> None:
        if self._has_reset:
            if not self.agents:
                raise RuntimeError("the episode is over: call reset() before step()")
            agent = self.agent_selection
            if self.terminations[agent] or self.truncations[agent]:
                if action is not None:
                    raise ValueError(f"{agent} is done; its action must be None (got {action!r})")
            else:
                self.unwrapped.parse_action(agent, action)
        super().step(action)


def parallel_env(**kwargs: Any) -> IntersectionParallelEnv:
    """The parallel environment; keyword arguments as :class:`IntersectionParallelEnv`."""
    return IntersectionParallelEnv(**kwargs)


raw_env = IntersectionParallelEnv
"""The unwrapped environment class (PettingZoo naming convention)."""


def env(**kwargs: Any) -> AECEnv:
    """The AEC version (agents act in turn car_1, car_2; the game step happens after car_2).

    What ``pettingzoo.utils.conversions.parallel_to_aec`` builds (``parallel_to_aec_wrapper`` inside
    an ``OrderEnforcingWrapper``), with each action validated at the turn it is given.
    """
    return _CheckedOrderEnforcingWrapper(parallel_to_aec_wrapper(parallel_env(**kwargs)))
