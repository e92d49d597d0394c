"""The vectorised env equals N PettingZoo envs step for step, bit for bit; auto-reset, seeding, errors."""

from __future__ import annotations

import math
import tracemalloc
import weakref

import numpy as np
import pytest
from scipy.special import expit

from intersection_env import parallel_env, streams, vector
from intersection_env.params import AGENTS, DEFAULT_ACTION_GRID
from intersection_env.rewards import SIGMOID_ONE, body_distance, sigmoid_rows
from intersection_env.vector import INFO_KEYS, MAX_NUM_ENVS, VectorIntersectionEnv, game_seed

SHARED = ("reward_collision", "collision", "distance")  # (N,) infos; the others are (N, 2), one column per car


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _pz_action(a, action_type):
    return np.array([a], dtype=np.float32) if action_type == "continuous" else int(a)


def _assert_game_equals(vec_obs, vec_infos, i, pz_obs, pz_infos):
    """Game i of the vector env's observations/infos equals a PettingZoo env's, bit for bit."""
    for j, agent in enumerate(AGENTS):
        assert _same_bits(vec_obs[i, j], pz_obs[agent])
        for key in INFO_KEYS:
            value = vec_infos[key][i] if key in SHARED else vec_infos[key][i, j]
            assert _same_bits(np.float64(value), np.float64(pz_infos[agent][key])), (key, i, j)


@pytest.mark.parametrize("reward_mode", ["sampled", "integrated"])
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_equals_n_pettingzoo_envs_step_for_step(reward_mode, action_type):
    n, seed, steps = 4, 11, 2 * 60 + 7  # two auto-resets
    vec = VectorIntersectionEnv(n, theta="a_na", reward_mode=reward_mode, action_type=action_type, seed=seed)
    envs = [parallel_env(theta="a_na", reward_mode=reward_mode, action_type=action_type) for _ in range(n)]
    obs, infos = vec.reset()
    for i, env in enumerate(envs):
        _assert_game_equals(obs, infos, i, *env.reset(seed=game_seed(seed, i)))
    rng = np.random.default_rng(0)
    collided = 0.0
    for _ in range(steps):
        if action_type == "continuous":  # float32 like a policy's output, partly outside [-5, 10] (clipped)
            actions = rng.uniform(-8.0, 13.0, size=(n, 2)).astype(np.float32)
        else:
            actions = rng.integers(0, len(DEFAULT_ACTION_GRID), size=(n, 2))
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        for i, env in enumerate(envs):
            pz = env.step({a: _pz_action(actions[i, j], action_type) for j, a in enumerate(AGENTS)})
            pz_obs, pz_rew, pz_term, pz_trunc, pz_infos = pz
            assert terminated[i] == pz_term["car_1"] == pz_term["car_2"]
            assert truncated[i] == pz_trunc["car_1"] == pz_trunc["car_2"]
            assert infos["_final_observation"][i] == terminated[i]
            for j, agent in enumerate(AGENTS):
                assert _same_bits(rewards[i, j], np.float64(pz_rew[agent]))
            if terminated[i]:  # same-step autoreset: the last observation in infos, the new episode's in obs
                _assert_game_equals(infos["final_observation"], infos, i, pz_obs, pz_infos)
                reset_obs, _ = env.reset()  # no seed: the env's generator continues, as the game's does
                for j, agent in enumerate(AGENTS):
                    assert _same_bits(obs[i, j], reset_obs[agent])
            else:
                _assert_game_equals(obs, infos, i, pz_obs, pz_infos)
            assert _same_bits(vec.global_state()[i], env.state())
        collided = min(collided, infos["reward_collision"].min())
    assert collided < -1.0  # the games went through the zone: the collision term was exercised


def test_staggered_games_reset_alone():
    """Games at different steps of their episodes: each one that ends is reset alone, the others go on."""
    n, seed = 3, 5
    vec = VectorIntersectionEnv(n, seed=seed)
    vec.reset()
    envs = [parallel_env() for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=game_seed(seed, i))
    offsets = np.array([59, 30, 0])  # steps already taken (the state is the same: time does not enter dynamics)
    vec._k[:] = offsets
    for env, k in zip(envs, offsets, strict=True):
        env._k = int(k)
    rng = np.random.default_rng(1)
    for step in range(35):
        actions = rng.uniform(-5.0, 10.0, size=(n, 2))
        obs, rewards, terminated, _, infos = vec.step(actions)
        expected = (offsets + step + 1) % 60 == 0
        np.testing.assert_array_equal(terminated, expected)
        for i, env in enumerate(envs):
            pz_obs, pz_rew, _, _, pz_infos = env.step({a: float(actions[i, j]) for j, a in enumerate(AGENTS)})
            assert _same_bits(rewards[i], np.array([pz_rew[a] for a in AGENTS]))
            if terminated[i]:
                _assert_game_equals(infos["final_observation"], infos, i, pz_obs, pz_infos)
                reset_obs, _ = env.reset()
                assert _same_bits(obs[i, 0], reset_obs["car_1"])
            else:
                _assert_game_equals(obs, infos, i, pz_obs, pz_infos)
    np.testing.assert_array_equal(vec.step_count, (offsets + 35) % 60)


def test_reset_games_restarts_only_the_named_games_as_their_own_envs_would():
    """reset_games([1, 3]): those two games draw their next episode from their own generator (what a reset of a
    lone PettingZoo env of that seed gives second), the others keep their state and step count."""
    n, seed = 4, 9
    vec = VectorIntersectionEnv(n, seed=seed)
    vec.reset()
    obs, *_ = vec.step(np.zeros((n, 2)))
    obs = vec.reset_games(np.array([1, 3]))
    assert obs.shape == (2, 2, 7)
    np.testing.assert_array_equal(vec.step_count, [1, 0, 1, 0])
    for row, i in enumerate((1, 3)):
        env = parallel_env()
        env.reset(seed=game_seed(seed, i))
        assert _same_bits(obs[row, 0], env.reset()[0]["car_1"])
    kept, *_ = vec.step(np.zeros((n, 2)))
    np.testing.assert_array_equal(vec.step_count, [2, 1, 2, 1])
    twin = VectorIntersectionEnv(n, seed=seed)  # the same games without the partial reset
    twin.reset()
    twin.step(np.zeros((n, 2)))
    assert _same_bits(kept[[0, 2]], twin.step(np.zeros((n, 2)))[0][[0, 2]])
    assert vec.reset_games(np.array([], dtype=np.int64)).shape == (0, 2, 7)
    for bad, match in (([4], r"\[0, 4\)"), ([-1], r"\[0, 4\)"), ([0.5], "integers"), ([[0]], "1-D")):
        with pytest.raises(ValueError, match=match):
            vec.reset_games(np.array(bad))
    np.testing.assert_array_equal(vec.step_count, [2, 1, 2, 1])  # a refused call changes nothing
    with pytest.raises(RuntimeError, match="reset"):
        VectorIntersectionEnv(2).reset_games(np.array([0]))


def test_distance_is_one_formula_on_floats_and_arrays_and_within_two_ulp_of_hypot():
    rng = np.random.default_rng(2)
    a = np.concatenate([np.abs(rng.normal(0.0, 20.0, 20000)), np.zeros(3), [1e-9, 3.0, 4.0]])
    b = np.concatenate([np.abs(rng.normal(0.0, 20.0, 20000)), [0.0, 2.5, 0.0], [7.0, 4.0, 3.0]])
    floats = np.array([body_distance(x, y, math.sqrt) for x, y in zip(a.tolist(), b.tolist(), strict=True)])
    assert _same_bits(body_distance(a, b, np.sqrt), floats)  # numpy's and Python's IEEE operations agree
    exact = np.array([math.hypot(x, y) for x, y in zip(a.tolist(), b.tolist(), strict=True)])  # ~correctly rounded
    assert np.all(np.abs(floats - exact) <= 2 * np.spacing(exact))
    np.testing.assert_array_equal(floats[-6:], [0.0, 2.5, 0.0, 7.0, 5.0, 5.0])  # one gap 0: the other; 3-4-5


def test_sigmoid_rows_is_expit_bit_for_bit_and_skips_only_exact_ones():
    rng = np.random.default_rng(3)
    edge = np.nextafter(SIGMOID_ONE, [-np.inf, np.inf])
    for live_share in (0.0, 0.1, 0.9, 1.0):  # both branches: indexed and whole-array
        live = rng.uniform(-800.0, SIGMOID_ONE, 5000)
        z = np.where(rng.random(5000) < live_share, live, rng.uniform(SIGMOID_ONE, 800.0, 5000))
        z[:4] = [*edge, SIGMOID_ONE, 36.7]
        assert _same_bits(sigmoid_rows(z), expit(z))
    assert np.array_equal(expit(np.array([36.74, SIGMOID_ONE])), [1.0, 1.0])  # where the skipping starts: 1 exactly
    assert expit(36.0) < 1.0
    assert np.isnan(sigmoid_rows(np.array([np.nan, 50.0, 60.0])))[0]


def test_seeding_per_game_and_reproducible():
    obs_a, _ = VectorIntersectionEnv(3, seed=7).reset()
    obs_b, _ = VectorIntersectionEnv(5).reset(seed=7)
    assert _same_bits(obs_a, obs_b[:3])  # game i's seed depends on (seed, i) only, not on N
    assert not np.array_equal(obs_b[0], obs_b[1])  # the games draw different initial states
    assert not np.array_equal(VectorIntersectionEnv(3).reset(seed=8)[0], obs_a)
    vec = VectorIntersectionEnv(2, seed=7)
    first = vec.reset()[0]
    second = vec.reset()[0]  # no seed: the generators continue, like env.reset() without a seed
    env = parallel_env()
    assert _same_bits(first[1, 0], env.reset(seed=game_seed(7, 1))[0]["car_1"])
    assert _same_bits(second[1, 0], env.reset()[0]["car_1"])
    assert _same_bits(vec.reset(seed=7)[0], first)


def test_initial_states_given():
    x0 = np.array([[16.0, 18.0, 17.5, 18.0], [19.0, 17.0, 15.0, 18.5]])
    vec = VectorIntersectionEnv(2, x0=x0, seed=0)
    obs, _ = vec.reset()
    np.testing.assert_array_equal(vec.state, x0)
    np.testing.assert_array_equal(obs[:, 0, :4], x0.astype(np.float32))
    np.testing.assert_array_equal(obs[:, 1, :4], x0[:, [2, 3, 0, 1]].astype(np.float32))
    for _ in range(60):
        obs, _, terminated, _, _ = vec.step(np.zeros((2, 2)))
    assert terminated.all()
    np.testing.assert_array_equal(vec.state, x0)  # the auto-reset starts from x0 again
    np.testing.assert_array_equal(vec.time, 0.0)
    vec.reset(x0=[20.0, 18.0, 20.0, 18.0])  # this episode only
    np.testing.assert_array_equal(vec.state, [[20.0, 18.0, 20.0, 18.0]] * 2)
    vec.step(np.zeros((2, 2)))
    np.testing.assert_allclose(vec.time, 0.05)


def test_interface():
    vec = VectorIntersectionEnv(3, theta=(1, 5), action_type="discrete")
    assert (vec.num_envs, vec.num_agents, vec.agents, vec.observation_dim) == (3, 2, AGENTS, 7)
    np.testing.assert_array_equal(vec.theta, [1.0, 5.0])
    np.testing.assert_array_equal(vec.action_grid, DEFAULT_ACTION_GRID)
    obs, infos = vec.reset(seed=0)
    assert obs.shape == (3, 2, 7) and obs.dtype == np.float32
    assert vec.state.shape == (3, 4) and vec.state.dtype == np.float64
    out = vec.step(np.zeros((3, 2), dtype=np.int64))
    assert [a.shape for a in out[:4]] == [(3, 2, 7), (3, 2), (3,), (3,)]
    assert out[1].dtype == np.float64 and out[2].dtype == bool and out[3].dtype == bool
    assert set(INFO_KEYS) <= set(out[4]) and set(INFO_KEYS) <= set(infos)
    assert VectorIntersectionEnv(1).action_grid is None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, r"num_envs must be an integer in \[1, 4,194,304\]"),
        ({"num_envs": 2.0}, r"num_envs must be an integer in \[1, 4,194,304\]"),
        ({"num_envs": MAX_NUM_ENVS + 1}, r"num_envs must be an integer in \[1, 4,194,304\].*got 4194305"),
        ({"num_envs": 10**7}, r"num_envs must be an integer in \[1, 4,194,304\]"),
        ({"num_envs": 2, "theta": "b_na"}, "theta must be"),
        ({"num_envs": 2, "theta": (1, -5)}, "theta must be"),
        ({"num_envs": 2, "reward_mode": "exact"}, "reward_mode must be one of"),
        ({"num_envs": 2, "action_type": "box"}, "action_type must be one of"),
        ({"num_envs": 2, "x0": [1.0, 2.0, 3.0]}, "x0 must be"),
        ({"num_envs": 2, "x0": [2000.0, 18.0, 15.0, 18.0]}, "x0 must be"),
        ({"num_envs": 2, "seed": -1}, "seed must be"),
        ({"num_envs": 2, "params": {"dt": 0.1}}, "params must be a GameParams"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VectorIntersectionEnv(**kwargs)


def test_bad_actions_leave_the_games_unchanged():
    vec = VectorIntersectionEnv(2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 2)))
    vec.reset()
    before = vec.state
    for bad, match in [
        (np.zeros((3, 2)), r"shape \(2, 2\).*got shape \(3, 2\)"),
        (np.zeros(2), "got shape"),
        (np.array([[0.0, np.nan], [0.0, 0.0]]), "finite.*game 0, car 2"),
        (np.array([["a", "b"], ["c", "d"]]), "got dtype"),
    ]:
        with pytest.raises(ValueError, match=match):
            vec.step(bad)
    np.testing.assert_array_equal(vec.state, before)
    np.testing.assert_array_equal(vec.step_count, 0)
    disc = VectorIntersectionEnv(2, action_type="discrete", seed=0)
    disc.reset()
    with pytest.raises(ValueError, match=r"indices in \[0, 4\].*got 5 at game 1, car 1"):
        disc.step(np.array([[0, 0], [5, 0]]))
    with pytest.raises(ValueError, match=r"integer array.*got dtype float64"):
        disc.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="seed must be"):
        vec.reset(seed=1.5)


@pytest.mark.parametrize("reward_mode", ["sampled", "integrated"])
def test_step_rows_is_step_scalar_row_for_row(reward_mode):
    """game.step_rows on N states (many in and near the zones) equals game.step_scalar of each, bit for bit."""
    from intersection_env import game

    rng = np.random.default_rng(3)
    n = 400
    x = np.column_stack([rng.uniform(25, 45, n), rng.uniform(0, 30, n), rng.uniform(25, 45, n), rng.uniform(0, 30, n)])
    u = rng.uniform(-5.0, 10.0, size=(n, 2))
    last = rng.random(n) < 0.5
    theta = (1.0, 5.0)
    rows = game.step_rows(*x.T, u[:, 0], u[:, 1], theta, last=last, reward_mode=reward_mode)
    for i in range(n):
        ref = game.step_scalar(tuple(x[i].tolist()), *u[i].tolist(), theta, last=bool(last[i]), reward_mode=reward_mode)
        assert _same_bits(np.array([a[i] for a in rows.next_state]), np.array(ref.next_state))
        assert _same_bits(np.array([a[i] for a in rows.reward]), np.array(ref.reward))
        assert _same_bits(rows.collision[i], np.float64(ref.collision))
    assert (rows.collision < -1.0).sum() > 50  # the collision term was large on many rows
    g = np.column_stack([x, rng.uniform(0, 3, n), u])
    obs = game.observation_from_state(g)
    for i in range(0, n, 37):
        ref = game.observation_scalar(tuple(x[i].tolist()), float(g[i, 4]), tuple(u[i].tolist()))
        assert _same_bits(obs[i, 0], ref[0]) and _same_bits(obs[i, 1], ref[1])


def test_marl_command_refuses_more_games_than_the_vector_env_takes(tmp_path, capsys):
    """``marl --num-envs`` beyond the vector env's MAX_NUM_ENVS (the command's own bound is lower): one clear error
    naming the flag before anything is written."""
    from training.__main__ import main

    out = tmp_path / "run"
    assert main(["marl", "--num-envs", str(MAX_NUM_ENVS + 1), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --num-envs") and len(err.splitlines()) == 1
    assert not out.exists()


def _lone_env_draws(seed: int, i: int, episodes: int) -> np.ndarray:
    """(episodes, 4): the initial states of the first resets of a PettingZoo env seeded ``game_seed(seed, i)``."""
    env = parallel_env()
    first = [env.reset(seed=game_seed(seed, i))[0]["car_1"][:4]]
    return np.array(first + [env.reset()[0]["car_1"][:4] for _ in range(episodes - 1)])


def test_reset_games_refuses_duplicates_and_the_stream_goes_on():
    """reset_games([1, 1]) is refused and changes nothing: game 1 draws on as a lone env, past 32 episodes."""
    n, seed, episodes = 3, 4, 40
    vec = VectorIntersectionEnv(n, seed=seed)
    draws = [vec.reset()[0][1, 0, :4]]
    for e in range(1, episodes):
        if e in (5, 31, 32):  # the old env's draw-ahead buffer of 32 episodes ran out at 32
            state = vec.global_state()
            with pytest.raises(ValueError, match=r"distinct.*\[1\]"):
                vec.reset_games([1, 1])
            with pytest.raises(ValueError, match=r"distinct.*\[0, 2\]"):
                vec.reset_games(np.array([2, 0, 2, 1, 0]))
            assert _same_bits(vec.global_state(), state)  # refused: nothing changed
        draws.append(vec.reset_games([1])[0, 0, :4])
    assert _same_bits(np.array(draws), _lone_env_draws(seed, 1, episodes))


def test_array_streams_are_numpys_generators_bit_for_bit():
    """The games' generators as arrays (SeedSequence and PCG64 over games) give numpy's own numbers."""
    idx = np.array([0, 1, 2, 3, 1000, 2**20 + 7, MAX_NUM_ENVS - 1])
    for seed in (0, 1, 7, 2**32 - 1, 2**32, 2**64 + 5, 2**128 - 1, 2**128 + 7, 3**200):
        seeds = streams.game_seeds(seed, int(idx.max()) + 1)[idx]
        assert seeds.tolist() == [game_seed(seed, int(i)) for i in idx], seed
    params = vector.GameParams(d0_low=3.25, d0_high=41.0, v0=12.5)  # another draw range
    for seed in (0, 11, 2**64 + 5):
        array, numpy = streams.ArrayStreams(seed, 20), streams.GeneratorStreams(seed, 20)
        for episode in range(70):
            games = None if episode % 3 else np.array([19, 0, 7])  # all games, or a few of them
            a, b = array.initial_states(games, params), numpy.initial_states(games, params)
            assert _same_bits(a, b), (seed, episode)
    assert streams.array_streams_exact()


def test_one_generator_per_game_where_the_array_streams_would_differ(monkeypatch):
    """Where the check against numpy fails, the env falls back to numpy generators: the same games."""
    monkeypatch.setattr(streams, "_ARRAY_STREAMS_EXACT", [False])
    vec = VectorIntersectionEnv(3, seed=7)
    first = vec.reset()[0]
    assert isinstance(vec._streams, streams.GeneratorStreams)
    for _ in range(60):
        obs, *_ = vec.step(np.zeros((3, 2)))
    monkeypatch.setattr(streams, "_ARRAY_STREAMS_EXACT", [True])
    twin = VectorIntersectionEnv(3, seed=7)
    assert isinstance(twin.reset()[0], np.ndarray) and isinstance(twin._streams, streams.ArrayStreams)
    assert _same_bits(first, VectorIntersectionEnv(3).reset(seed=7)[0])
    for _ in range(60):
        twin_obs, *_ = twin.step(np.zeros((3, 2)))
    assert _same_bits(obs, twin_obs)


def test_large_n_draws_each_game_as_its_lone_env():
    """100,000 games: the last one starts (and auto-resets) from its own seed's draws (cheap: no per-game objects)."""
    n, seed = 100_000, 12
    vec = VectorIntersectionEnv(n, seed=seed)
    obs, _ = vec.reset()
    expected = _lone_env_draws(seed, n - 1, 2)
    assert _same_bits(obs[n - 1, 0, :4], expected[0])
    assert _same_bits(vec.reset_games([n - 1])[0, 0, :4], expected[1])


def test_returned_arrays_are_never_overwritten_while_held_and_reused_once_dropped():
    """A step reuses an array it handed out only when nothing refers to it any more (no variable, view, container)."""
    n = 4
    vec = VectorIntersectionEnv(n, seed=0)
    vec.reset()
    rng = np.random.default_rng(5)
    held = []  # (what the caller kept, a copy made at the time)
    for k in range(130):  # two episode ends
        obs, rewards, terminated, _, infos = vec.step(rng.uniform(-5.0, 10.0, size=(n, 2)))
        if k % 7 == 0:
            held.append((obs, obs.copy()))
        if k % 11 == 0:
            held.append((rewards[:, 1], rewards[:, 1].copy()))  # only a view of it
        if k % 13 == 0:
            held.append(([infos], [{key: value.copy() for key, value in infos.items()}]))  # inside containers
        if "final_observation" in infos:
            held.append((infos["final_observation"][2:], infos["final_observation"][2:].copy()))
            held.append((memoryview(terminated), terminated.copy()))
    for kept, copy in held:
        if isinstance(kept, list):
            for key, value in copy[0].items():
                assert _same_bits(kept[0][key], value), key
        else:
            assert _same_bits(np.asarray(kept), copy)
    step = vec.step(np.zeros((n, 2)))
    old_rewards, old_obs = weakref.ref(step[1]), weakref.ref(step[0].base)
    del step
    obs, rewards, *_ = vec.step(np.zeros((n, 2)))
    assert rewards is old_rewards() and obs.base is old_obs()  # dropped: filled again, not allocated anew


def test_steady_steps_allocate_no_outputs_and_small_temporaries():
    """In mid-episode a step (the caller keeping the last step's arrays) allocates far less than its outputs."""
    n = 8 * vector._CHUNK
    vec = VectorIntersectionEnv(n, seed=0)
    vec.reset()
    actions = np.random.default_rng(0).uniform(-5.0, 10.0, size=(n, 2))
    out = [vec.step(actions) for _ in range(3)][-1]
    output_bytes = sum(a.nbytes for a in (*out[:4], *out[4].values()))  # obs, rewards, flags and the infos
    tracemalloc.start()
    try:
        for _ in range(3):
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            out = vec.step(actions)
            peak = tracemalloc.get_traced_memory()[1] - before
            assert peak < 0.25 * output_bytes, (peak, output_bytes)
    finally:
        tracemalloc.stop()
