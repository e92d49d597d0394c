"""The game's functional core (intersection_env.game): the episode rule and the two reward modes."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import quad

from intersection_env import DEFAULT_PARAMS, dynamics, game, parallel_env, rewards

P = DEFAULT_PARAMS
B_DT = P.collision_weight * P.dt  # the step's collision penalty b·dt


def quad_collision(x, u, theta, params=P, t0=0.0, t1=None):
    """−b·∫ C(d1(s), d2(s)) ds over [t0, t1] by scipy's adaptive quadrature, with break points at the zone edges."""
    t1 = params.dt if t1 is None else t1
    d1, v1, d2, v2 = x

    def pos(d, v, a, s):
        return d + v * s + 0.5 * a * s * s

    def f(s):
        return rewards.collision_term_scalar(pos(d1, v1, u[0], s), pos(d2, v2, u[1], s), *theta, params)

    # times where a car crosses one of its zone edges (the sigmoids' centres)
    points = []
    for d, v, a, th in ((d1, v1, u[0], theta[0]), (d2, v2, u[1], theta[1])):
        for edge in (params.zone_entry(th), params.zone_exit):
            for r in np.roots([0.5 * a, v, d - edge]) if a else [(edge - d) / v]:
                if np.isreal(r) and t0 < np.real(r) < t1:
                    points.append(float(np.real(r)))
    val, _ = quad(f, t0, t1, points=sorted(points) or None, limit=500, epsabs=1e-13, epsrel=1e-12)
    return -params.collision_weight * val


# states at and around the danger-zone edges (entry R/2 − θW/2 for θ = 1, 5 and exit R/2 + W/2 + L)
EDGE_CASES = [
    ((34.25 - 0.45, 18.0, 35.0, 18.0), (0.0, 0.0), (1.0, 5.0)),  # car 1 crosses its entry mid-step
    ((31.25 - 0.3, 18.0, 36.0, 16.0), (10.0, -5.0), (5.0, 5.0)),  # both near edges, accelerating
    ((38.3, 18.0, 34.1, 18.0), (3.0, 7.0), (1.0, 1.0)),  # car 1 leaves through the exit edge
    ((35.0, 2.0, 35.5, 0.5), (-5.0, 10.0), (5.0, 1.0)),  # slow, a car reverses inside the zone
    ((32.0, 60.0, 34.0, 18.0), (10.0, 0.0), (1.0, 5.0)),  # fast: 3 m (30 sigmoid widths) in one step
]


@pytest.mark.parametrize(("x", "u", "theta"), EDGE_CASES)
def test_integrated_collision_agrees_with_adaptive_quadrature(x, u, theta):
    out = game.step(x, u, theta, reward_mode="integrated")
    ref = quad_collision(x, u, theta)
    assert abs(ref) > 1e-3 * B_DT  # the cases really are inside the zones
    assert abs(float(out.collision) - ref) < 1e-3 * B_DT
    # the scalar path is the same formula
    scalar = game.step_scalar(x, *u, theta, P, False, "integrated")
    assert scalar.collision == pytest.approx(float(out.collision), rel=1e-12, abs=1e-9)


def test_sampled_collision_is_the_left_point_rule_and_misses_the_edge():
    x, u, theta = EDGE_CASES[0]
    out = game.step(x, u, theta)
    assert float(out.collision) == P.dt * (-P.collision_weight * rewards.collision_term(x, theta))
    # car 1 enters its zone mid-step: the left point sees almost nothing of what the integral sees
    assert abs(float(out.collision) - quad_collision(x, u, theta)) > 0.1 * B_DT


@pytest.mark.parametrize("mode", game.REWARD_MODES)
def test_effort_is_the_closed_form_in_both_modes(mode):
    u = np.array([[-5.0, 10.0], [3.0, 0.0], [7.3, -1.2]])
    x = np.array([34.0, 18.0, 35.0, 18.0])
    out = game.step(x, u, (1.0, 5.0), reward_mode=mode)
    np.testing.assert_array_equal(out.effort, -P.dt * u**2)  # u is held: ∫ −u² ds = −dt·u²
    np.testing.assert_allclose(out.reward, out.effort + np.asarray(out.collision)[:, None], rtol=0, atol=0)


def test_sampled_env_episode_is_bit_identical_to_a_hand_loop_of_the_model():
    """Seeded env episode against dynamics.step + rewards.running_reward_terms + terminal_reward by hand."""
    theta = (1.0, 5.0)
    env = parallel_env(theta=theta)
    obs, _ = env.reset(seed=7)
    rng = np.random.default_rng(7)
    x = np.array([*rng.uniform(P.d0_low, P.d0_high, size=2)])[[0, 0, 1, 1]] * [1, 0, 1, 0] + [0, P.v0, 0, P.v0]
    np.testing.assert_array_equal(obs["car_1"][:4], x.astype(np.float32))
    act = np.random.default_rng(1).uniform(-5, 10, size=(P.n_steps, 2)).astype(np.float32)
    for k in range(P.n_steps):
        u = act[k].astype(np.float64)
        effort, collision = rewards.running_reward_terms(x, u, theta)
        x = dynamics.step(x, u, P.dt)
        expect = P.dt * effort + P.dt * collision
        if k == P.n_steps - 1:
            expect = expect + rewards.terminal_reward(x)
        obs, rew, _, _, info = env.step({"car_1": act[k, :1], "car_2": act[k, 1:]})
        assert [rew["car_1"], rew["car_2"]] == expect.tolist()
        assert info["car_1"]["reward_collision"] == P.dt * collision
        np.testing.assert_array_equal(env.state()[:4], x)
        np.testing.assert_array_equal(obs["car_2"][:4], x[[2, 3, 0, 1]].astype(np.float32))


def test_env_reward_modes_pay_what_the_core_pays_and_bad_modes_are_refused():
    x0 = (33.0, 18.0, 33.5, 18.0)
    paid = {}
    for mode in game.REWARD_MODES:
        env = parallel_env(theta="a_na", reward_mode=mode)
        env.reset(options={"initial_state": x0})
        total, u = np.zeros(2), np.zeros((P.n_steps, 2))
        for _ in range(P.n_steps):
            _, rew, _, _, info = env.step({"car_1": np.zeros(1, np.float32), "car_2": np.zeros(1, np.float32)})
            total += [rew["car_1"], rew["car_2"]]
            for a in ("car_1", "car_2"):
                terms = info[a]["reward_effort"] + info[a]["reward_collision"] + info[a]["reward_terminal"]
                assert terms == rew[a]
        paid[mode] = total
        np.testing.assert_allclose(total, game.episode_return(x0, u, (1.0, 5.0), reward_mode=mode).returns, rtol=1e-12)
    assert not np.allclose(paid["sampled"], paid["integrated"])  # cars cross the zone: the modes differ
    with pytest.raises(ValueError, match="reward_mode must be one of"):
        parallel_env(reward_mode="exact")


def test_integrated_episode_return_converges_to_the_continuous_integral():
    """u(t) = 4·sin(2t) − 1 for car 1 and constant 2 for car 2, through the zones: held controls on a finer grid."""
    theta = (5.0, 5.0)
    x0 = np.array([26.0, 18.0, 27.0, 17.0])

    def controls(t):
        return np.stack([4.0 * np.sin(2.0 * t) - 1.0, np.full_like(t, 2.0)], axis=-1)

    # the continuous game: ∫ (−u_i² − b·C) dt + c_i(x(T)) along the exact trajectory, by a 2·10^5-point rule
    t = np.linspace(0.0, P.horizon, 200_001)
    u = controls(t)
    # exact trajectory of car 1 under the smooth control by cumulative trapezoid of v, car 2 in closed form
    v1 = x0[1] + (-2.0 * (np.cos(2.0 * t) - 1.0) - t)
    d1 = x0[0] + np.concatenate([[0.0], np.cumsum(0.5 * (v1[1:] + v1[:-1]) * np.diff(t))])
    d2, v2 = x0[2] + x0[3] * t + t * t, x0[3] + 2.0 * t
    xs = np.stack([d1, v1, d2, v2], axis=-1)
    f = rewards.running_reward(xs, u, theta)
    exact = np.trapezoid(f, t, axis=0) + rewards.terminal_reward(xs[-1])

    errors = {}
    for mode in game.REWARD_MODES:
        errors[mode] = []
        for dt in (0.05, 0.01, 0.002):
            params = replace(P, dt=dt)
            mid = (np.arange(params.n_steps) + 0.5) * dt
            ret = game.episode_return(x0, controls(mid), theta, params, mode).returns
            errors[mode].append(np.abs(ret - exact).max())
    scale = np.abs(exact).max()
    e = errors["integrated"]
    assert e[0] > e[1] > e[2] and e[2] < 1e-6 * scale  # converges (what is left is the hold of the controls)
    assert e[0] < 1e-4 * scale < 1e-2 * errors["sampled"][0]  # at the env's dt: 100x closer than the left-point rule


def test_core_paths_agree_batched_scalar_and_episode():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(30, 40, 6), rng.uniform(0, 25, 6), rng.uniform(30, 40, 6), rng.uniform(0, 25, 6)])
    u = rng.uniform(-5, 10, (6, 2))
    theta = np.array([1.0, 5.0])
    for mode in game.REWARD_MODES:
        out = game.step(x, u, theta, last=np.arange(6) % 2 == 0, reward_mode=mode)
        for n in range(6):
            s = game.step_scalar(tuple(x[n]), *u[n], tuple(theta), P, n % 2 == 0, mode)
            np.testing.assert_array_equal(out.next_state[n], s.next_state)
            np.testing.assert_allclose(out.reward[n], s.reward, rtol=1e-12)
            np.testing.assert_allclose(out.terminal[n], s.terminal, rtol=0)
    np.testing.assert_array_equal(game.transition(x, u), dynamics.step(x, u, P.dt))
    with pytest.raises(ValueError, match="reward_mode"):
        game.step(x, u, theta, reward_mode="left")
    with pytest.raises(ValueError, match="control sequence"):
        game.episode_return(x[0], u[0], theta)


def test_initial_state_and_observation():
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    d = a.uniform(P.d0_low, P.d0_high, size=2)
    np.testing.assert_array_equal(game.initial_state(b), [d[0], P.v0, d[1], P.v0])
    batch = game.initial_state(np.random.default_rng(4), size=5)
    assert batch.shape == (5, 4) and np.all((batch[:, [0, 2]] >= P.d0_low) & (batch[:, [0, 2]] <= P.d0_high))
    x, t, u = (1.0, 2.0, 3.0, 4.0), 0.5, (-5.0, 7.0)
    obs = game.observation(np.array(x), t, np.array(u))
    o1, o2 = game.observation_scalar(x, t, u)
    np.testing.assert_array_equal(obs, np.stack([o1, o2]))
    np.testing.assert_array_equal(o2, np.array([3, 4, 1, 2, 0.5, 7, -5], np.float32))
    assert obs.dtype == np.float32
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = parallel_env()
        env_obs, _ = env.reset(seed=1)
        np.testing.assert_array_equal(env_obs["car_1"], game.observation(env.state()[:4], 0.0, (0.0, 0.0))[0])


def test_integrated_collision_far_from_a_zone_is_zero_on_both_paths():
    """The quadrature is skipped where a bound says C < 1e-15 over the step; the true integral is that small."""
    theta = (5.0, 5.0)
    for x in ((0.0, 18.0, 0.0, 18.0), (35.0, 18.0, 10.0, 18.0), (50.0, 18.0, 35.0, 0.0)):
        u = (10.0, -5.0)
        assert abs(quad_collision(x, u, theta)) < 1e-15 * B_DT
        assert game.step_scalar(x, *u, theta, P, False, "integrated").collision == 0.0
        assert float(game.step(x, u, theta, reward_mode="integrated").collision) == 0.0
    # next to the zone the bound does not fire: a tiny but non-zero integral is computed
    near = game.step_scalar((30.0, 18.0, 34.0, 18.0), 0.0, 0.0, theta, P, False, "integrated").collision
    assert near == pytest.approx(quad_collision((30.0, 18.0, 34.0, 18.0), (0.0, 0.0), theta), rel=1e-6)
    assert near < 0.0


@pytest.mark.parametrize("reward_mode", ["sampled", "integrated"])
def test_step_parts_are_step_on_components_bit_for_bit(reward_mode):
    """step_parts broadcasts the components instead of stacking them: every field equals step's, bit for bit,
    for shapes that broadcast (a decision's candidates: states × θ pairs × cars × actions) and per-row last flags."""
    from intersection_env.game import step, step_parts

    rng = np.random.default_rng(7)
    x = np.column_stack([rng.uniform(10, 25, 3), rng.uniform(5, 20, 3), rng.uniform(10, 25, 3), rng.uniform(5, 20, 3)])
    u = rng.uniform(-5, 10, (3, 1, 2, 5, 2))
    theta = np.array([[1.0, 1.0], [1.0, 5.0], [5.0, 1.0], [5.0, 5.0]])
    last = rng.random((3, 1, 1, 1)) < 0.5
    ref = step(x[:, None, None, None, :], u, theta[:, None, None, :], P, last, reward_mode)
    out = step_parts(
        *(x[:, None, None, None, i] for i in range(4)),
        u[..., 0],
        u[..., 1],
        theta[None, :, None, None, 0],
        theta[None, :, None, None, 1],
        P,
        last,
        reward_mode,
    )
    shape = ref.reward.shape[:-1]
    for i in range(2):
        assert np.array_equal(np.broadcast_to(out.reward[i], shape), ref.reward[..., i])
        assert np.array_equal(np.broadcast_to(out.effort[i], shape), ref.effort[..., i])
        assert np.array_equal(np.broadcast_to(out.terminal[i], shape), ref.terminal[..., i])
    assert np.array_equal(np.broadcast_to(out.collision, shape), ref.collision)
    for k in range(4):
        assert np.array_equal(np.broadcast_to(out.next_state[k], ref.next_state.shape[:-1]), ref.next_state[..., k])
