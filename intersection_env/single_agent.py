"""A single-agent Gymnasium view of the two-car game: one car learns, the other is driven by a given policy.

Single-agent libraries (Stable-Baselines3, CleanRL, ...) train on a ``gymnasium.Env``. This
view wraps :func:`intersection_env.parallel_env` so that one car (the *learner*) takes the
actions passed to :meth:`SingleCarEnv.step`, while the other car (the *opponent*) is driven by
any policy: an object with ``act(obs) -> action`` (and optionally ``reset()``), such as the
empathetic / non-empathetic / complete-information policies of :mod:`agents.policies`, or a
plain callable ``f(obs) -> action``. Ready-made opponents from :mod:`agents` are built by
:func:`agents.opponents.make_single_car_env`; this module imports nothing from ``agents``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from . import theta_draw
from .environment import parallel_env

__all__ = ["SingleCarEnv"]


class SingleCarEnv(gymnasium.Env):
    """One car of the uncontrolled-intersection game as a Gymnasium environment.

    ## Description

    Two cars approach an uncontrolled intersection. The car named ``learner`` is
    controlled through :meth:`step`; the other car is driven by ``opponent``, which sees its own
    observation of the same step (ego first, like the learner's). Both act simultaneously: the
    opponent chooses from the observation of step k, before it knows the learner's action of step k.

    ## Action Space

    The learner's action space of the underlying parallel env: ``Box([-5], [10], (1,), float32)``
    (acceleration [m/s²]; a finite value outside is clipped to the admissible set and the applied
    value is reported in ``info``), or ``Discrete(n)`` over the acceleration grid with
    ``action_type="discrete"``.

    ## Observation Space

    The learner's observation of the parallel env, ``Box(float32, (7,))``:

    | index | quantity | unit |
    | ----- | -------- | ---- |
    | 0 | own position d along own road | m |
    | 1 | own speed v | m/s |
    | 2 | other car's position d along its road | m |
    | 3 | other car's speed v | m/s |
    | 4 | time t | s |
    | 5 | own previous acceleration (0 at t = 0) | m/s² |
    | 6 | other car's previous acceleration (0 at t = 0) | m/s² |

    ## Rewards

    The learner's reward of the parallel env: r_k = dt·(−u_k² − b·C(x_k; θ*)) for k = 0..59, plus
    the terminal reward α·d(T) − (v(T) − v_ref)² on the last step; θ* are the true aggressiveness
    values given to the env. The opponent's reward of the same step is ``info["opponent_reward"]``,
    so the social value of an episode is the sum of both.

    ## Starting State

    As the parallel env: d_i uniform on [15, 20] m from the env's generator (seeded by
    ``reset(seed=...)``), v_i = 18 m/s; ``options`` of :meth:`reset` (``initial_state``, ``theta``)
    are passed to it unchanged. The opponent is reset at every :meth:`reset`.

    ## Episode End

    Both cars terminate together at T = 3 s (60 steps); the view returns the parallel env's
    ``terminated`` / ``truncated`` flags of the learner.

    ## Arguments

    opponent : object with ``act(obs)`` or callable
        Drives the other car. ``act(obs)`` (or ``opponent(obs)``) gets the opponent's own
        observation, shape (7,), float32, and returns an action of the opponent's action space.
        If the object has ``reset()``, it is called at every :meth:`reset`; if that ``reset``
        accepts a ``seed`` keyword, it receives a seed drawn from this env's generator, so a
        stochastic opponent is reproducible under ``reset(seed=...)``.
    learner : {"car_1", "car_2"}
        Which car is learned (``"car_1"`` drives along d1).
    render_mode : {None, "rgb_array", "human"}
        Passed to the parallel env.
    theta_distribution : ThetaDistribution, name or sequence of θ pairs, optional
        Domain randomisation: every :meth:`reset` without an ``options["theta"]`` draws both cars' true θ from
        it (:func:`intersection_env.theta_draw.theta_distribution`; "lattice", "uniform", …) with this env's
        generator, so ``reset(seed=...)`` fixes them; the opponent's ``retype(own θ, learner's θ)`` is called
        when it has one (the game-theoretic policies do), and ``info["theta"]`` is (θ1, θ2).
    **env_kwargs
        Passed to :func:`intersection_env.parallel_env` (e.g. ``theta``, ``action_type``).
        Instead, a ready parallel env may be given as ``env=``.

    Info
    ----
    ``info`` is a fresh dict per call: the learner's info of the parallel env plus
    ``opponent_action`` (the action the opponent chose, float for continuous, int for discrete) and
    ``opponent_reward`` (float; step() only).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}  # noqa: RUF012

    def __init__(
        self,
        opponent: Any,
        learner: str = "car_1",
        *,
        render_mode: str | None = None,
        env: Any = None,
        theta_distribution: Any = None,
        **env_kwargs: Any,
    ) -> None:
        self.theta_distribution = theta_draw.theta_distribution(theta_distribution)
        """Per-episode draw of the true θ pair, or None (the env's fixed θ)."""
        if hasattr(opponent, "act") and callable(opponent.act):
            self._opponent_act: Callable[[NDArray[np.float32]], Any] = opponent.act
        elif callable(opponent):
            self._opponent_act = opponent
        else:
            raise ValueError(
                f"opponent must be a policy object with act(obs) or a callable f(obs) -> action "
                f"(got {type(opponent).__name__})"
            )
        if env is None:
            env = parallel_env(render_mode=render_mode, **env_kwargs)
        elif env_kwargs or render_mode is not None:
            raise ValueError(
                "pass either a ready parallel env as env= or keyword arguments to build one, not both "
                f"(got env= and {sorted(env_kwargs) + (['render_mode'] if render_mode else [])})"
            )
        agents = tuple(env.possible_agents)
        if learner not in agents:
            raise ValueError(f"unknown learner {learner!r}; accepted: {', '.join(agents)}")
        self.opponent = opponent
        self.base_env = env
        """The wrapped PettingZoo ``ParallelEnv`` (both cars)."""
        self.learner = learner
        """Name of the learned car."""
        self.other = next(a for a in agents if a != learner)
        """Name of the opponent's car."""
        self.observation_space = env.observation_space(learner)
        self.action_space = env.action_space(learner)
        self.render_mode = env.render_mode if hasattr(env, "render_mode") else render_mode
        reset = getattr(opponent, "reset", None)
        self._opponent_reset = reset if callable(reset) else None
        self._opponent_reset_takes_seed = self._opponent_reset is not None and _accepts_seed(self._opponent_reset)
        self._opponent_obs: NDArray[np.float32] | None = None
        # The env's own action check (no state change), so a bad learner action is refused before the opponent acts.
        self._parse_action: Callable[[str, Any], Any] | None = getattr(
            getattr(env, "unwrapped", env), "parse_action", None
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Seeds this env's generator and the parallel env's; ``None`` continues both.
        options : dict, optional
            Passed to the parallel env's ``reset`` (``initial_state`` (d1, v1, d2, v2),
            ``theta`` (θ1, θ2)).

        Returns
        -------
        obs : array (7,) float32
            The learner's observation.
        info : dict
            The learner's reset info (a fresh dict).
        """
        super().reset(seed=seed)
        drawn = None
        if self.theta_distribution is not None and not (options and "theta" in options):
            drawn = tuple(float(v) for v in self.theta_distribution.sample(self.np_random))
            options = {**(options or {}), "theta": drawn}
            retype = getattr(self.opponent, "retype", None)
            if callable(retype):
                mine, theirs = (drawn[1], drawn[0]) if self.learner == "car_1" else drawn
                retype(mine, theirs)
        observations, infos = self.base_env.reset(seed=seed, options=options)
        if self._opponent_reset is not None:
            if self._opponent_reset_takes_seed:
                self._opponent_reset(seed=int(self.np_random.integers(2**31 - 1)))
            else:
                self._opponent_reset()
        self._opponent_obs = observations[self.other]
        info = dict(infos.get(self.learner, {}))
        if drawn is not None:
            info["theta"] = drawn
        return observations[self.learner], info

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Advance both cars by one step: the learner with ``action``, the opponent with its policy.

        Parameters
        ----------
        action : array (1,) or int
            The learner's action (acceleration [m/s²], or grid index when discrete).

        Returns
        -------
        obs, reward, terminated, truncated, info
            The learner's transition; ``info`` adds ``opponent_action`` and ``opponent_reward``.

        Raises
        ------
        ValueError
            If ``action`` is not an action of the learner's action space. The call is all-or-nothing:
            the learner's action is validated before the opponent acts, so after a refused call
            neither the opponent nor the env has moved and the episode continues as if it never happened.
        """
        if self._opponent_obs is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        if self._parse_action is not None:
            self._parse_action(self.learner, action)  # raises a ValueError naming the learner; changes nothing
        opponent_action = self._opponent_act(self._opponent_obs)
        observations, rewards, terminations, truncations, infos = self.base_env.step(
            {self.learner: action, self.other: opponent_action}
        )
        info = dict(infos.get(self.learner, {}))
        info["opponent_action"] = _plain(opponent_action)
        info["opponent_reward"] = float(rewards[self.other])
        terminated = bool(terminations[self.learner])
        truncated = bool(truncations[self.learner])
        # Keep the opponent's last observation only while the episode runs, so a further step fails clearly.
        self._opponent_obs = None if (terminated or truncated) else observations[self.other]
        return observations[self.learner], float(rewards[self.learner]), terminated, truncated, info

    def render(self) -> Any:
        """Render the parallel env (both cars)."""
        return self.base_env.render()

    def close(self) -> None:
        """Close the parallel env."""
        self.base_env.close()


def _accepts_seed(fn: Callable[..., Any]) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return "seed" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _plain(action: Any) -> float | int | list[float]:
    """The opponent's action as plain Python numbers (infos stay numeric and unshared)."""
    arr = np.asarray(action)
    if np.issubdtype(arr.dtype, np.integer):
        return int(arr.reshape(-1)[0]) if arr.size == 1 else [int(a) for a in arr.reshape(-1)]
    return float(arr.reshape(-1)[0]) if arr.size == 1 else [float(a) for a in arr.reshape(-1)]
