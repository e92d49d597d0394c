"""The PettingZoo environment: API compliance, seeding, and the game it plays against independent expectations."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test, state_test

import intersection_env
from intersection_env import DEFAULT_PARAMS, ENV_ID, GameParams, IntersectionParallelEnv, dynamics, rewards
from intersection_env.render import CAR_COLORS, IntersectionRenderer

AGENTS = ("car_1", "car_2")
DT, N = 0.05, 60


@pytest.fixture(autouse=True)
def _quiet_api_test_option():
    # PettingZoo's API tests reset with options={"options": 1}; the env warns about unknown keys (tested below).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"reset options \['options'\]")
        yield


# ------------------------------------------------------------- independent references (the game of docs/game.md)
def hand_running(x, u, theta):
    """f_i = −u_i² − b·C with C the product of four sigmoids; σ through tanh (not the model's expit)."""
    r, length, w, gamma, b = 70.0, 3.0, 1.5, 10.0, 1e4

    def sig(z):
        return 0.5 * (1.0 + math.tanh(0.5 * z))

    def g(d, th):
        return sig(gamma * (d - r / 2 + th * w / 2)) * sig(-gamma * (d - r / 2 - w / 2 - length))

    c = g(x[0], theta[0]) * g(x[2], theta[1])
    return (-(u[0] ** 2) - b * c, -(u[1] ** 2) - b * c), c


def hand_terminal(x):
    return (1e-6 * x[0] - (x[1] - 18.0) ** 2, 1e-6 * x[2] - (x[3] - 18.0) ** 2)


def hand_overlap(d1, d2):
    return 34.25 <= d1 <= 38.75 and 34.25 <= d2 <= 38.75


def hand_distance(d1, d2):
    # car body along its axis is [d − 35 − 3, d − 35]; the crossing square is [−0.75, 0.75]
    def gap(d):
        front, rear = d - 35.0, d - 38.0
        return max(0.0, rear - 0.75, -0.75 - front)

    return math.hypot(gap(d1), gap(d2))


def closed_form(x0, u, k):
    """Double integrator under piecewise-constant accelerations u (n, 2) after k steps, without recursion."""
    out = []
    for i, (di, vi) in enumerate(((0, 1), (2, 3))):
        uk = u[:k, i]
        weights = k - np.arange(k) - 0.5  # step j's acceleration acts for (k − j − 1/2)·dt² on the position
        out += [x0[di] + k * DT * x0[vi] + DT * DT * float(weights @ uk), x0[vi] + DT * float(uk.sum())]
    return out


def play(env, actions_per_step, seed=None, options=None):
    """Reset and step through an episode; returns the list of step outputs and the reset output."""
    first = env.reset(seed=seed, options=options)
    steps = []
    for a in actions_per_step:
        steps.append(env.step(a))
        if not env.agents:
            break
    return first, steps


def continuous(u1, u2):
    return {"car_1": np.array([u1], dtype=np.float32), "car_2": np.array([u2], dtype=np.float32)}


def snapshot(env):
    return (
        env.state().tolist(),
        env.step_count,
        env.theta,
        list(env.agents),
        env.np_random.bit_generator.state,
    )


# --------------------------------------------------------------------------- PettingZoo's own checks
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_pettingzoo_api_tests(action_type):
    parallel_api_test(intersection_env.parallel_env(action_type=action_type), num_cycles=200)
    api_test(intersection_env.env(action_type=action_type), num_cycles=200)
    state_test(intersection_env.env(action_type=action_type), intersection_env.parallel_env(action_type=action_type))
    parallel_seed_test(lambda: intersection_env.parallel_env(action_type=action_type))
    seed_test(lambda: intersection_env.env(action_type=action_type))


def test_registered_ids_make_the_env():
    par = pettingzoo.make("parallel", ENV_ID, action_type="discrete")
    assert isinstance(par, IntersectionParallelEnv) and par.action_space("car_1").n == 5
    aec = pettingzoo.make("aec", ENV_ID, theta=(1.0, 5.0))
    assert aec.unwrapped.theta == (1.0, 5.0)
    aec.reset(seed=3)
    turns = 0
    for agent in aec.agent_iter():
        _, _, term, trunc, _ = aec.last()
        aec.step(None if term or trunc else aec.action_space(agent).sample())
        turns += 1
    assert turns == 2 * N + 2  # 60 steps of two cars, then one dead step each


# --------------------------------------------------------------------------- seeding and starting state
def test_full_episode_is_determined_by_the_seed():
    def run(seed):
        env = intersection_env.parallel_env()
        rng = np.random.default_rng(123)
        actions = [continuous(*rng.uniform(-8, 13, size=2)) for _ in range(N)]
        return play(env, actions, seed=seed)

    (obs_a, info_a), steps_a = run(7)
    (obs_b, info_b), steps_b = run(7)
    assert len(steps_a) == len(steps_b) == N
    for agent in AGENTS:
        np.testing.assert_array_equal(obs_a[agent], obs_b[agent])
        assert info_a[agent] == info_b[agent]
    for sa, sb in zip(steps_a, steps_b, strict=True):
        for part_a, part_b in zip(sa, sb, strict=True):  # obs, rewards, terminations, truncations, infos
            for agent in AGENTS:
                if isinstance(part_a[agent], np.ndarray):
                    np.testing.assert_array_equal(part_a[agent], part_b[agent])
                else:
                    assert part_a[agent] == part_b[agent]
    (obs_c, _), steps_c = run(8)
    assert not np.array_equal(obs_a["car_1"], obs_c["car_1"])
    assert steps_a[-1][1] != steps_c[-1][1]


def test_default_start_distribution_and_reseeding():
    env = intersection_env.parallel_env()
    starts = np.array([env.reset(seed=s)[0]["car_1"] for s in range(200)])
    d = np.concatenate([starts[:, 0], starts[:, 2]])
    assert d.min() >= 15.0 and d.max() <= 20.0 and d.min() < 15.2 and d.max() > 19.8
    assert abs(np.corrcoef(starts[:, 0], starts[:, 2])[0, 1]) < 0.2  # d1, d2 drawn independently
    np.testing.assert_array_equal(starts[:, [1, 3]], 18.0)
    np.testing.assert_array_equal(starts[:, 4:], 0.0)
    assert env.theta == (5.0, 5.0)
    # without a seed, later resets continue the generator instead of repeating the episode
    env.reset(seed=1)
    a = env.reset()[0]["car_1"]
    b = env.reset()[0]["car_1"]
    assert not np.array_equal(a, b)


def test_reset_options_set_the_episode_and_do_not_persist():
    env = intersection_env.parallel_env(theta=(5.0, 1.0))
    obs, infos = env.reset(options={"initial_state": [30.0, 12.0, 31.5, 14.0], "theta": [1.0, 1.0]})
    np.testing.assert_array_equal(obs["car_1"], np.float32([30.0, 12.0, 31.5, 14.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(obs["car_2"], np.float32([31.5, 14.0, 30.0, 12.0, 0.0, 0.0, 0.0]))
    assert env.theta == (1.0, 1.0)
    assert set(infos["car_1"]) == set(env.step(continuous(0, 0))[4]["car_1"])  # same info keys at reset
    env.reset(seed=0)
    assert env.theta == (5.0, 1.0)
    with pytest.warns(UserWarning, match=r"inital_state.*accepted keys"):
        env.reset(options={"inital_state": [30.0, 12.0, 31.5, 14.0]})


# --------------------------------------------------------------------------- the game the env plays
def test_episode_dynamics_rewards_and_infos_against_independent_computation():
    x0 = [30.0, 11.0, 30.5, 12.0]  # both cars reach the crossing during the episode
    theta = (1.0, 5.0)
    rng = np.random.default_rng(5)
    raw = rng.uniform(-9.0, 14.0, size=(N, 2))  # about a quarter of them outside [-5, 10]
    applied = np.clip(raw.astype(np.float32).astype(np.float64), -5.0, 10.0)  # actions are sent as float32
    env = intersection_env.parallel_env()
    _, steps = play(env, [continuous(*a) for a in raw], options={"initial_state": x0, "theta": list(theta)})
    assert len(steps) == N
    x = list(x0)
    returns = np.zeros(2)
    running_sum, overlaps = np.zeros(2), 0
    for k, (obs, rew, term, trunc, info) in enumerate(steps, start=1):
        f, c = hand_running(x, applied[k - 1], theta)
        running_sum += f
        x = closed_form(x0, applied, k)
        last = k == N
        c_term = hand_terminal(x) if last else (0.0, 0.0)
        overlap = hand_overlap(x[0], x[2])
        overlaps += overlap
        for i, agent in enumerate(AGENTS):
            ego, other = (x[0:2], x[2:4]) if i == 0 else (x[2:4], x[0:2])
            u_own, u_other = applied[k - 1, i], applied[k - 1, 1 - i]
            expected_obs = np.float32([*ego, *other, k * DT, u_own, u_other])
            np.testing.assert_allclose(obs[agent], expected_obs, rtol=1e-6, atol=1e-5)
            assert env.observation_space(agent).contains(obs[agent])
            assert rew[agent] == pytest.approx(DT * f[i] + c_term[i], rel=1e-11, abs=1e-11)
            returns[i] += rew[agent]
            inf = info[agent]
            assert inf["applied_action"] == u_own
            assert inf["reward_effort"] == pytest.approx(-DT * u_own**2, rel=1e-12)
            assert inf["reward_collision"] == pytest.approx(-DT * 1e4 * c, rel=1e-10, abs=1e-12)
            assert inf["reward_terminal"] == pytest.approx(c_term[i], rel=1e-11, abs=1e-12)
            assert rew[agent] == inf["reward_effort"] + inf["reward_collision"] + inf["reward_terminal"]
            assert inf["collision"] == (1.0 if overlap else 0.0)
            assert inf["distance"] == pytest.approx(hand_distance(x[0], x[2]), abs=1e-9)
            assert all(type(v) in (float, int) for v in inf.values())
            assert term[agent] is last and trunc[agent] is False
    assert overlaps > 0  # the scenario exercises the collision terms
    np.testing.assert_allclose(env.state(), [*x, 3.0, *applied[-1]], rtol=1e-12)
    # an agent's return is its value v_i = dt·Σf_i + c_i(x_T)
    np.testing.assert_allclose(returns, DT * running_sum + hand_terminal(x), rtol=1e-10)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(continuous(0, 0))


def test_custom_horizon_and_step_give_the_right_episode_length():
    env = intersection_env.parallel_env(dt=0.1, horizon=2.0)
    _, steps = play(env, [continuous(1.0, -1.0)] * 100, seed=0)
    assert len(steps) == 20 and all(steps[-1][2].values())
    assert env.state()[4] == 2.0
    np.testing.assert_allclose(steps[0][0]["car_1"][[1, 3]], [18.1, 17.9], rtol=1e-6)


def test_discrete_actions_map_to_the_grid():
    grid = (-5.0, -1.0, 0.0, 2.5, 10.0)
    env = intersection_env.parallel_env(action_type="discrete", action_grid=grid)
    assert env.action_space("car_2").n == len(grid)
    env.reset(seed=0)
    v = env.state()[[1, 3]]
    for k1, k2 in [(0, 4), (1, 3), (np.int64(2), np.array(0)), (np.array([4]), 1)]:
        _, _, _, _, info = env.step({"car_1": k1, "car_2": k2})
        expected = np.array([grid[int(np.ravel(k1)[0])], grid[int(np.ravel(k2)[0])]])
        assert [info[a]["applied_action"] for a in AGENTS] == expected.tolist()
        v = v + DT * expected
        np.testing.assert_allclose(env.state()[[1, 3]], v, rtol=1e-12)


def test_out_of_range_actions_are_clipped_and_reported():
    env = intersection_env.parallel_env()
    env.reset(options={"initial_state": [15.0, 18.0, 16.0, 18.0]})
    obs, rew, _, _, info = env.step({"car_1": 25.0, "car_2": np.array(-100.0)})
    assert info["car_1"]["applied_action"] == 10.0 and info["car_2"]["applied_action"] == -5.0
    np.testing.assert_allclose(env.state()[[1, 3]], [18.0 + 10 * DT, 18.0 - 5 * DT])
    assert obs["car_1"][5] == 10.0 and obs["car_1"][6] == -5.0 and obs["car_2"][5] == -5.0
    assert rew["car_1"] == pytest.approx(-DT * 100.0, rel=1e-9)  # far from the crossing: effort only


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_observations_stay_inside_the_space_at_the_extremes(sign):
    env = intersection_env.parallel_env()
    u = 10.0 if sign > 0 else -5.0
    x0 = [sign * 1000.0, sign * 100.0, -sign * 1000.0, -sign * 100.0]
    _, steps = play(env, [continuous(u, -u)] * N, options={"initial_state": x0})
    for obs, *_ in steps:
        for agent in AGENTS:
            assert env.observation_space(agent).contains(obs[agent])
    assert env.state_space.contains(env.state())


def test_spaces_are_built_once():
    env = intersection_env.parallel_env()
    for agent in AGENTS:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.observation_space(agent).dtype == np.float32 and env.observation_space(agent).shape == (7,)
        np.testing.assert_array_equal(env.action_space(agent).low, [-5.0])
        np.testing.assert_array_equal(env.action_space(agent).high, [10.0])
    assert env.action_space("car_1") is not env.action_space("car_2")  # seeding one does not seed the other


def test_infos_are_fresh_dicts_every_step():
    env = intersection_env.parallel_env()
    env.reset(seed=0)
    seen = []
    for _ in range(3):
        info = env.step(continuous(1.0, 1.0))[4]
        seen += [info["car_1"], info["car_2"]]
    assert len({id(d) for d in seen}) == len(seen)
    seen[0]["applied_action"] = 99.0  # a wrapper mutating an info must not change what comes next
    assert env.step(continuous(1.0, 1.0))[4]["car_1"]["applied_action"] == 1.0


# --------------------------------------------------------------------------- bad input leaves the env unchanged
BAD_CONTINUOUS = [
    ({"car_1": np.array([np.nan], np.float32), "car_2": 0.0}, "car_1.*finite"),
    ({"car_1": 0.0, "car_2": np.inf}, "car_2.*finite"),
    ({"car_1": -np.inf, "car_2": 0.0}, "car_1.*finite"),
    ({"car_1": np.zeros(2), "car_2": 0.0}, r"car_1.*shape \(1,\)"),
    ({"car_1": 0.0, "car_2": np.zeros((1, 1))}, r"car_2.*shape \(1,\)"),
    ({"car_1": "fast", "car_2": 0.0}, "car_1.*number"),
    ({"car_1": None, "car_2": 0.0}, "car_1.*number"),
    ({"car_1": True, "car_2": 0.0}, "car_1.*number"),
    ({"car_1": 0.0}, r"missing agent\(s\): \['car_2'\]"),
    ({"car_1": 0.0, "car_2": 0.0, "car_3": 0.0}, r"unknown agent\(s\): \['car_3'\]"),
    ({"car_1": 0.0, "car_3": 0.0}, r"unknown agent\(s\): \['car_3'\].*missing agent\(s\): \['car_2'\]"),
    ([0.0, 0.0], "dict"),
]
BAD_DISCRETE = [
    ({"car_1": 5, "car_2": 0}, r"car_1.*index in \[0, 4\]"),
    ({"car_1": 0, "car_2": -1}, r"car_2.*index in \[0, 4\]"),
    ({"car_1": 1.0, "car_2": 0}, "car_1.*integer"),
    ({"car_1": 0, "car_2": np.array([1, 2])}, "car_2.*integer"),
    ({"car_1": np.array(0.5), "car_2": 0}, "car_1.*integer"),
    ({"car_1": False, "car_2": 0}, "car_1.*integer"),
]


@pytest.mark.parametrize(
    "action_type, actions, match",
    [("continuous", a, m) for a, m in BAD_CONTINUOUS] + [("discrete", a, m) for a, m in BAD_DISCRETE],
)
def test_bad_actions_raise_and_leave_the_env_unchanged(action_type, actions, match):
    env = intersection_env.parallel_env(action_type=action_type)
    twin = intersection_env.parallel_env(action_type=action_type)
    good = continuous(3.0, -2.0) if action_type == "continuous" else {"car_1": 3, "car_2": 1}
    for e in (env, twin):
        e.reset(seed=11)
        e.step(good)
    before = snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.step(actions)
    assert snapshot(env) == before
    out, out_twin = env.step(good), twin.step(good)
    np.testing.assert_array_equal(out[0]["car_1"], out_twin[0]["car_1"])
    assert out[1:] == out_twin[1:]


def test_step_before_reset_and_after_the_end_is_a_runtime_error():
    env = intersection_env.parallel_env()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(continuous(0, 0))
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    play(env, [continuous(0, 0)] * N, seed=0)
    before = env.state().tolist()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(continuous(0, 0))
    assert env.state().tolist() == before


def test_aec_refuses_a_bad_action_at_the_agent_that_gave_it():
    aec = intersection_env.env()
    aec.reset(seed=0)
    assert aec.agent_selection == "car_1"
    with pytest.raises(ValueError, match=r"car_1.*finite"):
        aec.step(np.array([np.nan], np.float32))
    assert aec.agent_selection == "car_1"
    aec.step(np.array([1.0], np.float32))
    aec.step(np.array([2.0], np.float32))
    assert aec.unwrapped.step_count == 1
    np.testing.assert_allclose(aec.state()[5:], [1.0, 2.0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.05}, "dt"),
        ({"horizon": 3.01}, "multiple of dt"),
        ({"dt": "0.05"}, "dt must be a number"),
        ({"theta": (0.0, 5.0)}, "theta.*positive"),
        ({"theta": (-1.0, 5.0)}, "theta.*positive"),
        ({"theta": (np.nan, 5.0)}, "theta.*non-finite"),
        ({"theta": (1.0, 5.0, 1.0)}, r"theta.*shape \(3,\)"),
        ({"theta": 5.0}, "theta"),
        ({"action_type": "box"}, "action_type.*continuous"),
        ({"action_grid": (0.0, 1.0)}, "only used with action_type='discrete'"),
        ({"action_type": "discrete", "action_grid": ()}, "non-empty"),
        ({"action_type": "discrete", "action_grid": (0.0, 12.0)}, r"in \[-5, 10\]"),
        ({"action_type": "discrete", "action_grid": (0.0, np.nan)}, "finite"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"params": {"dt": 0.05}}, "GameParams"),
        ({"reward_mode": "exact"}, r"reward_mode must be one of \('sampled', 'integrated'\)"),
        ({"reward_mode": None}, "reward_mode must be one of"),
        ({"theta": "a_b"}, "theta.*named pair"),
        ({"theta": ("a", "fast")}, "theta.*named pair"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        intersection_env.parallel_env(**kwargs)


def test_theta_accepts_pair_names_as_the_numbers_they_name():
    for spelling in ("a_na", ("a", "na"), "a,na", "1,5"):
        assert intersection_env.parallel_env(theta=spelling).theta == (1.0, 5.0)
    env = intersection_env.parallel_env()
    env.reset(options={"theta": "na_a"})
    assert env.theta == (5.0, 1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"options": {"initial_state": [15.0, 18.0, 16.0]}}, r"initial_state.*4 finite numbers.*shape \(3,\)"),
        ({"options": {"initial_state": [15.0, np.nan, 16.0, 18.0]}}, "initial_state.*non-finite"),
        ({"options": {"initial_state": [15.0, 18.0, 1e4, 18.0]}}, r"initial_state.*\|d\| <= 1000"),
        ({"options": {"initial_state": [15.0, 18.0, 16.0, -150.0]}}, r"initial_state.*\|v\| <= 100"),
        ({"options": {"initial_state": "15 18 16 18"}}, "initial_state"),
        ({"options": {"theta": [1.0, 0.0]}}, "theta.*positive"),
        ({"options": {"theta": [1.0]}}, "theta"),
        ({"options": [("theta", (1, 1))]}, "options must be None or a dict"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_bad_reset_arguments_raise_and_leave_the_episode_running(kwargs, match):
    env = intersection_env.parallel_env()
    env.reset(seed=2)
    env.step(continuous(1.0, 1.0))
    before = snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.reset(**kwargs)
    assert snapshot(env) == before
    env.step(continuous(1.0, 1.0))
    assert env.step_count == 2


# --------------------------------------------------------------------------- rendering
def test_rgb_array_shows_cars_and_danger_zones():
    env = intersection_env.parallel_env(render_mode="rgb_array")
    env.reset(options={"initial_state": [30.0, 18.0, 15.0, 18.0], "theta": [5.0, 5.0]})
    img = env.render()
    assert img.shape[2] == 3 and img.ndim == 3 and img.dtype == np.uint8
    r = env._renderer
    px = r.size / (2 * r.view)

    def pixel(wx, wy):
        return img[int((r.view - wy) * px), int((wx + r.view) * px)]

    # car 1's body spans world x in [30 - 38, 30 - 35] = [-8, -5] on the horizontal road
    np.testing.assert_array_equal(pixel(-6.5, 0.0), CAR_COLORS[0])
    # car 2's body spans y in [-23, -20] on the vertical road
    np.testing.assert_array_equal(pixel(0.0, -21.5), CAR_COLORS[1])
    # d1 = 32 m (world x = -3) is in car 1's danger zone for θ = 5 but not θ = 1
    shaded = pixel(-3.0, 0.0).copy()
    env.reset(options={"initial_state": [30.0, 18.0, 15.0, 18.0], "theta": [1.0, 5.0]})
    img = env.render()
    assert not np.array_equal(shaded, pixel(-3.0, 0.0))
    np.testing.assert_array_equal(pixel(-10.0, 0.0), pixel(10.0, 0.0))  # plain road on both sides
    assert not np.array_equal(pixel(-10.0, 0.0), pixel(-10.0, 5.0))  # road is not grass
    env.step(continuous(10.0, 10.0))
    assert not np.array_equal(env.render(), img)


def test_render_without_mode_and_headless_human_mode_do_not_crash():
    env = intersection_env.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        pytest.skip("an interactive backend is active; the headless path is not exercised")
    human = intersection_env.parallel_env(render_mode="human")
    with pytest.warns(UserWarning, match="interactive"):
        human.reset(seed=0)
    human.step(continuous(0.0, 0.0))
    human.close()


def test_renderer_rejects_bad_sizes():
    with pytest.raises(ValueError, match="pixels"):
        IntersectionRenderer(DEFAULT_PARAMS, size=10)
    assert IntersectionRenderer(GameParams(), size=128).frame([15, 18, 15, 18], 0.0, [1, 5]).shape == (128, 128, 3)


# --------------------------------------------------------------------------- the env's fast path is the model
def test_scalar_kernels_agree_with_the_batched_functions():
    rng = np.random.default_rng(9)
    n = 400
    x = np.column_stack(
        [rng.uniform(-200, 250, n), rng.uniform(-30, 40, n), rng.uniform(-200, 250, n), rng.uniform(-30, 40, n)]
    )
    x[: n // 2, [0, 2]] = rng.uniform(28, 42, (n // 2, 2))  # many near the crossing
    u = rng.uniform(-8, 13, (n, 2))
    theta = rng.choice([1.0, 5.0, 2.7], size=(n, 2))
    p = DEFAULT_PARAMS
    eff, coll = rewards.running_reward_terms(x, u, theta, p)
    c_batch = rewards.collision_term(x, theta, p)
    step_batch = dynamics.step(x, u, p.dt)
    term_batch = rewards.terminal_reward(x, p)
    dist_batch, phys_batch = rewards.car_distance(x, p), rewards.physical_collision(x, p)
    for i in range(n):
        d1, v1, d2, v2 = x[i].tolist()
        u1, u2 = u[i].tolist()
        t1, t2 = theta[i].tolist()
        c = rewards.collision_term_scalar(d1, d2, t1, t2, p)
        assert c == pytest.approx(c_batch[i], rel=1e-14, abs=1e-300)
        assert rewards.collision_term(x[i], theta[i], p) == c  # single-state call takes the scalar path
        e1, e2, cl = rewards.running_reward_terms_scalar(d1, d2, u1, u2, t1, t2, p)
        assert (e1, e2) == tuple(eff[i]) and cl == pytest.approx(coll[i], rel=1e-14, abs=1e-300)
        assert (*dynamics.car_step(d1, v1, u1, p.dt), *dynamics.car_step(d2, v2, u2, p.dt)) == tuple(step_batch[i])
        assert rewards.terminal_reward_scalar(d1, v1, d2, v2, p) == tuple(term_batch[i])
        assert rewards.car_distance_scalar(d1, d2, p) == pytest.approx(dist_batch[i], rel=1e-15, abs=0)
        assert rewards.physical_collision_scalar(d1, d2, p) == phys_batch[i]
        assert tuple(dynamics.clip_action(u[i], p)) == (dynamics.clip_scalar(u1, p), dynamics.clip_scalar(u2, p))
    np.testing.assert_array_equal(dynamics.clip_action(u, p), np.clip(u, -5, 10))
    assert math.isnan(dynamics.clip_scalar(math.nan, p))
    assert rewards.collision_term_scalar(-1e6, 36.0, 1.0, 1.0, p) == 0.0  # exp overflow handled
