"""The env and the agents inside real MARL libraries: SuperSuit + Stable-Baselines3, TorchRL, Gymnasium.

Tests that need the marl extra skip without it, naming it (``pip install -e ".[marl]"``; CI installs it and
fails on such a skip: tests/extras.py).
Every expectation is computed independently, by driving the plain PettingZoo env (or the policy
objects) directly with the same seeds and actions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from analytic_values import AnalyticValueSet
from extras import require
from gymnasium.utils.env_checker import check_env

import intersection_env
from agents.opponents import make_opponent, make_single_car_env
from agents.policies import EmpatheticPolicy
from intersection_env import DEFAULT_PARAMS
from intersection_env.single_agent import SingleCarEnv

AGENTS = ("car_1", "car_2")
N_STEPS = DEFAULT_PARAMS.n_steps


@pytest.fixture(autouse=True)
def one_torch_thread():
    """SB3's MLPs are tiny: with 2 intra-op threads on a busy 2-core machine a PPO update is ~50x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def supersuit_sb3_vec_env(num_copies: int, seed: int, **env_kwargs):
    """The README's recipe: both cars of ``num_copies`` envs as one SB3 VecEnv, seeded copy by copy."""
    ss = require("marl", "supersuit", "stable_baselines3")
    vec = ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env(**env_kwargs))
    vec = ss.concat_vec_envs_v1(vec, num_copies, num_cpus=0, base_class="stable_baselines3")
    # SB3's seed() does not reach SuperSuit's ConcatVecEnv; its gymnasium reset does (copy i gets seed + i),
    # and the unseeded reset at the start of learn() then continues each copy's generator.
    vec.venv.reset(seed=seed)
    return vec


def constant(u: float):
    """A callable opponent that always accelerates with u [m/s²]."""
    return lambda obs: np.array([u], dtype=np.float32)


# ----------------------------------------------------------------- SuperSuit + SB3
def test_supersuit_vec_env_matches_plain_envs_across_episode_boundary():
    vec = supersuit_sb3_vec_env(2, seed=7)
    first = vec.reset()  # unseeded: continues the generators seeded by the recipe
    plain = [intersection_env.parallel_env() for _ in range(2)]
    for i, env in enumerate(plain):
        env.reset(seed=7 + i)
    expected = [env.reset()[0] for env in plain]
    # sub-env 2i is car_1 of copy i, 2i+1 its car_2
    np.testing.assert_array_equal(first, np.stack([expected[i][a] for i in range(2) for a in AGENTS]))

    rng = np.random.default_rng(0)
    for k in range(N_STEPS + 3):  # crosses the automatic reset after step 60
        actions = rng.uniform(-6.0, 11.0, size=(4, 1)).astype(np.float32)
        obs, rewards, dones, infos = vec.step(actions)
        want_obs, want_rew, terminal = [], [], []
        for i, env in enumerate(plain):
            o, r, *_ = env.step({a: actions[2 * i + j] for j, a in enumerate(AGENTS)})
            if not env.agents:
                terminal += [o[a] for a in AGENTS]
                o, _ = env.reset()
            want_obs += [o[a] for a in AGENTS]
            want_rew += [r[a] for a in AGENTS]
        np.testing.assert_array_equal(obs, np.stack(want_obs))
        np.testing.assert_allclose(rewards, want_rew, rtol=1e-6)
        last = k == N_STEPS - 1
        assert dones.tolist() == [last] * 4
        # SuperSuit writes terminal_observation into the dicts it gets: only fresh infos keep it out of later steps
        assert ["terminal_observation" in info for info in infos] == [last] * 4
        if last:
            np.testing.assert_array_equal(np.stack([info["terminal_observation"] for info in infos]), terminal)
        if not last:  # on the last step SuperSuit merges the auto-reset's infos over the step's
            assert infos[0]["applied_action"] == pytest.approx(float(np.clip(actions[0, 0], -5.0, 10.0)))


def _short_ppo(seed: int, total: int = 480):
    require("marl", "supersuit", "stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor

    vec = VecMonitor(supersuit_sb3_vec_env(2, seed=seed))
    set_random_seed(seed)  # torch and numpy: policy initialisation and action sampling
    model = PPO("MlpPolicy", vec, n_steps=N_STEPS, batch_size=120, n_epochs=2, device="cpu", verbose=0)
    initial = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=total)
    return model, initial


def test_ppo_shared_policy_trains_on_supersuit_env():
    model, initial = _short_ppo(seed=1)
    # 4 agents-as-envs × 60 steps per rollout; 2 rollouts cover 480 steps, each sub-env ran 2 episodes
    assert model.num_timesteps == 480
    episodes = list(model.ep_info_buffer)
    assert len(episodes) == 4 * 2
    assert all(ep["l"] == N_STEPS for ep in episodes)
    # one policy for both cars: the buffer holds both cars' transitions, and training moved the parameters
    assert model.rollout_buffer.observations.shape == (N_STEPS * 4, 7)  # flattened (step, sub-env) by training
    assert any(not np.allclose(p.detach(), q) for p, q in zip(model.policy.parameters(), initial, strict=True))


def test_seeded_supersuit_ppo_run_is_reproducible():
    a, _ = _short_ppo(seed=3)
    b, _ = _short_ppo(seed=3)
    c, _ = _short_ppo(seed=4)
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        np.testing.assert_array_equal(p.detach().numpy(), q.detach().numpy())
    np.testing.assert_array_equal(a.rollout_buffer.observations, b.rollout_buffer.observations)
    np.testing.assert_array_equal(a.rollout_buffer.actions, b.rollout_buffer.actions)
    np.testing.assert_array_equal(a.rollout_buffer.rewards, b.rollout_buffer.rewards)
    # a different seed gives a different run, so the equality above is not vacuous
    assert not np.array_equal(a.rollout_buffer.observations, c.rollout_buffer.observations)


# ------------------------------------------------------------------------ TorchRL
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_torchrl_pettingzoo_wrapper_passes_check_env_specs(action_type):
    require("marl", "torchrl")
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(intersection_env.parallel_env(action_type=action_type), use_mask=False)
    check_env_specs(env, seed=0)

    # a rollout equals the plain env under the same seed and the actions TorchRL sampled
    env.set_seed(11)  # resets with seed 11; the reset below continues the generator
    td = env.rollout(N_STEPS + 5, tensordict=env.reset(), auto_reset=False, break_when_any_done=True)
    assert td.batch_size[0] == N_STEPS and bool(td["next", "done"][-1].all())
    plain = intersection_env.parallel_env(action_type=action_type)
    plain.reset(seed=11)
    obs, _ = plain.reset()
    np.testing.assert_allclose(td["car", "observation"][0].numpy(), np.stack([obs[a] for a in AGENTS]))
    actions = td["car", "action"].numpy()
    for k in range(N_STEPS):
        step = {a: (int(actions[k, j]) if action_type == "discrete" else actions[k, j]) for j, a in enumerate(AGENTS)}
        _, rewards, _, _, infos = plain.step(step)
        np.testing.assert_allclose(
            td["next", "car", "reward"][k, :, 0].numpy(), [rewards[a] for a in AGENTS], rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(
            td["next", "car", "info", "distance"][k].numpy(), [infos[a]["distance"] for a in AGENTS], rtol=1e-5
        )


# -------------------------------------------------------------- single-agent view
@pytest.mark.parametrize("learner", AGENTS)
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_single_car_view_passes_gymnasium_check_env(learner, action_type):
    opponent = constant(3.0) if action_type == "continuous" else (lambda obs: 2)
    check_env(SingleCarEnv(opponent, learner=learner, action_type=action_type), skip_render_check=True)
    try:
        from stable_baselines3.common.env_checker import check_env as sb3_check_env
    except ImportError:
        return
    sb3_check_env(SingleCarEnv(opponent, learner=learner, action_type=action_type))


def test_single_car_view_with_game_policy_passes_check_env_and_renders():
    env = make_single_car_env("empathetic", learner="car_2", value_set=AnalyticValueSet(), render_mode="rgb_array")
    check_env(env)  # includes render()
    assert env.render().ndim == 3


@pytest.mark.parametrize("learner", AGENTS)
def test_single_car_view_is_the_parallel_env_with_the_opponent_in_the_loop(learner):
    other = AGENTS[1 - AGENTS.index(learner)]

    def rule(obs):
        return np.array([7.0 if obs[0] < obs[2] else -5.0], dtype=np.float32)  # the trailing car brakes

    seen = []
    view = SingleCarEnv(lambda obs: seen.append(obs.copy()) or rule(obs), learner=learner, theta=(1.0, 5.0))
    obs, _ = view.reset(seed=5)
    plain = intersection_env.parallel_env(theta=(1.0, 5.0))
    p_obs, _ = plain.reset(seed=5)
    np.testing.assert_array_equal(obs, p_obs[learner])
    rng = np.random.default_rng(1)
    for k in range(N_STEPS):
        u = rng.uniform(-5.0, 10.0, size=1).astype(np.float32)
        obs, reward, terminated, truncated, info = view.step(u)
        np.testing.assert_array_equal(seen[-1], p_obs[other])  # the opponent saw its own observation of step k
        p_obs, p_rew, _, _, p_info = plain.step({learner: u, other: rule(p_obs[other])})
        np.testing.assert_array_equal(obs, p_obs[learner])
        assert reward == p_rew[learner] and info["opponent_reward"] == p_rew[other]
        assert info["opponent_action"] == p_info[other]["applied_action"]
        assert info["distance"] == p_info[learner]["distance"]
        assert terminated == (k == N_STEPS - 1) and not truncated
    assert len(seen) == N_STEPS
    with pytest.raises(RuntimeError, match="reset"):
        view.step(u)


def test_single_car_view_drives_a_game_policy_like_the_plain_loop():
    values = AnalyticValueSet()
    view = make_single_car_env("empathetic", learner="car_1", learner_theta="a", opponent_theta="na", value_set=values)
    assert view.base_env.theta == (1.0, 5.0)
    twin = EmpatheticPolicy("car_2", "na", prior="na", value_set=values)
    plain = intersection_env.parallel_env(theta=(1.0, 5.0))
    for seed in (0, 1):  # two episodes: the view must reset the opponent's belief in between
        view.reset(seed=seed)
        p_obs, _ = plain.reset(seed=seed)
        twin.reset()
        for _ in range(N_STEPS):
            u = np.array([10.0], dtype=np.float32)
            _, _, _, _, info = view.step(u)
            p_obs, *_ = plain.step({"car_1": u, "car_2": twin.act(p_obs["car_2"])})
            assert info["opponent_action"] == float(twin.log[-1].action)
        np.testing.assert_array_equal(view.opponent.belief, twin.belief)


def test_single_car_view_rejects_bad_arguments():
    with pytest.raises(ValueError, match="learner"):
        SingleCarEnv(constant(0.0), learner="car_3")
    with pytest.raises(ValueError, match="opponent"):
        SingleCarEnv(42)
    with pytest.raises(ValueError, match="either a ready parallel env"):
        SingleCarEnv(constant(0.0), env=intersection_env.parallel_env(), theta=(1.0, 1.0))
    with pytest.raises(RuntimeError, match="reset"):
        SingleCarEnv(constant(0.0)).step(np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="opponent kind"):
        make_opponent("friendly", "car_2", "na", "na", value_set=AnalyticValueSet())
    with pytest.raises(ValueError, match="learner_theta"):
        make_single_car_env(constant(0.0), learner_theta="mild")


@pytest.mark.parametrize("action_type, bad", [("continuous", np.nan), ("discrete", 99)])
def test_a_refused_learner_action_leaves_the_single_car_episode_untouched(action_type, bad):
    """step(bad) raises before the opponent acts: the episode equals one where the bad calls never happened."""
    values = AnalyticValueSet()
    rng = np.random.default_rng(2)
    if action_type == "discrete":
        actions = [int(a) for a in rng.integers(0, 5, size=N_STEPS)]
    else:
        actions = [rng.uniform(-5.0, 10.0, size=1).astype(np.float32) for _ in range(N_STEPS)]

    def episode(disturb: bool):
        env = make_single_car_env("empathetic", learner="car_1", value_set=values, action_type=action_type)
        out = [env.reset(seed=4)[0]]
        for k, u in enumerate(actions):
            if disturb and k in (0, 1, 30, N_STEPS - 1):
                with pytest.raises(ValueError, match="action for car_1"):
                    env.step(bad)
            obs, reward, terminated, truncated, info = env.step(u)
            out.append((obs, reward, terminated, truncated, info))
        return out, env.opponent

    plain, plain_opponent = episode(disturb=False)
    disturbed, disturbed_opponent = episode(disturb=True)
    np.testing.assert_array_equal(plain[0], disturbed[0])
    for (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) in zip(plain[1:], disturbed[1:], strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1, i1) == (r2, te2, tr2, i2)
    assert plain[-1][2]  # the disturbed episode also ran to its end
    assert plain_opponent.log == disturbed_opponent.log
    np.testing.assert_array_equal(plain_opponent.log_belief, disturbed_opponent.log_belief)


def test_single_car_view_takes_theta_values_and_empathy_codes():
    values = AnalyticValueSet()
    by_name = make_single_car_env(
        "non_empathetic", learner="car_2", learner_theta="a", opponent_theta="na", value_set=values
    )
    by_value = make_single_car_env("ne", learner="car_2", learner_theta=1, opponent_theta=5.0, value_set=values)
    assert by_name.base_env.theta == by_value.base_env.theta == (5.0, 1.0)  # car order: the opponent is car 1
    assert type(by_value.opponent) is type(by_name.opponent) and by_value.opponent.theta == "na"
    assert make_opponent("complete", "car_1", 1, 5, value_set=values)._other_theta == 1  # index of "na"
    with pytest.raises(ValueError, match=r"opponent kind.*e, ne, complete"):
        make_opponent("x", "car_1", "a", "a", value_set=values)
    with pytest.raises(ValueError, match="opponent_theta"):
        make_single_car_env("e", opponent_theta=2, value_set=values)


def test_seeded_single_car_view_with_stochastic_opponent_is_reproducible():
    class Noisy:
        """A stochastic opponent that takes its randomness from the seed reset() hands it."""

        def reset(self, seed=None):
            self.rng = np.random.default_rng(seed)

        def act(self, obs):
            return self.rng.uniform(-5.0, 10.0, size=1).astype(np.float32)

    def episode(seed):
        env = SingleCarEnv(Noisy())
        env.reset(seed=seed)
        return [env.step(np.zeros(1, np.float32))[4]["opponent_action"] for _ in range(N_STEPS)]

    assert episode(3) == episode(3)
    assert episode(3) != episode(4)


def test_sb3_seed_reaches_the_single_car_view():
    require("marl", "stable_baselines3")
    from stable_baselines3 import PPO

    def run(seed):
        env = SingleCarEnv(constant(0.0), learner="car_2")
        model = PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=N_STEPS, n_epochs=1, seed=seed, device="cpu")
        model.learn(total_timesteps=2 * N_STEPS)
        return model.rollout_buffer.observations.copy(), model.rollout_buffer.actions.copy()

    (obs_a, act_a), (obs_b, act_b), (obs_c, _) = run(5), run(5), run(6)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(act_a, act_b)
    assert not np.array_equal(obs_a[0], obs_c[0])  # another seed, another initial state


# ------------------------------------------------------------ learning vs agents
def test_ppo_learns_against_an_empathetic_opponent_with_the_shipped_networks():
    require("marl", "stable_baselines3")
    from stable_baselines3 import PPO

    try:
        from agents.value_net import load_value_models

        values = load_value_models()
    except (ImportError, FileNotFoundError, ValueError) as err:
        pytest.skip(f"shipped value networks not available yet: {err}")
    env = make_single_car_env("empathetic", learner="car_1", value_set=values)
    model = PPO("MlpPolicy", env, n_steps=N_STEPS * 2, batch_size=60, n_epochs=2, seed=0, device="cpu", verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=N_STEPS * 4)
    assert model.num_timesteps == N_STEPS * 4
    assert any(not np.allclose(p.detach(), q) for p, q in zip(model.policy.parameters(), before, strict=True))
    # the trained policy drives the car through a full episode against the same opponent
    obs, _ = env.reset(seed=123)
    steps, done = 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        steps, done = steps + 1, terminated or truncated
    assert steps == N_STEPS and env.opponent.estimate is not None


def test_shared_policy_example_runs_and_reports(capsys):
    require("marl", "torchrl")
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "ppo_shared.py"
    spec = importlib.util.spec_from_file_location("ppo_shared_example", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.main(["--theta", "a_na", "--steps", "2400", "--num-envs", "20", "--seed", "0"]) == 0
    out = capsys.readouterr().out
    assert "trained 2,400 game steps" in out
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| ---")]
    # header, the replayed equilibrium (0 gap by definition) and the learned policy, on the 36 test x0 of a_na
    assert rows[1].startswith("| equilibrium (replayed) | 0.0 % | 100.0 % | +0.0 %")
    assert rows[2].startswith("| run |")
    assert "36 test x0 without ties" in out


# ------------------------------------------------------------------------ the learned-policy route
def _random_marl_policy(action_type: str = "continuous", seed: int = 0, theta: str = "a_na"):
    from agents.marl_policy import MARLPolicy, PolicyConfig, PolicyNet

    torch.manual_seed(seed)
    config = PolicyConfig(theta=theta, action_type=action_type)
    net = PolicyNet(config)
    with torch.no_grad():  # away from the near-zero initial last layer, so actions differ between inputs
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    return MARLPolicy(net, config)


def test_marl_policy_features_are_the_documented_normalisation():
    from agents.marl_policy import features

    obs = np.array([[15.0, 18.0, 55.0, 23.0, 3.0, -5.0, 10.0]], dtype=np.float32)
    f = features(obs, 1.0, 5.0).numpy()
    # (d - 40)/20, (v - 18)/5, t: (t - 1.5)/1.5, u/5, the gap (15 - 55)/5, θ: (θ - 3)/2
    np.testing.assert_allclose(f, [[-1.25, 0.0, 0.75, 1.0, 1.0, -1.0, 2.0, -8.0, -1.0, 1.0]], rtol=1e-6)


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_marl_policy_save_load_round_trip_gives_identical_actions(tmp_path, action_type):
    from agents.marl_policy import MARLPolicy

    policy = _random_marl_policy(action_type)
    policy.save(tmp_path / "p")
    loaded = MARLPolicy.load(tmp_path / "p", agent="car_2")
    obs = np.random.default_rng(0).uniform([15, 10, 15, 10, 0, -5, -5], [70, 25, 70, 25, 3, 10, 10], (50, 2, 7))
    both = np.array([0, 1])
    np.testing.assert_array_equal(policy.accelerations(obs, both), loaded.accelerations(obs, both))
    assert loaded.config == policy.config and loaded.agent == "car_2"
    # the actions are not all the same, so the equality is not vacuous
    assert np.unique(policy.accelerations(obs, both)).size >= 4
    with pytest.raises(FileNotFoundError, match="not a saved MARL policy"):
        MARLPolicy.load(tmp_path / "missing")
    with pytest.raises(ValueError, match="other game constants"):
        MARLPolicy.load(tmp_path / "p", params=intersection_env.GameParams(collision_weight=1.0))


def test_marl_policy_car_2_sees_its_own_theta_first():
    """Car 2 of a_na is non-aggressive: its input is (obs, θ = 5, other θ = 1), car 1's (obs, 1, 5)."""
    from agents.marl_policy import features

    policy = _random_marl_policy("continuous")
    obs = np.array([18.0, 18.0, 17.0, 18.0, 0.0, 0.0, 0.0], dtype=np.float32)
    car2 = policy.for_agent("car_2")
    with torch.no_grad():
        want1 = float(policy.net(features(obs, 1.0, 5.0))[0]) * 5.0
        want2 = float(policy.net(features(obs, 5.0, 1.0))[0]) * 5.0
    assert policy.act(obs)[0] == pytest.approx(np.clip(want1, -5, 10), abs=1e-6)
    assert car2.act(obs)[0] == pytest.approx(np.clip(want2, -5, 10), abs=1e-6)
    assert want1 != pytest.approx(want2)
    a = policy.act(obs)
    assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (1,)
    assert isinstance(_random_marl_policy("discrete").act(obs), int)
    with pytest.raises(ValueError, match="7 finite floats"):
        policy.act(obs[:6])


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_marl_policy_drives_single_car_view_like_the_plain_loop(action_type):
    policy = _random_marl_policy(action_type)
    opponent = policy.for_agent("car_2")
    view = SingleCarEnv(opponent, learner="car_1", theta=(1, 5), action_type=action_type)
    obs, _ = view.reset(options={"initial_state": (17.0, 18.0, 18.0, 18.0)})
    plain = intersection_env.parallel_env(theta=(1, 5), action_type=action_type)
    want, _ = plain.reset(options={"initial_state": (17.0, 18.0, 18.0, 18.0)})
    total = 0.0
    for _ in range(N_STEPS):
        np.testing.assert_array_equal(obs, want["car_1"])
        act = policy.act(obs)
        obs, reward, terminated, _, info = view.step(act)
        want, rewards, *_ = plain.step({"car_1": act, "car_2": opponent.act(want["car_2"])})
        assert reward == rewards["car_1"] and info["opponent_reward"] == rewards["car_2"]
        total += reward
    assert terminated and np.isfinite(total)


def _tiny_settings(**kw):
    from training.marl.train import MARLTrainConfig

    base = dict(theta="a_na", steps=2 * 20 * N_STEPS, num_envs=20, epochs=1, minibatch=600, eval_every=1)
    return MARLTrainConfig(**{**base, **kw})


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_seeded_marl_training_is_reproducible_and_saves_a_loadable_policy(tmp_path, algo):
    import json

    require("marl", "torchrl", "tensordict")

    from agents.marl_policy import MARLPolicy
    from training.marl.train import train

    a = train(_tiny_settings(algo=algo), tmp_path / "a", progress=False)
    b = train(_tiny_settings(algo=algo), tmp_path / "b", progress=False)
    c = train(_tiny_settings(algo=algo, seed=1), tmp_path / "c", progress=False)
    for (name, p), q in zip(a.net.state_dict().items(), b.net.state_dict().values(), strict=True):
        assert torch.equal(p, q), name
    assert any(
        not torch.equal(p, q) for p, q in zip(a.net.state_dict().values(), c.net.state_dict().values(), strict=True)
    )
    # training moved the actor away from its initialisation
    from agents.marl_policy import PolicyNet

    torch.manual_seed(0)
    init = PolicyNet(a.config)
    assert any(
        not torch.equal(p, q) for p, q in zip(a.net.state_dict().values(), init.state_dict().values(), strict=True)
    )
    loaded = MARLPolicy.load(tmp_path / "a")
    obs = np.random.default_rng(1).uniform(15, 25, (30, 2, 7))
    np.testing.assert_array_equal(loaded.accelerations(obs, [0, 1]), a.accelerations(obs, [0, 1]))
    hist = json.loads((tmp_path / "a" / "history.json").read_text())
    assert hist["steps"] == [20 * N_STEPS, 40 * N_STEPS] and len(hist["eval"]) == 2
    assert (tmp_path / "a" / "learning_curve.png").stat().st_size > 1000


def test_marl_command_refuses_to_overwrite_a_run_and_bad_flags(tmp_path, capsys):
    require("marl", "torchrl", "tensordict")
    from training.__main__ import main

    out = tmp_path / "run"
    args = ["marl", "--theta", "a,na", "--steps", "1200", "--num-envs", "20", "--out", str(out), "--quiet"]
    assert main(args) == 0
    before = (out / "policy.pt").read_bytes()
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "policy.pt").read_bytes() == before  # untouched
    assert main([*args, "--force"]) == 0
    assert main(["marl", "--theta", "x_y", "--out", str(tmp_path / "bad")]) == 2
    assert "theta pair" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


# ------------------------------------------------------------ the trainer's run directory
# A run as the command line makes it (3 iterations of 20 games, the default recipe otherwise).
CLI_ARGS = ["--theta", "a_na", "--steps", str(3 * 20 * N_STEPS), "--num-envs", "20"]


def _cli_settings():
    from training.marl.train import MARLTrainConfig

    return MARLTrainConfig(theta="a_na", steps=3 * 20 * N_STEPS, num_envs=20)


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """``whole``: the uninterrupted run; ``partial``: the same run stopped after its first iteration.
    Also the wall time [s] of the whole run's training."""
    import time

    require("marl", "torchrl", "tensordict")
    from training.marl.train import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the command line does
    root = tmp_path_factory.mktemp("marl_cli")
    train(_cli_settings(), root / "partial", progress=False, stop_after=1)
    start = time.perf_counter()
    train(_cli_settings(), root / "whole", progress=False)
    seconds = time.perf_counter() - start
    torch.set_num_threads(threads)
    return root, seconds


def _copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _same_run(a, b):
    """The saved policies are equal bit for bit and so are the learning curves (not the CPU seconds)."""
    import json

    wa, wb = (torch.load(d / "policy.pt", weights_only=True) for d in (a, b))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ha, hb = (json.loads((d / "history.json").read_text()) for d in (a, b))
    for key in ("settings", "saved_iteration", "steps", "train_social", "train_collision", "eval"):
        assert ha[key] == hb[key], key


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def _no_training(*args, **kwargs):
    raise AssertionError("the run trained although it should have been refused first")


class _TouchOnLoad:
    """A pickle payload: unpickling it calls open(marker, "w"), creating the marker file."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_resume_never_runs_code_from_a_crafted_checkpoint(tmp_path, capsys):
    require("marl", "torchrl", "tensordict")
    from training.__main__ import main

    out, marker = tmp_path / "run", tmp_path / "ran"
    out.mkdir()
    torch.save({"settings": _TouchOnLoad(marker)}, out / "checkpoint.pt")
    torch.load(out / "checkpoint.pt", weights_only=False)  # the payload is real: an unrestricted load runs it
    assert marker.exists()
    marker.unlink()
    assert main(["marl", *CLI_ARGS, "--out", str(out), "--resume", "--quiet"]) == 2
    line = _one_error_line(capsys)
    assert str(out / "checkpoint.pt") in line and "refused unread" in line, line
    assert not marker.exists()


@pytest.mark.parametrize(
    "damage, words",
    [
        ("garbage", "cannot be read"),
        ("empty", "empty or truncated"),
        ("truncated", "truncated"),
        ("not a checkpoint", "not a checkpoint of this trainer"),
        ("other settings", "other settings"),
    ],
)
def test_a_damaged_checkpoint_is_one_error_line_naming_it(tmp_path, capsys, cli_runs, damage, words):
    from training.__main__ import main

    out = _copy_run(cli_runs[0] / "partial", tmp_path / "run")
    ckpt = out / "checkpoint.pt"
    good = ckpt.read_bytes()
    args = list(CLI_ARGS)
    if damage == "garbage":
        ckpt.write_bytes(np.random.default_rng(0).bytes(len(good)))
    elif damage == "empty":
        ckpt.write_bytes(b"")
    elif damage == "truncated":
        ckpt.write_bytes(good[: len(good) // 2])
    elif damage == "not a checkpoint":
        torch.save({"weights": torch.zeros(3)}, ckpt)
    else:
        args[-1] = "21"  # --num-envs
    before = ckpt.read_bytes()
    assert main(["marl", *args, "--out", str(out), "--resume", "--quiet"]) == 2
    line = _one_error_line(capsys)
    assert str(ckpt) in line and words in line, line
    assert ckpt.read_bytes() == before


def test_a_failed_checkpoint_write_keeps_the_last_good_one(tmp_path, cli_runs):
    """``ulimit -f``: the write of the next checkpoint fails (EFBIG); the previous one stays whole and resumes."""
    import resource

    from training.marl.train import train

    root, _ = cli_runs
    out = _copy_run(root / "partial", tmp_path / "run")
    good = (out / "checkpoint.pt").read_bytes()
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (len(good) // 2, hard))  # Python ignores SIGXFSZ: writes fail
    try:
        with pytest.raises(OSError, match=r"cannot write .*checkpoint\.pt: File too large"):
            train(_cli_settings(), out, resume=True, progress=False)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert (out / "checkpoint.pt").read_bytes() == good
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in (root / "partial").iterdir())
    train(_cli_settings(), out, resume=True, progress=False)  # room again: on from the kept checkpoint
    _same_run(out, root / "whole")


def test_a_failed_policy_save_keeps_the_saved_policy(tmp_path, monkeypatch):
    import errno
    import os

    first, second = _random_marl_policy(seed=0), _random_marl_policy(seed=1)
    first.save(tmp_path / "p")
    before = {p.name: p.read_bytes() for p in (tmp_path / "p").iterdir()}
    real_save = torch.save

    def disk_full(obj, f, *args, **kwargs):
        if isinstance(f, (str, os.PathLike)):
            f = open(f, "wb")  # in place, the old code's way
        f.write(b"PK\x03\x04 half a policy")  # a partial write, as a full disk leaves it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError, match="No space left"):
        second.save(tmp_path / "p")
    monkeypatch.setattr(torch, "save", real_save)
    assert {p.name: p.read_bytes() for p in (tmp_path / "p").iterdir()} == before


def test_a_second_writer_is_refused_and_a_foreign_directory_kept(tmp_path, capsys, monkeypatch):
    import os
    import subprocess
    import sys
    from pathlib import Path

    import training.marl.train as marl_train
    from training.__main__ import main

    monkeypatch.setattr(marl_train, "_collect", _no_training)
    out = tmp_path / "run"
    # another process is writing into out (the process holding a lock may take it again, so not this one)
    hold = f"from training.io import write_lock\nwith write_lock({str(out)!r}, 'marl'):\n"
    hold += " print('held', flush=True)\n input()"  # holds it until told (or its stdin closes with this process)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    holder = subprocess.Popen(
        [sys.executable, "-c", hold], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["marl", *CLI_ARGS, "--out", str(out), "--quiet"]) == 2
        line = _one_error_line(capsys)
        assert str(out) in line and f"PID {holder.pid}" in line, line
    finally:
        holder.communicate("\n", timeout=60)
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for flags in ([], ["--resume"]):
        assert main(["marl", *CLI_ARGS, "--out", str(foreign), "--quiet", *flags]) == 2
        line = _one_error_line(capsys)
        assert str(foreign) in line and "does not hold a MARL run" in line, line
    assert os.listdir(foreign) == ["notes.txt"] and (foreign / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("flag", ["--resume", "--force"])
def test_an_unwritable_run_directory_is_refused_before_training(tmp_path, capsys, monkeypatch, cli_runs, flag):
    import os

    import training.marl.train as marl_train
    from training.__main__ import main

    out = _copy_run(cli_runs[0] / "partial", tmp_path / "run")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(marl_train, "_collect", _no_training)
    if os.geteuid() == 0:  # root writes anywhere: make the file system refuse writes under out instead
        real_open = os.open

        def refusing_open(path, flags, *rest, **kw):
            if str(path).startswith(str(out)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                raise PermissionError(13, "Permission denied", str(path))
            return real_open(path, flags, *rest, **kw)

        monkeypatch.setattr(os, "open", refusing_open)
    else:
        out.chmod(0o555)
    try:
        assert main(["marl", *CLI_ARGS, "--out", str(out), "--quiet", flag]) == 2
    finally:
        out.chmod(0o755)
    line = _one_error_line(capsys)
    assert str(out) in line and "cannot write" in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize(
    "flag, value, words",
    [
        ("--steps", "1" + "0" * 400, "--steps: must be a whole number in [1, 1,000,000,000,000]; got a number of"),
        ("--steps", "0", "--steps: must be a whole number in [1, "),
        ("--seed", "-1", "--seed: must be a whole number in [0, 4,294,967,295]; got -1"),
        ("--seed", str(2**32), "--seed: must be a whole number in [0, 4,294,967,295]"),
        ("--num-envs", "0", "--num-envs: must be a whole number in [1, 100,000]; got 0"),
        ("--num-envs", "1000000", "--num-envs: must be a whole number in [1, 100,000]"),
        ("--epochs", "0", "--epochs: must be a whole number in [1, 10,000]; got 0"),
        ("--lr", "0", "--lr: must be a finite number > 0; got 0.0"),
        ("--lr", "nan", "--lr: invalid finite number value: 'nan'"),
        ("--gamma", "1.5", "--gamma: must be a finite number in (0, 1]; got 1.5"),
        ("--lmbda", "-0.1", "--lmbda: must be a finite number in [0, 1]; got -0.1"),
        ("--entropy-coef", "-1", "--entropy-coef: must be a finite number >= 0; got -1.0"),
        ("--hidden", "0", "--hidden: must be 1 to 8 whole-number layer widths in [1, 4096]; got (0,)"),
        ("--theta", "a,b", "--theta: theta pair must be"),
        ("--resume", None, "--resume: no checkpoint at"),
        ("--force --resume", None, "exclude each other"),
    ],
)
def test_bad_marl_flags_are_one_error_line_and_leave_no_directory(tmp_path, capsys, monkeypatch, flag, value, words):
    import training.marl.train as marl_train
    from training.__main__ import main

    monkeypatch.setattr(marl_train, "_collect", _no_training)
    out = tmp_path / "new" / "run"
    flags = {"--theta": "a_na", "--steps": "1200", "--num-envs": "20", "--seed": "0"}
    extra = flag.split() if value is None else []
    if value is not None:
        flags[flag] = value
    args = ["marl", *[x for kv in flags.items() for x in kv], "--out", str(out), "--quiet", *extra]
    assert main(args) == 2
    line = _one_error_line(capsys)
    assert words in line, line
    assert not out.exists()


def _marl_settings(argv):
    from training.__main__ import command_parser
    from training.marl.train import settings_from_args

    return settings_from_args(command_parser("marl").parse_args(["marl", *argv]))


def test_marl_defaults_are_the_recipe_of_the_shipped_policies():
    """No flag but θ and the algorithm: the settings each shipped policy recorded in its policy.json (they were
    trained with the defaults), and those records still make MARLTrainConfig (the field names are unchanged)."""
    import json
    from dataclasses import asdict

    from agents.marl_policy import shipped_policy_dirs
    from training.marl.run_dir import PRUNED_SETTINGS
    from training.marl.train import MARLTrainConfig

    dirs = shipped_policy_dirs()
    assert len(dirs) == 5
    for d in dirs:
        recorded = json.loads((d / "policy.json").read_text())["config"]["training"]
        kept = {k: v for k, v in recorded.items() if k not in ("cpu_seconds", "saved_iteration", *PRUNED_SETTINGS)}
        assert {k: recorded[k] for k in PRUNED_SETTINGS} == PRUNED_SETTINGS
        settings = _marl_settings(["--theta", recorded["theta"], "--algo", recorded["algo"]])
        assert asdict(settings) == {**kept, "hidden": tuple(kept["hidden"])}, d
        assert MARLTrainConfig(**kept) == settings


def test_every_marl_setting_is_a_flag_and_reaches_the_settings():
    from dataclasses import fields

    from training.marl.train import MARLTrainConfig

    argv = "--theta 1,5 --algo mappo --steps 1200 --seed 3 --num-envs 20 --action-type discrete --lr 5e-4"
    argv += " --epochs 2 --minibatch 600 --clip-epsilon 0.1 --entropy-coef 0 --gamma 0.99 --lmbda 0.9"
    argv += " --max-grad-norm 1 --hidden 32 16 8 --init-std 0.5 --reward-scale 10 --eval-every 3 --no-select"
    want = dict(theta="a_na", algo="mappo", steps=1200, seed=3, num_envs=20, action_type="discrete", lr=5e-4)
    want |= dict(epochs=2, minibatch=600, clip_epsilon=0.1, entropy_coef=0.0, gamma=0.99, lmbda=0.9)
    want |= dict(max_grad_norm=1.0, hidden=(32, 16, 8), init_std=0.5, reward_scale=10.0, eval_every=3, select=False)
    default = MARLTrainConfig()
    assert set(want) == {f.name for f in fields(MARLTrainConfig)}
    assert all(getattr(default, k) != v for k, v in want.items())  # every flag has to act
    assert _marl_settings(argv.split()) == MARLTrainConfig(**want)


def test_marl_training_resumes_to_the_uninterrupted_run(tmp_path, cli_runs):
    from training.marl.train import train

    root, _ = cli_runs
    out = _copy_run(root / "partial", tmp_path / "run")
    train(_cli_settings(), out, resume=True, progress=False)
    _same_run(out, root / "whole")


def test_a_checkpoint_recording_the_pruned_switches_still_resumes(tmp_path, monkeypatch, cli_runs):
    """final_std and advantage_norm were ablation switches: a checkpoint with their kept values is accepted
    (the run reaches its next rollout), one made with a dropped value is refused."""
    import training.marl.train as marl_train

    class Accepted(Exception):
        pass

    def accepted(*args, **kwargs):
        raise Accepted

    monkeypatch.setattr(marl_train, "_collect", accepted)
    out = _copy_run(cli_runs[0] / "partial", tmp_path / "run")
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert "final_std" not in ckpt["settings"] and "advantage_norm" not in ckpt["settings"]
    ckpt["settings"] = {**ckpt["settings"], "final_std": None, "advantage_norm": "game"}
    torch.save(ckpt, out / "checkpoint.pt")
    with pytest.raises(Accepted):
        marl_train.train(_cli_settings(), out, resume=True, progress=False)
    ckpt["settings"]["advantage_norm"] = "batch"
    torch.save(ckpt, out / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"other settings.*advantage_norm"):
        marl_train.train(_cli_settings(), out, resume=True, progress=False)


def test_marl_killed_at_a_random_moment_resumes_to_the_uninterrupted_run(tmp_path, capsys, cli_runs):
    """SIGKILL of `marl` at a seeded random moment after its first checkpoint (possibly inside a write),
    then --resume: the saved policy and the learning curve equal the uninterrupted run's bit for bit.
    While it runs, a second run into its directory is refused."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from training.__main__ import main
    from training.io import LOCK_NAME

    root, seconds = cli_runs
    out = tmp_path / "killed"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "training", "marl", *CLI_ARGS, "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        # a second run into the same directory meanwhile is refused at once, naming the one that writes it
        assert main(["marl", *CLI_ARGS, "--out", str(out), "--quiet", "--resume"]) == 2
        line = _one_error_line(capsys)
        assert str(out) in line and f"PID {proc.pid}" in line, line
        time.sleep(np.random.default_rng(7).uniform(0.0, 0.5) * seconds)  # within the two iterations left
        running = proc.poll() is None
        if running:
            os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert running, "the kill should land while the run is working"
    assert (out / LOCK_NAME).exists()  # the killed run never released its lock file: the next run takes it over
    assert main(["marl", *CLI_ARGS, "--out", str(out), "--quiet", "--resume"]) == 0
    _same_run(out, root / "whole")
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no lock, no temporary file left
