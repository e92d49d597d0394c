"""The SB3 VecEnv and TorchRL EnvBase adapters: conventions, specs, and the same numbers as the vector env."""

from __future__ import annotations

import numpy as np
import pytest
from extras import require

from intersection_env.vector import VectorIntersectionEnv, game_seed

N, SEED, STEPS = 3, 4, 2 * 60 + 5  # two auto-resets


def _actions(action_type: str, steps: int = STEPS) -> np.ndarray:
    rng = np.random.default_rng(9)
    if action_type == "continuous":
        return rng.uniform(-6.0, 11.0, size=(steps, N, 2)).astype(np.float32)
    return rng.integers(0, 5, size=(steps, N, 2))


def _reference(action_type: str):
    """What the vector env gives for the same actions: per step (next obs before reset, rewards, ended, obs after)."""
    vec = VectorIntersectionEnv(N, action_type=action_type, seed=SEED)
    first, _ = vec.reset()
    out = []
    for a in _actions(action_type):
        obs, rewards, terminated, _, infos = vec.step(a)
        last = np.where(terminated[:, None, None], infos.get("final_observation", obs), obs)
        out.append((last, rewards, terminated, obs))
    return first, out


# --------------------------------------------------------------------------------------------- SB3
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_sb3_vec_env_follows_sb3_conventions(action_type):
    require("marl", "stable_baselines3")
    from intersection_env.adapters import sb3_vec_env

    env = sb3_vec_env(N, action_type=action_type, info_keys=("reward_collision", "applied_action"))
    assert env.num_envs == 2 * N
    assert env.seed(SEED) == [game_seed(SEED, j // 2) for j in range(2 * N)]
    first, reference = _reference(action_type)
    obs = env.reset()
    assert obs.shape == (2 * N, 7) and obs.dtype == np.float32
    assert all(env.observation_space.contains(o) for o in obs)
    np.testing.assert_array_equal(obs, first.reshape(2 * N, 7))  # sub-env 2i + j is car j + 1 of game i
    for a, (last, rewards, terminated, after) in zip(_actions(action_type), reference, strict=True):
        sb3_actions = a.reshape(2 * N, 1) if action_type == "continuous" else a.reshape(2 * N)
        obs, rew, dones, infos = env.step(sb3_actions)
        assert rew.dtype == np.float32 and dones.dtype == bool and len(infos) == 2 * N
        np.testing.assert_array_equal(obs, after.reshape(2 * N, 7))
        np.testing.assert_array_equal(rew, rewards.reshape(-1).astype(np.float32))
        np.testing.assert_array_equal(dones, np.repeat(terminated, 2))
        for j, info in enumerate(infos):
            assert ("terminal_observation" in info) == dones[j]
            if dones[j]:  # the last observation of the episode, as SB3 bootstraps from it
                np.testing.assert_array_equal(info["terminal_observation"], last[j // 2, j % 2])
                assert info["TimeLimit.truncated"] is False
        assert [info["reward_collision"] for info in infos[::2]] == [info["reward_collision"] for info in infos[1::2]]
    assert env.get_attr("theta", [0, 3])[1] is env.vec.theta
    assert env.env_method("global_state", indices=[2])[0].shape == (N, 7)
    assert env.env_is_wrapped(object) == [False] * (2 * N)
    with pytest.raises(ValueError, match="share one game object"):
        env.set_attr("reward_mode", "integrated", indices=[0])
    with pytest.raises(ValueError, match=r"actions must have shape \(6,\) or \(6, 1\)"):
        env.step(np.zeros((N, 2)))
    with pytest.raises(ValueError, match="info_keys"):
        sb3_vec_env(N, info_keys=("speed",))


def test_sb3_monitor_and_ppo_run():
    require("marl", "stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from intersection_env.adapters import sb3_vec_env

    env = VecMonitor(sb3_vec_env(2, seed=0))
    env.seed(0)
    env.reset()
    total = np.zeros(4)
    rng = np.random.default_rng(0)
    for _ in range(60):  # one episode: VecMonitor's return is the sum of each car's rewards
        _, rew, dones, infos = env.step(rng.uniform(-5.0, 10.0, size=(4, 1)))
        total += rew
    assert dones.all()
    np.testing.assert_allclose([info["episode"]["r"] for info in infos], total, rtol=1e-5)
    assert [info["episode"]["l"] for info in infos] == [60] * 4

    venv = VecNormalize(sb3_vec_env(4, seed=1), gamma=0.99)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=256, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (8, 1) and np.isfinite(actions).all()


# ----------------------------------------------------------------------------------------- TorchRL
@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_torchrl_env_passes_check_env_specs_and_matches_the_vector_env(action_type):
    import torch

    require("marl", "torchrl", "tensordict")
    from torchrl.envs.utils import check_env_specs

    from intersection_env.adapters import torchrl_env

    env = torchrl_env(N, action_type=action_type)
    check_env_specs(env)
    assert env.batch_size == torch.Size([N])
    env.set_seed(SEED)
    actions = torch.as_tensor(_actions(action_type))
    if action_type == "continuous":
        actions = actions.unsqueeze(-1)
    counter = iter(range(STEPS))

    def policy(td):
        td.set(("car", "action"), actions[next(counter)])
        return td

    td = env.rollout(STEPS, policy=policy, break_when_any_done=False)  # TorchRL resets ended games itself
    first, reference = _reference(action_type)
    np.testing.assert_array_equal(td["car", "observation"][:, 0].numpy(), first)
    for k, (last, rewards, terminated, after) in enumerate(reference):
        nxt = td["next"][:, k]
        np.testing.assert_array_equal(nxt["car", "observation"].numpy(), last)
        np.testing.assert_array_equal(nxt["state"].numpy(), last[:, 0])  # the global state, car_1's view
        np.testing.assert_array_equal(nxt["car", "reward"].numpy()[..., 0], rewards)  # float64, as computed
        np.testing.assert_array_equal(nxt["done"].numpy()[:, 0], terminated)
        np.testing.assert_array_equal(nxt["car", "terminated"].numpy()[..., 0], np.repeat(terminated[:, None], 2, 1))
        assert not nxt["truncated"].any()
        if k + 1 < STEPS:  # the next step starts from the new episode after an end
            np.testing.assert_array_equal(td["car", "observation"][:, k + 1].numpy(), after)


def test_torchrl_reset_of_some_games_in_mid_episode():
    import torch

    require("marl", "torchrl", "tensordict")
    from tensordict import TensorDict

    from intersection_env.adapters import torchrl_env

    env = torchrl_env(N, seed=2)
    td = env.reset()
    for _ in range(10):
        td = env.rand_step(td)
        td = td["next"].exclude("car")  # keep the root only; the next step reads its action
        td = env.rand_action(td)
    time_before = env.vec.time
    out = env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False]])}, batch_size=[N]))
    np.testing.assert_array_equal(env.vec.time, [0.0, time_before[1], time_before[2]])
    assert out["car", "observation"][0, 0, 4] == 0.0  # game 0 starts again at t = 0
    assert env._obs[1, 0, 4] == np.float32(time_before[1])  # the others go on


def test_adapters_import_the_libraries_lazily():
    import subprocess
    import sys

    code = (
        "import sys, intersection_env, intersection_env.adapters as a; "
        "print('SB3VecEnv' in dir(a), sorted(m for m in ('stable_baselines3', 'torchrl', 'torch') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True []"
    code = "import sys; from intersection_env.adapters import SB3VecEnv; print('torchrl' in sys.modules, SB3VecEnv)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False <class 'intersection_env.sb3_adapter.SB3VecEnv'>"


# ------------------------------------------------------------------------------------ errors and state
def test_sb3_bad_seed_is_refused_and_the_last_good_one_kept():
    require("marl", "stable_baselines3")
    from intersection_env.adapters import sb3_vec_env

    env = sb3_vec_env(N)
    env.seed(SEED)
    errors = []
    for bad in (-1, 1.5, "7"):
        with pytest.raises(ValueError) as err:
            env.seed(bad)
        errors.append(str(err.value))
    first, _ = _reference("continuous")
    np.testing.assert_array_equal(env.reset(), first.reshape(2 * N, 7))  # the seed SEED still applies
    assert all("seed must be None or a non-negative integer" in e for e in errors)


def test_torchrl_bad_seed_is_refused_and_the_last_good_one_kept():
    require("marl", "torchrl", "tensordict")
    from intersection_env.adapters import torchrl_env

    env = torchrl_env(N)
    env.set_seed(SEED)
    with pytest.raises(ValueError) as err:
        env.set_seed(-1)
    first, _ = _reference("continuous")
    np.testing.assert_array_equal(env.reset()["car", "observation"].numpy(), first)  # the seed SEED still applies
    assert "seed must be None or a non-negative integer" in str(err.value)


def _episode_rewards(env, actions) -> np.ndarray:
    """(60, 2N) rewards of one SB3 episode from reset under ``actions`` (60, 2N, 1)."""
    env.reset()
    return np.array([env.step(a)[1] for a in actions])


def test_sb3_set_attr_changes_the_game_or_refuses():
    require("marl", "stable_baselines3")
    from intersection_env.adapters import sb3_vec_env

    actions = np.zeros((60, 2 * N, 1))  # both cars at v0 through the zone: the collision term matters
    env = sb3_vec_env(N, x0=[16.0, 18.0, 16.5, 18.0])
    default = _episode_rewards(env, actions)
    env.set_attr("theta", "a_a")
    env.set_attr("reward_mode", "integrated")
    assert env.get_attr("reward_mode") == ["integrated"] * (2 * N)
    changed = _episode_rewards(env, actions)
    twin = sb3_vec_env(N, x0=[16.0, 18.0, 16.5, 18.0], theta="a_a", reward_mode="integrated")
    assert np.array_equal(changed, _episode_rewards(twin, actions))  # the game really changed
    assert not np.array_equal(changed, default)
    for name, value, match in (
        ("reward_mode", "bogus", "reward_mode must be one of"),
        ("theta", (1.0, -1.0), "theta must be"),
        ("num_envs", 7, r"set_attr can change \('theta', 'reward_mode'\)"),
        ("params", None, "set_attr can change"),
    ):
        with pytest.raises(ValueError, match=match):
            env.set_attr(name, value)
    assert env.get_attr("reward_mode")[0] == "integrated" and env.vec.num_envs == N  # refused: unchanged
    np.testing.assert_array_equal(env.get_attr("theta")[0], [1.0, 1.0])


def test_sb3_indices_out_of_range_are_an_index_error():
    require("marl", "stable_baselines3")
    from intersection_env.adapters import sb3_vec_env

    env = sb3_vec_env(N)
    assert len(env.get_attr("theta", indices=[-1, 0, 2 * N - 1])) == 3  # SB3's sub-env indices, as a list takes them
    for call in (
        lambda: env.get_attr("theta", indices=[99]),
        lambda: env.get_attr("theta", indices=2 * N),
        lambda: env.get_attr("theta", indices=[-2 * N - 1]),
        lambda: env.env_method("global_state", indices=[2 * N]),
        lambda: env.env_is_wrapped(object, indices=[6, 0]),
        lambda: env.set_attr("theta", "a_a", indices=[*range(2 * N), 2 * N]),
    ):
        with pytest.raises(IndexError, match=rf"out of range for {2 * N} sub-envs"):
            call()
    np.testing.assert_array_equal(env.vec.theta, [5.0, 5.0])


def test_torchrl_low_precision_actions_are_converted_or_refused_clearly():
    import torch

    require("marl", "torchrl", "tensordict")
    from intersection_env.adapters import torchrl_env

    rng = np.random.default_rng(3)
    values = torch.as_tensor(rng.uniform(-6.0, 11.0, size=(N, 2, 1))).to(torch.bfloat16)  # exact in float32
    out = {}
    for dtype in (torch.bfloat16, torch.float32):
        env = torchrl_env(N, seed=SEED)
        td = env.reset()
        td.set(("car", "action"), values.to(dtype))
        out[dtype] = env.step(td)["next"]
    assert (out[torch.bfloat16] == out[torch.float32]).all()
    env = torchrl_env(N, seed=SEED, action_type="discrete")
    td = env.reset()
    td.set(("car", "action"), torch.zeros(N, 2, dtype=torch.bfloat16))
    with pytest.raises(ValueError, match=r"integer indices into action_grid; got dtype torch.bfloat16"):
        env.step(td)


# ------------------------------------------------------------------------------------- classes, pickle
def test_adapter_classes_are_importable_and_picklable_mid_episode():
    import torch

    require("marl", "stable_baselines3", "torchrl", "tensordict")
    import pickle

    from intersection_env.adapters import SB3VecEnv, TorchRLIntersectionEnv, sb3_vec_env, torchrl_env

    actions = _actions("continuous", 100)
    sb3 = sb3_vec_env(N, info_keys=("distance",))
    assert isinstance(sb3, SB3VecEnv) and SB3VecEnv.__module__ == "intersection_env.sb3_adapter"
    sb3.seed(SEED)
    sb3.reset()
    for a in actions[:30]:
        sb3.step(a.reshape(-1, 1))
    clone = pickle.loads(pickle.dumps(sb3))
    for a in actions[30:]:  # through an episode end: the same numbers and auto-reset draws
        for x, y in zip(sb3.step(a.reshape(-1, 1)), clone.step(a.reshape(-1, 1)), strict=True):
            if isinstance(x, list):
                assert [sorted(i) for i in x] == [sorted(i) for i in y]
                assert all(np.array_equal(i[k], j[k]) for i, j in zip(x, y, strict=True) for k in i)
            else:
                np.testing.assert_array_equal(x, y)

    trl = torchrl_env(N, seed=SEED)
    assert isinstance(trl, TorchRLIntersectionEnv)
    td = trl.reset()
    for a in actions[:30]:
        _, td = trl.step_and_maybe_reset(td.set(("car", "action"), torch.as_tensor(a)[..., None]))
    twin, twin_td = pickle.loads(pickle.dumps((trl, td)))
    for a in actions[30:]:
        out, td = trl.step_and_maybe_reset(td.set(("car", "action"), torch.as_tensor(a)[..., None]))
        twin_out, twin_td = twin.step_and_maybe_reset(twin_td.set(("car", "action"), torch.as_tensor(a)[..., None]))
        assert (out == twin_out).all()
