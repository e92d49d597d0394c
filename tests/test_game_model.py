"""The game model against closed forms, hand computations and finite differences."""

import math

import numpy as np
import pytest

from intersection_env import (
    DEFAULT_PARAMS,
    GameParams,
    car_distance,
    collision_gradient,
    collision_hessian,
    collision_term,
    physical_collision,
    running_reward,
    terminal_reward,
    terminal_reward_gradient,
    theta_pair,
    theta_pair_name,
)
from intersection_env.dynamics import step
from intersection_env.rewards import sigmoid, zone_factor

P = DEFAULT_PARAMS


def test_defaults_match_spec():
    assert (P.road_length, P.car_length, P.car_width, P.horizon, P.dt) == (70, 3, 1.5, 3, 0.05)
    assert (P.sigmoid_sharpness, P.collision_weight, P.progress_weight) == (10, 1e4, 1e-6)
    assert (P.u_min, P.u_max, P.v_ref, P.n_steps) == (-5, 10, 18, 60)
    assert P.zone_entry(1.0) == pytest.approx(34.25)
    assert P.zone_entry(5.0) == pytest.approx(31.25)
    assert P.zone_exit == pytest.approx(38.75)
    assert P.physical_zone == pytest.approx((34.25, 38.75))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -1}, "dt"),
        ({"horizon": 3.01}, "multiple"),
        ({"u_min": 10, "u_max": -5}, "u_min"),
        ({"car_width": float("nan")}, "finite"),
    ],
)
def test_bad_params_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GameParams(**kwargs)


def test_params_roundtrip_and_mismatch():
    q = GameParams.from_dict(P.to_dict())
    assert q == P and P.mismatch(q) == {}
    assert set(P.mismatch(GameParams(collision_weight=1.0))) == {"collision_weight"}
    # the decision step is not part of the continuous-time game
    assert set(P.mismatch(GameParams(dt=0.01))) == {"dt"} and P.game_mismatch(GameParams(dt=0.01)) == {}
    assert set(P.game_mismatch(GameParams(dt=0.01, horizon=2.0))) == {"horizon"}
    with pytest.raises(ValueError, match="unknown"):
        GameParams.from_dict({"bogus": 1.0})


def test_theta_names():
    assert theta_pair("a_na") == (1.0, 5.0)
    assert theta_pair_name(5, 1) == "na_a"
    with pytest.raises(ValueError, match="accepted"):
        theta_pair("x_y")


def test_step_matches_closed_form_over_an_episode():
    rng = np.random.default_rng(0)
    x = np.array([15.0, 18.0, 17.0, 18.0])
    u = rng.uniform(-5, 10, size=(60, 2))
    t = 0.05
    traj = [x]
    for k in range(60):
        traj.append(step(traj[-1], u[k], t))
    # closed form of a double integrator under piecewise-constant acceleration
    for i, (di, vi) in enumerate([(0, 1), (2, 3)]):
        v_expected = x[vi] + t * np.cumsum(u[:, i])
        v_before = np.concatenate([[x[vi]], v_expected[:-1]])
        d_expected = x[di] + np.cumsum(v_before * t + 0.5 * u[:, i] * t * t)
        got = np.array(traj[1:])
        np.testing.assert_allclose(got[:, vi], v_expected, rtol=1e-12)
        np.testing.assert_allclose(got[:, di], d_expected, rtol=1e-12)


def test_step_is_batched():
    x = np.random.default_rng(1).normal(size=(3, 5, 4))
    u = np.random.default_rng(2).normal(size=(3, 5, 2))
    out = step(x, u, 0.1)
    assert out.shape == (3, 5, 4)
    np.testing.assert_allclose(out[1, 2], step(x[1, 2], u[1, 2], 0.1))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        step(np.zeros(3), np.zeros(2), 0.1)


def test_sigmoid_is_stable_and_exact():
    z = np.array([-1e4, -30.0, 0.0, 2.0, 1e4])
    s = sigmoid(z)
    assert np.all(np.isfinite(s))
    np.testing.assert_allclose(s[1:4], 1 / (1 + np.exp(-z[1:4])), rtol=1e-12)
    assert s[0] == 0.0 and s[-1] == 1.0


def test_collision_term_by_hand():
    # d1 at the centre of its aggressive danger zone, d2 far before the intersection
    x = np.array([36.5, 18.0, 36.5, 18.0])
    c = collision_term(x, [1.0, 1.0])
    g = 1 / (1 + math.exp(-10 * (36.5 - 35 + 0.75))) * 1 / (1 + math.exp(10 * (36.5 - 35 - 0.75 - 3)))
    assert c == pytest.approx(g * g, rel=1e-12)
    assert collision_term([15.0, 18, 36.5, 18], [1.0, 1.0]) < 1e-50
    # non-aggressive cars worry earlier: at d = 33 only θ = 5 sees danger
    assert collision_term([33.0, 18, 36.5, 18], [5.0, 1.0]) > 0.9
    assert collision_term([33.0, 18, 36.5, 18], [1.0, 1.0]) < 1e-5


def test_collision_gradient_and_hessian_match_finite_differences():
    rng = np.random.default_rng(3)
    x = np.column_stack(
        [rng.uniform(30, 40, 50), rng.uniform(10, 20, 50), rng.uniform(30, 40, 50), rng.uniform(10, 20, 50)]
    )
    theta = rng.choice([1.0, 5.0], size=(50, 2))
    h = 1e-6
    grad = collision_gradient(x, theta)
    hess = collision_hessian(x, theta)
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd = (collision_term(x + e, theta) - collision_term(x - e, theta)) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, atol=1e-6, rtol=1e-5)
        fd2 = (collision_gradient(x + e, theta) - collision_gradient(x - e, theta)) / (2 * h)
        np.testing.assert_allclose(hess[:, :, j], fd2, atol=1e-4, rtol=1e-5)


def test_zone_factor_derivative_matches_finite_difference():
    d = np.linspace(28, 42, 301)
    _, dg, d2g = zone_factor(d, 5.0)
    h = 1e-5
    np.testing.assert_allclose(dg, (zone_factor(d + h, 5.0)[0] - zone_factor(d - h, 5.0)[0]) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(d2g, (zone_factor(d + h, 5.0)[1] - zone_factor(d - h, 5.0)[1]) / (2 * h), atol=1e-5)


def test_running_and_terminal_rewards_by_hand():
    x = np.array([36.5, 17.0, 36.5, 19.5])
    u = np.array([2.0, -3.0])
    c = collision_term(x, [5.0, 1.0])
    np.testing.assert_allclose(running_reward(x, u, [5.0, 1.0]), [-4 - 1e4 * c, -9 - 1e4 * c])
    np.testing.assert_allclose(terminal_reward(x), [1e-6 * 36.5 - 1.0, 1e-6 * 36.5 - 2.25])
    grad = terminal_reward_gradient(x)
    np.testing.assert_allclose(grad, [[1e-6, 2.0, 0, 0], [0, 0, 1e-6, -3.0]])
    # gradient by finite differences of the terminal reward
    h = 1e-6
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        np.testing.assert_allclose((terminal_reward(x + e) - terminal_reward(x - e)) / (2 * h), grad[:, j], atol=1e-6)


def test_physical_collision_and_distance():
    assert physical_collision([36.0, 18, 35.0, 18])
    assert not physical_collision([40.0, 18, 35.0, 18])
    assert not physical_collision([34.0, 18, 35.0, 18])
    assert car_distance([36.0, 18, 35.0, 18]) == 0.0
    # car 1 front 1 m before the crossing square, car 2 inside it: gap of 1 m along x
    assert car_distance([35 - 0.75 - 1.0, 18, 36.0, 18]) == pytest.approx(1.0)
    # both 2 m before the square: diagonal
    assert car_distance([32.25, 18, 32.25, 18]) == pytest.approx(2 * math.sqrt(2))
    # car 1 rear has left by 0.5 m
    assert car_distance([38.75 + 0.5, 18, 36.0, 18]) == pytest.approx(0.5)
    # physical collision exactly when the distance is zero
    rng = np.random.default_rng(4)
    x = np.column_stack(
        [rng.uniform(30, 42, 2000), np.full(2000, 18.0), rng.uniform(30, 42, 2000), np.full(2000, 18.0)]
    )
    np.testing.assert_array_equal(physical_collision(x), car_distance(x) == 0.0)


def test_car_trajectory_equals_repeated_steps_on_uniform_and_nonuniform_grids():
    from intersection_env.dynamics import car_trajectory

    rng = np.random.default_rng(5)
    u = rng.uniform(-5, 10, size=(40, 2))
    for dt in (0.05, rng.uniform(0.01, 0.1, size=40)):
        h = np.broadcast_to(dt, (40,))
        x = [np.array([16.0, 18.0, 19.0, 17.0])]
        for k in range(40):
            x.append(step(x[-1], u[k], float(h[k])))
        x = np.array(x)
        for i, (di, vi) in enumerate([(0, 1), (2, 3)]):
            d, v = car_trajectory(x[0, di], x[0, vi], u[:, i], dt)
            np.testing.assert_allclose(d, x[:, di], rtol=1e-12)
            np.testing.assert_allclose(v, x[:, vi], rtol=1e-12)
    with pytest.raises(ValueError, match="1-D"):
        car_trajectory(0.0, 0.0, np.zeros((3, 2)), 0.1)
