"""Action values against a direct loop, the hand formula, and the terminal-step rule."""

import math

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from agents.q_values import DEFAULT_GRID, action_values, candidate_actions, check_grid, greedy_action_index, pair_order
from intersection_env.dynamics import step
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from intersection_env.rewards import running_reward, terminal_reward

P = DEFAULT_PARAMS
GRID = np.array(DEFAULT_GRID)


class NoCallValueSet(AnalyticValueSet):
    """Refuses to be evaluated: proves the terminal step never reaches the value function."""

    def values(self, x, t):
        raise AssertionError("value_set.values must not be called at the last step")


def _loop_q(vs, x, t, prev_u, grid, params=P):
    """Q by explicit loops over states, θ pairs, cars and actions (one state at a time)."""
    dt = params.dt
    n, a_n = x.shape[0], len(grid)
    out = np.empty((n, len(vs.theta_pairs), 2, a_n))
    for i_n in range(n):
        for i_p, name in enumerate(vs.theta_pairs):
            theta = np.array(theta_pair(name))
            for i in (0, 1):
                for i_a, a in enumerate(grid):
                    u = np.array([a, prev_u[i_n, 1]]) if i == 0 else np.array([prev_u[i_n, 0], a])
                    xn = step(x[i_n], u, dt)
                    run = dt * running_reward(x[i_n], u, theta)[i]
                    if t[i_n] + dt >= P.horizon - 1e-9:
                        cont = terminal_reward(xn)[i]
                    else:
                        cont = vs.value(xn, np.asarray(t[i_n] + dt), theta)[i]
                    out[i_n, i_p, i, i_a] = run + cont
    return out


def _states(rng, n):
    d = rng.uniform(15.0, 45.0, size=(n, 2))
    v = rng.uniform(10.0, 25.0, size=(n, 2))
    return np.stack([d[:, 0], v[:, 0], d[:, 1], v[:, 1]], axis=1)


def test_matches_a_direct_loop_including_terminal_rows():
    rng = np.random.default_rng(0)
    n = 7
    x = _states(rng, n)
    t = np.array([0.0, 0.5, 1.0, 2.0, 2.9, P.horizon - P.dt, 0.05 * 17])
    prev_u = rng.choice(GRID, size=(n, 2))
    vs = AnalyticValueSet()
    q = action_values(vs, x, t, prev_u, GRID)
    assert q.shape == (n, 4, 2, 5)
    assert vs.calls == 1  # one value call for every θ pair × candidate × car
    np.testing.assert_allclose(q, _loop_q(vs, x, t, prev_u, GRID), rtol=1e-13, atol=1e-9)


def test_another_decision_step_uses_it_with_the_same_value_set():
    """The value set is a continuous-time value: an env deciding every 0.1 s uses it with dt = 0.1."""
    rng = np.random.default_rng(1)
    x = _states(rng, 4)
    t = np.array([0.0, 1.0, 2.8, 2.9])  # the last row is the terminal step at dt = 0.1
    prev_u = rng.choice(GRID, size=(4, 2))
    coarse = GameParams(dt=0.1)
    q = action_values(AnalyticValueSet(), x, t, prev_u, GRID, params=coarse)
    np.testing.assert_allclose(q, _loop_q(AnalyticValueSet(), x, t, prev_u, GRID, coarse), rtol=1e-13, atol=1e-9)
    assert not np.allclose(q, action_values(AnalyticValueSet(), x, t, prev_u, GRID))


def _sig(z):
    return 1.0 / (1.0 + math.exp(-z))


def _hand_terminal_q(x, prev_u, theta, i, a):
    """dt·(−u_i² − b·C(x; θ)) + α·d_i⁺ − (v_i⁺ − 18)², every piece written out by hand."""
    d1, v1, d2, v2 = x
    dt, b, gam = 0.05, 1e4, 10.0

    def g(d, th):  # one car's zone factor: R/2 = 35, W = 1.5, L = 3
        return _sig(gam * (d - 35.0 + th * 0.75)) * _sig(-gam * (d - 35.0 - 0.75 - 3.0))

    c = g(d1, theta[0]) * g(d2, theta[1])
    u_i = a
    d, v = (d1, v1) if i == 0 else (d2, v2)
    d_next = d + v * dt + 0.5 * u_i * dt * dt
    v_next = v + u_i * dt
    return dt * (-(u_i**2) - b * c) + 1e-6 * d_next - (v_next - 18.0) ** 2


def test_last_step_uses_the_terminal_reward_by_hand():
    x = np.array([[34.0, 17.0, 35.5, 19.0], [20.0, 18.0, 36.0, 15.0]])
    prev_u = np.array([[3.0, -5.0], [10.0, 0.0]])
    t = np.full(2, 2.95)
    q = action_values(NoCallValueSet(), x, t, prev_u, GRID)
    for n in range(2):
        for p, name in enumerate(THETA_PAIRS):
            for i in (0, 1):
                for k, a in enumerate(GRID):
                    assert q[n, p, i, k] == pytest.approx(
                        _hand_terminal_q(x[n], prev_u[n], theta_pair(name), i, a), rel=1e-12, abs=1e-9
                    )


def test_interior_step_by_hand():
    """Q = dt·f + V̂(x⁺, t + dt) with V̂ the double's closed form, evaluated by hand at one point."""
    x = np.array([[30.0, 18.0, 31.0, 17.0]])
    prev_u = np.array([[0.0, 7.0]])
    vs = AnalyticValueSet(n_nodes=3)
    q = action_values(vs, x, np.array([1.0]), prev_u, GRID)
    theta = theta_pair("na_a")
    a = 10.0  # car 1 accelerates, car 2 keeps 7
    dt = 0.05
    d1n, v1n = 30.0 + 18.0 * dt + 0.5 * a * dt * dt, 18.0 + a * dt
    d2n, v2n = 31.0 + 17.0 * dt + 0.5 * 7.0 * dt * dt, 17.0 + 7.0 * dt
    t_next = 1.05
    rem = 3.0 - t_next

    def g(d, th):
        return _sig(10.0 * (d - 35.0 + th * 0.75)) * _sig(-10.0 * (d - 38.75))

    nodes = [(j + 0.5) / 3 * rem for j in range(3)]
    integral = rem * sum(g(d1n + v1n * s, theta[0]) * g(d2n + v2n * s, theta[1]) for s in nodes) / 3
    v_hat = 1e-6 * (d1n + v1n * rem) - (v1n - 18.0) ** 2 - 1e4 * integral
    c_now = g(30.0, theta[0]) * g(31.0, theta[1])
    expected = dt * (-(a**2) - 1e4 * c_now) + v_hat
    assert q[0, THETA_PAIRS.index("na_a"), 0, 4] == pytest.approx(expected, rel=1e-12)


def test_other_car_keeps_its_previous_action():
    """Car 1's Q must change when car 2's previous action changes (and not with car 1's own)."""
    x = np.array([[30.0, 18.0, 31.0, 18.0]] * 3)
    prev_u = np.array([[0.0, 0.0], [0.0, 10.0], [-5.0, 0.0]])
    q = action_values(AnalyticValueSet(), x, np.full(3, 1.0), prev_u, GRID)
    assert not np.allclose(q[0, :, 0], q[1, :, 0])
    np.testing.assert_array_equal(q[0, :, 0], q[2, :, 0])
    np.testing.assert_array_equal(q[0, :, 1], q[1, :, 1])


def test_pair_axis_follows_the_value_set_and_pair_order_restores_it():
    rng = np.random.default_rng(1)
    x, t, prev_u = _states(rng, 4), np.full(4, 0.5), rng.choice(GRID, size=(4, 2))
    ref = action_values(AnalyticValueSet(), x, t, prev_u, GRID)
    shuffled = AnalyticValueSet(theta_pairs=("na_na", "a_a", "na_a", "a_na"))
    q = action_values(shuffled, x, t, prev_u, GRID)
    np.testing.assert_array_equal(q[:, 1], ref[:, 0])
    np.testing.assert_array_equal(q[:, pair_order(shuffled)], ref)
    with pytest.raises(ValueError, match="lacks theta pair"):
        pair_order(AnalyticValueSet(theta_pairs=("a_a", "na_na")))


def test_any_grid_works():
    grid = np.array([-4.0, -1.5, 2.25, 9.0])
    x, t, prev_u = np.array([[25.0, 18.0, 26.0, 18.0]]), np.array([0.3]), np.array([[2.25, -1.5]])
    vs = AnalyticValueSet()
    np.testing.assert_allclose(action_values(vs, x, t, prev_u, grid), _loop_q(vs, x, t, prev_u, grid), rtol=1e-13)


def test_bad_inputs_are_refused():
    vs = AnalyticValueSet()
    x, t, u = np.zeros((2, 4)) + 18.0, np.zeros(2), np.zeros((2, 2))
    with pytest.raises(ValueError, match="x must have shape"):
        action_values(vs, np.zeros((2, 3)), t, u)
    with pytest.raises(ValueError, match="t must have shape"):
        action_values(vs, x, np.zeros(3), u)
    with pytest.raises(ValueError, match="prev_u"):
        action_values(vs, x, t, np.zeros((2, 1)))
    with pytest.raises(ValueError, match="t must lie"):
        action_values(vs, x, np.array([0.0, 3.0]), u)
    with pytest.raises(ValueError, match="finite"):
        action_values(vs, x + np.nan, t, u)
    with pytest.raises(ValueError, match="other game constants"):
        action_values(vs, x, t, u, params=GameParams(collision_weight=1.0))


def test_check_grid():
    np.testing.assert_array_equal(check_grid((10, -5), P), [10.0, -5.0])
    for grid, match in (([], "non-empty"), ([[1.0]], "1-D"), ([0, 11], r"\[-5.0, 10.0\]"), ([1, 1], "distinct")):
        with pytest.raises(ValueError, match=match):
            check_grid(grid, P)
    with pytest.raises(ValueError, match="finite"):
        check_grid([0.0, np.nan], P)


def test_greedy_choice_breaks_ties_by_grid_order():
    q = np.zeros((2, 4, 2, 5))
    q[0, 1, 0] = [1, 3, 3, 0, 3]  # car 1 of scenario 0 plans with pair 1: tie at 1, 2, 4 -> 1
    q[0, 2, 1] = [0, 0, 0, 0, 0]  # all tied -> 0
    q[1, 3, 0] = [0, 0, 0, 0, 5]
    q[1, 0, 1] = [2, 9, 9, 1, 0]
    q[1, 3, 1] = [9, 0, 0, 0, 0]  # not the planning pair: must be ignored
    np.testing.assert_array_equal(greedy_action_index(q, np.array([[1, 2], [3, 0]])), [[1, 0], [4, 1]])


def test_candidate_actions_pair_each_grid_action_with_the_other_cars_previous_one():
    """u[..., i, a] = (grid[a], prev u2) for car 1 and (prev u1, grid[a]) for car 2, by hand, for one state and a
    batch of two."""
    grid = np.array([-5.0, 0.0, 10.0])
    u = candidate_actions([3.0, -2.0], grid)
    assert u.shape == (2, 3, 2)
    np.testing.assert_array_equal(u[0], [[-5.0, -2.0], [0.0, -2.0], [10.0, -2.0]])
    np.testing.assert_array_equal(u[1], [[3.0, -5.0], [3.0, 0.0], [3.0, 10.0]])
    batch = candidate_actions([[3.0, -2.0], [7.0, 0.0]], grid)
    assert batch.shape == (2, 2, 3, 2)
    np.testing.assert_array_equal(batch[0], u)
    np.testing.assert_array_equal(batch[1, 1], [[7.0, -5.0], [7.0, 0.0], [7.0, 10.0]])
