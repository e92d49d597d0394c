"""The receding-horizon Nash reference (intersection_env/nash/receding.py) against independent expectations.

Coarse decision steps keep the episodes short; a cheaper certificate (400 fine steps, three starts) keeps each
solve short. The expectations are the open-loop equilibrium solved from x0 (its value and first car), the
game's core replaying the recorded controls, a cold start, and the PettingZoo env driven by the policy objects.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import intersection_env
from intersection_env import game
from intersection_env.nash import (
    CertificateSettings,
    RecedingNashPolicy,
    SolverSettings,
    receding_nash_rollout,
    solve_nash,
)
from intersection_env.nash.receding import _shifted_guess
from intersection_env.params import AGENTS, DEFAULT_PARAMS

SETTINGS = SolverSettings(
    guesses=("paper_1", "paper_2"),
    certificate=CertificateSettings(n_steps=400, starts=("candidate", "brake", "throttle")),
)
THETA = (1.0, 5.0)  # a_na
X_CAR_2_FIRST = np.array([15.0, 18.0, 16.0, 18.0])
X_CAR_1_FIRST = np.array([18.0, 18.0, 15.0, 18.0])


@pytest.fixture(scope="module")
def equilibrium():
    return solve_nash(X_CAR_2_FIRST, THETA, settings=SETTINGS)


def test_receding_play_pays_the_equilibrium_value_and_keeps_its_first_car(equilibrium):
    """Re-solving every 0.1 s and holding each plan's step mean is within 1 % of V1 + V2 from x0 (measured
    −0.4 %), with the same first car; its rewards are the game's core replaying the recorded controls."""
    params = replace(DEFAULT_PARAMS, dt=0.1)
    r = receding_nash_rollout(X_CAR_2_FIRST, "a_na", params, SETTINGS, hold="mean")
    assert equilibrium.certified and equilibrium.first == 2
    v = equilibrium.values.sum()
    assert abs(r.social_value_integrated - v) <= 0.01 * abs(v)
    assert r.first == r.branch == equilibrium.first
    np.testing.assert_allclose(r.equilibrium_values, equilibrium.values, rtol=1e-9)
    assert r.success and r.n_fallbacks == 0 and r.guess[0] == equilibrium.guess
    assert set(r.guess[1:]) == {"warm_start"}
    assert r.states.shape == (31, 4) and r.actions.shape == (30, 2) and r.seconds.shape == (30,)
    # the env's episode rule on the recorded controls (an independent path through the core)
    again = game.episode_return(X_CAR_2_FIRST, r.actions, THETA, params)
    np.testing.assert_allclose(again.states, r.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(again.rewards, r.rewards, rtol=1e-12, atol=1e-12)
    # integrated rewards in pieces of 0.05 s: the same controls, each held for two 0.05 s steps
    fine = game.episode_return(X_CAR_2_FIRST, np.repeat(r.actions, 2, axis=0), THETA, DEFAULT_PARAMS, "integrated")
    np.testing.assert_allclose(r.returns_integrated, fine.returns, rtol=1e-10)
    assert (r.actions >= DEFAULT_PARAMS.u_min).all() and (r.actions <= DEFAULT_PARAMS.u_max).all()


def test_warm_start_gives_the_cold_start_answer(equilibrium):
    """From the state one step on, the shifted previous solution converges to the cold solve's equilibrium; a
    whole warm episode is the cold episode (car 1 first here, the other branch)."""
    params = replace(DEFAULT_PARAMS, dt=0.5)
    x1 = game.transition(X_CAR_2_FIRST, equilibrium.sol(np.zeros(1))["control"][0], params)
    left = params.remaining(params.n_steps - 1)
    warm = solve_nash(x1, THETA, left, SETTINGS, first=2, warm_start=_shifted_guess(equilibrium, 0.5, left.horizon))
    cold = solve_nash(x1, THETA, left, SETTINGS, first=2)
    assert warm.certified and cold.certified and warm.guess == "warm_start" and cold.guess != "warm_start"
    np.testing.assert_allclose(warm.values, cold.values, rtol=1e-4)
    warm_run = receding_nash_rollout(X_CAR_1_FIRST, THETA, params, SETTINGS)
    cold_run = receding_nash_rollout(X_CAR_1_FIRST, THETA, params, SETTINGS, warm_start=False)
    assert warm_run.branch == cold_run.branch == 1 and warm_run.first == cold_run.first == 1
    assert "warm_start" not in cold_run.guess and set(warm_run.guess[1:]) == {"warm_start"}
    np.testing.assert_allclose(warm_run.states, cold_run.states, rtol=0, atol=1e-3)
    np.testing.assert_allclose(warm_run.returns, cold_run.returns, rtol=1e-4)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x0": [15.0, 18.0, 16.0]}, "x0 must be 4 finite numbers"),
        ({"x0": [15.0, np.nan, 16.0, 18.0]}, "x0 must be 4 finite numbers"),
        ({"x0": "far"}, "x0 must be 4 finite numbers"),
        ({"theta": (1.0, -5.0)}, r"theta must be 2 positive finite numbers .* or a named pair such as 'a_na'"),
        ({"theta": "b_b"}, r"theta must be 2 positive finite numbers .* or a named pair such as 'a_na'"),
        ({"theta": (1.0,)}, "theta must be 2 positive finite numbers"),
        ({"hold": "last"}, r"hold must be one of \('first', 'mean'\)"),
        ({"max_integration_step": 0.0}, "max_integration_step must be a positive number"),
    ],
)
def test_bad_input_is_refused_before_any_solve(kwargs, match):
    args = {"x0": X_CAR_2_FIRST, "theta": "a_na"} | kwargs
    with pytest.raises(ValueError, match=match):
        receding_nash_rollout(**args)


def test_a_bad_warm_start_is_refused():
    mesh = np.linspace(0.0, 3.0, 11)
    with pytest.raises(ValueError, match=r"warm_start must be \(mesh \(m,\) strictly increasing from 0 to T = 3 s"):
        solve_nash(X_CAR_2_FIRST, THETA, warm_start=(mesh, np.zeros((8, 10))))
    with pytest.raises(ValueError, match="warm_start must be"):
        solve_nash(X_CAR_2_FIRST, THETA, warm_start=(mesh[::-1], np.zeros((8, 11))))


def test_policy_pair_in_the_env_reproduces_the_rollout():
    """Both cars' policies (car 2 reads its observation with itself first) in the PettingZoo env play the
    rollout's trajectory, up to the observation's float32 rounding; the shared planner solves each step once."""
    params = replace(DEFAULT_PARAMS, dt=0.5)
    expected = receding_nash_rollout(X_CAR_1_FIRST, THETA, params, SETTINGS)
    cars = RecedingNashPolicy.pair("a_na", params, SETTINGS)
    env = intersection_env.parallel_env(theta=THETA, params=params)
    obs, _ = env.reset(options={"initial_state": tuple(X_CAR_1_FIRST)})
    states, returns = [env.state()[:4]], np.zeros(2)
    while env.agents:
        obs, rewards, *_ = env.step({c.agent: c.act(obs[c.agent]) for c in cars})
        states.append(env.state()[:4])
        returns += [rewards[a] for a in AGENTS]
    np.testing.assert_allclose(np.array(states), expected.states, rtol=0, atol=1e-3)
    np.testing.assert_allclose(returns, expected.returns, rtol=1e-3)
    assert cars[0].planner is cars[1].planner and len(cars[0].planner._cache) == params.n_steps
    # a second episode in the same env starts afresh (t back to 0) and plays the same again
    obs, _ = env.reset(options={"initial_state": tuple(X_CAR_1_FIRST)})
    first = {c.agent: c.act(obs[c.agent]) for c in cars}
    assert len(cars[0].planner._cache) == 1
    np.testing.assert_allclose([first[a][0] for a in AGENTS], expected.actions[0], rtol=1e-6)
    with pytest.raises(ValueError, match="not a decision time"):
        cars[0].act(np.array([15.0, 18.0, 16.0, 18.0, 0.2, 0.0, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="unknown agent"):
        RecedingNashPolicy("car_3", "a_na", params)
