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
        np.testing.assert_array_equal(nxt["car", "reward"].numpy()[..., 0], rewards.astype(np.float32))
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
        "import sys, intersection_env.adapters; "
        "print(sorted(m for m in ('stable_baselines3', 'torchrl', 'torch') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
