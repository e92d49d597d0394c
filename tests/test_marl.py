"""The env and the agents inside real MARL libraries: SuperSuit + Stable-Baselines3, TorchRL, Gymnasium.

Tests that need an optional library skip without it (``pip install -e ".[marl]"``; CI installs it).
Every expectation is computed independently, by driving the plain PettingZoo env (or the policy
objects) directly with the same seeds and actions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from analytic_values import AnalyticValueSet
from gymnasium.utils.env_checker import check_env

import intersection_env
from agents.policies import EmpatheticPolicy
from agents.single_agent import make_opponent, make_single_car_env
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
    ss = pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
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
    pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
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
    pytest.importorskip("torchrl")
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
    pytest.importorskip("stable_baselines3")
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
    pytest.importorskip("stable_baselines3")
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
    pytest.importorskip("torchrl")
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
    from training.marl.train import TrainSettings

    base = dict(theta="a_na", steps=2 * 20 * N_STEPS, num_envs=20, epochs=1, minibatch=600, eval_every=1)
    return TrainSettings(**{**base, **kw})


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_seeded_marl_training_is_reproducible_and_saves_a_loadable_policy(tmp_path, algo):
    import json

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


def test_marl_training_resumes_to_the_uninterrupted_run(tmp_path):
    from training.marl.train import train

    whole = train(_tiny_settings(steps=3 * 20 * N_STEPS), tmp_path / "whole", progress=False)
    train(_tiny_settings(steps=3 * 20 * N_STEPS), tmp_path / "part", progress=False, stop_after=1)
    resumed = train(_tiny_settings(steps=3 * 20 * N_STEPS), tmp_path / "part", progress=False, resume=True)
    for p, q in zip(whole.net.state_dict().values(), resumed.net.state_dict().values(), strict=True):
        assert torch.equal(p, q)


def test_marl_command_refuses_to_overwrite_a_run_and_bad_flags(tmp_path, capsys):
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
