"""``python -m training marl``: multi-agent PPO on the native vector env.

One actor is shared by both cars (:class:`agents.marl_policy.PolicyNet`: a car's own ego-first
observation and the two θ, known to both). The critic is the difference between the algorithms:

- ``ippo``: each car's value from its own observation (TorchRL ``MultiAgentMLP``, decentralised,
  parameters shared by the cars);
- ``mappo``: each car's value from the global state (``MultiAgentMLP`` centralised: both cars'
  inputs concatenated, one head per car, since their rewards differ).

PPO through TorchRL: ``ProbabilisticActor`` (Gaussian on the acceleration, or categorical over the
grid), ``ClipPPOLoss`` and its GAE value estimator, on TensorDicts of batch size [games, 60 steps]
with the group ``"car"`` (2 agents) collected by TorchRL's ``rollout`` from the package's own TorchRL env
(:class:`intersection_env.torchrl_adapter.TorchRLIntersectionEnv` of the vector env).
Every game is reset together at each iteration (seed derived from ``--seed`` and the iteration), so
one iteration is one whole episode per game and no rollout is cut at an episode boundary.

Rewards (why they are scaled): the collision term pays −dt·b·C ≈ −500 per step while both cars are
in their danger zones, a normal episode −0.2 … −240 in all. The critic regresses *scaled* returns,
r / :data:`REWARD_SCALE` (a constant, so the optimal policy does not change), with a Huber loss:
collision episodes then weigh as a few units, in the Huber's linear part, and do not drown the
O(0.01–1) differences between good episodes; advantages are normalised per game (and once more per
minibatch by ``ClipPPOLoss``). Observations enter as (entry − centre)/scale with fixed constants
(:data:`agents.marl_policy.OBS_CENTER`, ``OBS_SCALE``): no running statistics, so a saved policy is a
pure function of the observation.

Selection: every ``eval_every`` iterations the deterministic policy plays the 121 x0 of the data set's
train mesh (never the test x0); the iterate with the best mean social value there is the one saved
(the deterministic policy's quality wanders while PPO improves the stochastic one).

Output directory: ``policy.pt`` + ``policy.json`` (the policy object, :class:`agents.marl_policy.MARLPolicy`),
``history.json`` (the learning curve's numbers), ``learning_curve.png`` and ``checkpoint.pt`` (actor,
critic, optimiser and RNG state after the last finished iteration, tensors and plain data only: ``--resume``
reads it with ``torch.load(weights_only=True)``, continues from it and ends exactly where an uninterrupted
run ends). Every file is replaced atomically (a kill or a full disk leaves the previous one whole); one
run writes a directory at a time (the lock ``.lock``, :func:`training.io.write_lock`). A directory that
holds a run is never overwritten without ``--force``, nor one holding anything else.
"""

from __future__ import annotations

import argparse
import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.marl_policy import MARLPolicy, PolicyConfig, PolicyNet, check_hidden, features
from intersection_env.params import ACTION_TYPES, DEFAULT_PARAMS, GameParams, paper_theta_pair
from intersection_env.rewards import physical_collision
from training.cli import add_config_arguments, add_theta_argument, config_from_args, option, parse_thetas
from training.io import strict_json, write_lock
from training.marl.run_dir import (
    CHECKPOINT,
    claim_run_dir,
    plot_history,
    read_checkpoint,
    remove_stale_temporaries,
    state_error,
    torch_bytes,
    write_artefact,
)

__all__ = [
    "ALGOS",
    "MAX_NUM_ENVS",
    "MAX_SEED",
    "MAX_STEPS",
    "REWARD_SCALE",
    "MARLTrainConfig",
    "check_whole",
    "default_run_dir",
    "register",
    "settings_from_args",
    "train",
]

ALGOS = ("ippo", "mappo")
REWARD_SCALE = 100.0
"""Rewards are divided by this before PPO sees them (see the module docstring)."""
MAX_STEPS = 10**12
"""Largest ``--steps`` accepted (game steps in all; 4·10⁶ train a shipped policy)."""
MAX_SEED = 2**32 - 1
"""Largest ``--seed`` accepted (seeds are whole numbers in [0, MAX_SEED])."""
MAX_NUM_ENVS = 100_000
"""Largest ``--num-envs`` accepted (games collected together; the batch is num_envs × 60 × 2 car-steps)."""


def check_whole(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int, or a ``ValueError`` naming ``name`` and the accepted range [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        big = isinstance(value, int) and abs(value) >= 10**30
        shown = f"a number of about {int(value.bit_length() * 0.30103) + 1} digits" if big else repr(value)
        raise ValueError(f"{name} must be a whole number in [{lo:,}, {hi:,}]; got {shown}")
    return int(value)


_REALS: dict[str, tuple[str, Callable[[float], bool]]] = {
    "lr": ("> 0", lambda v: v > 0),
    "init_std": ("> 0", lambda v: v > 0),
    "reward_scale": ("> 0", lambda v: v > 0),
    "clip_epsilon": ("> 0", lambda v: v > 0),
    "max_grad_norm": ("> 0", lambda v: v > 0),
    "entropy_coef": (">= 0", lambda v: v >= 0),
    "gamma": ("in (0, 1]", lambda v: 0 < v <= 1),
    "lmbda": ("in [0, 1]", lambda v: 0 <= v <= 1),
}
"""{real-valued setting: (its accepted range in words, the check)}."""
_RUN_FIELDS = ("algo", "steps", "seed", "num_envs", "action_type")
"""The settings the command line shows first; the rest are PPO's (their own help group)."""


@dataclass(frozen=True)
class MARLTrainConfig:
    """Settings of one training run (recorded in ``policy.json`` and the checkpoint).

    Each field but ``theta`` is a flag of ``python -m training marl`` (:func:`training.cli.option`: the help text
    below is the flag's), ``theta`` is the one ``--theta`` pair (:func:`training.cli.add_theta_argument`).
    """

    theta: str = "na_na"
    algo: str = option("ippo", "ippo: a critic of the car's own observation; mappo: of the global state", choices=ALGOS)
    steps: int = option(
        4_000_000,
        f"game steps in all (one step of one game, both cars), 1 … {MAX_STEPS:,}; rounded up to whole iterations",
        metavar="N",
    )
    seed: int = option(0, f"seed of the env, the networks and the sampling, 0 … {MAX_SEED:,}", metavar="N")
    num_envs: int = option(
        250, f"games collected together, 1 … {MAX_NUM_ENVS:,}; an iteration is num-envs × 60 game steps", metavar="N"
    )
    action_type: str = option(
        "continuous", "continuous: a Gaussian acceleration; discrete: one from a grid", choices=ACTION_TYPES
    )
    lr: float = option(1e-3, "Adam learning rate at the start; it decays linearly to 0 over the run", metavar="X")
    epochs: int = option(5, "PPO epochs over each iteration's samples, 1 … 10,000", metavar="N")
    minibatch: int = option(3000, "samples (car-steps) per PPO minibatch", metavar="N")
    clip_epsilon: float = option(0.2, "PPO's clipping of the probability ratio, > 0", metavar="X")
    entropy_coef: float = option(1e-3, "weight of the entropy bonus, >= 0", metavar="X")
    gamma: float = option(
        1.0, "discount in (0, 1]; 1: the plain sum of rewards over the fixed 3 s horizon (t is observed)", metavar="X"
    )
    lmbda: float = option(0.95, "GAE's λ, in [0, 1]", metavar="X")
    max_grad_norm: float = option(0.5, "gradients are clipped to this norm, > 0", metavar="X")
    hidden: tuple[int, ...] = option((64, 64), "hidden-layer widths of the actor and of the critic", metavar="W")
    init_std: float = option(
        1.0,
        "standard deviation of the Gaussian policy at the start, in units of the action scale (1: 5 m/s²); learned",
        metavar="X",
    )
    reward_scale: float = option(
        REWARD_SCALE, "rewards are divided by this before PPO sees them (the critic's returns stay O(1))", metavar="X"
    )
    eval_every: int = option(
        2,
        "iterations between deterministic evaluations (train-mesh x0: selection; test x0: the curve)",
        metavar="N",
    )
    select: bool = option(
        True, "save the iterate with the best mean social value on the train-mesh x0 (validation), not the last one"
    )

    def __post_init__(self) -> None:
        name, _ = paper_theta_pair(self.theta)
        object.__setattr__(self, "theta", name)
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; accepted: {', '.join(ALGOS)}")
        if self.action_type not in ACTION_TYPES:
            raise ValueError(f"unknown action_type {self.action_type!r}; accepted: {', '.join(ACTION_TYPES)}")
        bounds = {
            "steps": (1, MAX_STEPS),
            "seed": (0, MAX_SEED),
            "num_envs": (1, MAX_NUM_ENVS),
            "epochs": (1, 10_000),
            "minibatch": (1, 10**9),
            "eval_every": (1, 10**9),
        }
        for key, (lo, hi) in bounds.items():
            object.__setattr__(self, key, check_whole(key, getattr(self, key), lo, hi))
        for key, (words, accepted) in _REALS.items():
            value = getattr(self, key)
            real = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
            if not (real and accepted(value)):
                raise ValueError(f"{key} must be a finite number {words}; got {value!r}")

    @property
    def iterations(self) -> int:
        return math.ceil(self.steps / (self.num_envs * DEFAULT_PARAMS.n_steps))


def default_run_dir(algo: str, theta: str) -> Path:
    """``runs/marl/<algo>_<theta>`` under the working directory."""
    return Path("runs") / "marl" / f"{algo}_{theta}"


# ------------------------------------------------------------------------ modules
class _LocScale(nn.Module):
    """Gaussian head of the shared actor: (loc, scale) of the network's normalised action a."""

    def __init__(self, net: PolicyNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.net(x)
        return loc, self.net.log_std.exp().expand_as(loc)


def _build(settings: MARLTrainConfig, config: PolicyConfig) -> tuple[PolicyNet, Any, Any, Any]:
    """(actor net, TorchRL actor, TorchRL critic, ClipPPOLoss)."""
    from tensordict.nn import InteractionType, TensorDictModule
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor
    from torchrl.modules.distributions import IndependentNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    net = PolicyNet(config)
    if net.log_std is not None:
        with torch.no_grad():
            net.log_std.fill_(math.log(settings.init_std))
    if settings.action_type == "continuous":
        body = TensorDictModule(
            _LocScale(net), in_keys=[("car", "features")], out_keys=[("car", "loc"), ("car", "scale")]
        )
        actor = ProbabilisticActor(
            body,
            in_keys={"loc": ("car", "loc"), "scale": ("car", "scale")},
            out_keys=[_POLICY_ACTION],
            distribution_class=IndependentNormal,
            return_log_prob=True,
            log_prob_key=("car", "action_log_prob"),
            default_interaction_type=InteractionType.RANDOM,
        )
    else:
        body = TensorDictModule(net, in_keys=[("car", "features")], out_keys=[("car", "logits")])
        actor = ProbabilisticActor(
            body,
            in_keys={"logits": ("car", "logits")},
            out_keys=[_POLICY_ACTION],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
            log_prob_key=("car", "action_log_prob"),
            default_interaction_type=InteractionType.RANDOM,
        )
    n_in = net.body[0].in_features
    critic_net = MultiAgentMLP(
        n_agent_inputs=n_in,
        n_agent_outputs=1,
        n_agents=2,
        centralised=settings.algo == "mappo",
        share_params=settings.algo == "ippo",
        depth=len(settings.hidden),
        num_cells=list(settings.hidden),
        activation_class=nn.Tanh,
    )
    critic = TensorDictModule(critic_net, in_keys=[("car", "features")], out_keys=[("car", "state_value")])
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=settings.clip_epsilon,
        entropy_coeff=settings.entropy_coef,
        normalize_advantage=True,
        loss_critic_type="smooth_l1",
    )
    loss.set_keys(
        reward=("car", "reward"),
        action=_POLICY_ACTION,
        sample_log_prob=("car", "action_log_prob"),
        value=("car", "state_value"),
        done=("car", "done"),
        terminated=("car", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=settings.gamma, lmbda=settings.lmbda)
    return net, actor, critic, loss


# ------------------------------------------------------------------------ rollouts
_POLICY_ACTION = ("car", "policy_action")
"""The actor's sample: the network's normalised action a [N, 2, 1] (continuous) or grid index [N, 2]; the env's
("car", "action") is u = action_scale · a, or the index."""
_KEPT = [("car", "features"), _POLICY_ACTION, ("car", "action_log_prob"), ("next", "car", "features")]
_KEPT += [("next", "car", k) for k in ("reward", "done", "terminated")]


def _features(obs: np.ndarray, theta: tuple[float, float]) -> torch.Tensor:
    """Features (..., 2, 10) of both cars' observations (..., 2, 7) (row 0 car 1: own θ1, other θ2)."""
    th = np.asarray(theta, dtype=np.float32)
    return features(obs, th, th[::-1])


class _Features(nn.Module):
    """("car", "observation") [N, 2, 7] -> ("car", "features") [N, 2, 10] of a θ pair known to both cars."""

    def __init__(self, theta: tuple[float, float]) -> None:
        super().__init__()
        self.theta = theta

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return _features(obs.numpy(), self.theta)


class _EnvAction(nn.Module):
    """The actor's sample -> the env's action: accelerations action_scale · a [m/s²] (float32), or the index."""

    def __init__(self, scale: float | None) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return a if self.scale is None else a * self.scale


def _rollout_policy(actor: Any, theta: tuple[float, float], action_scale: float | None) -> Any:
    """The TorchRL policy that drives :class:`~intersection_env.torchrl_adapter.TorchRLIntersectionEnv`:
    observation -> features -> the actor's sample and log-probability -> the env's ("car", "action")."""
    from tensordict.nn import TensorDictModule, TensorDictSequential

    return TensorDictSequential(
        TensorDictModule(_Features(theta), in_keys=[("car", "observation")], out_keys=[("car", "features")]),
        actor,
        TensorDictModule(_EnvAction(action_scale), in_keys=[_POLICY_ACTION], out_keys=[("car", "action")]),
    )


def _collect(env: Any, policy: Any, settings: MARLTrainConfig, seed: int, theta: tuple[float, float]) -> tuple:
    """One episode of every game of the TorchRL env ``env`` under ``policy`` (:func:`_rollout_policy`): the
    TensorDict [num_envs, 60] the loss reads (rewards scaled by ``reward_scale``) and the episodes' true returns
    (num_envs, 2) and physical collisions (num_envs,)."""
    k_steps = env.vec.params.n_steps
    env.set_seed(seed)
    with torch.no_grad():
        data = env.rollout(k_steps, policy=policy, auto_reset=True, break_when_any_done=False)
    data["next", "car", "features"] = _features(data["next", "car", "observation"].numpy(), theta)
    reward = data["next", "car", "reward"]  # [N, 60, 2, 1] float64, as the game computed them
    returns = np.zeros((reward.shape[0], 2))
    for k in range(k_steps):  # summed step by step (the order of an episode)
        returns += reward[:, k, :, 0].numpy()
    seen = data["next", "car", "observation"][:, :, 0, :4].numpy().astype(np.float64)  # the last one: the episode's
    collided = physical_collision(seen, env.vec.params).any(axis=1)
    data["next", "car", "reward"] = (reward / settings.reward_scale).float()
    return data.select(*_KEPT), {"returns": returns, "collided": collided}


def evaluate_policy(policy: MARLPolicy, x0: np.ndarray, params: GameParams = DEFAULT_PARAMS) -> dict[str, np.ndarray]:
    """The deterministic shared policy on both cars from each x0 (K, 4), on the vector env.

    Returns ``states`` (K, 61, 4), ``actions`` (K, 60, 2) applied accelerations [m/s²],
    ``returns`` (K, 2) (sampled rewards, the env's) and ``collision`` (K,) physical overlap at any step.
    """
    from intersection_env.game import transition
    from intersection_env.vector import VectorIntersectionEnv

    x0 = np.asarray(x0, dtype=np.float64)
    grid = policy.grid if policy.action_type == "discrete" else None
    env = VectorIntersectionEnv(
        len(x0), theta=policy.config.theta, action_type=policy.action_type, params=params, x0=x0, action_grid=grid
    )
    obs, _ = env.reset(x0=x0)
    k_steps = params.n_steps
    states = np.empty((len(x0), k_steps + 1, 4))
    actions = np.empty((len(x0), k_steps, 2))
    returns = np.zeros((len(x0), 2))
    states[:, 0] = env.state
    for k in range(k_steps):
        # the policy's own env actions (float32 accelerations or grid indices), as act(obs) gives them to an env
        before = env.state
        obs, reward, _, _, infos = env.step(policy.act_batch(obs, car=np.array([0, 1])))
        actions[:, k] = infos["applied_action"]
        returns += reward
        states[:, k + 1] = env.state if k < k_steps - 1 else transition(before, actions[:, k], params)
    return {
        "states": states,
        "actions": actions,
        "returns": returns,
        "collision": physical_collision(states, params).any(axis=1),
    }


# ------------------------------------------------------------------------ training
def _normalise_advantage(adv: torch.Tensor) -> torch.Tensor:
    """Advantages (games, steps, 2, 1) scaled to zero mean and unit std per game.

    Why per game: a near-tie x0 where the stochastic policy sometimes collides has advantages of
    ±10 (scaled reward), a clear x0 of ±0.01; normalised over the batch, the clear x0 — most of the
    test x0 — get almost no gradient and the policy never refines its effort there. Scaling each
    game's advantages by its own std weights the x0 equally; every positive per-state weight keeps
    a policy that is best at every state a stationary point, so the target does not change.
    """
    dims = tuple(range(1, adv.ndim))
    return (adv - adv.mean(dim=dims, keepdim=True)) / (adv.std(dim=dims, keepdim=True) + 1e-6)


def train(
    settings: MARLTrainConfig,
    out: str | Path,
    force: bool = False,
    resume: bool = False,
    progress: bool = True,
    params: GameParams = DEFAULT_PARAMS,
    stop_after: int | None = None,
) -> MARLPolicy:
    """Train a shared policy with ``settings`` and save it (and its learning curve) to ``out``.

    ``stop_after``: end this call after that many iterations (the checkpoint is kept, ``resume=True``
    continues the run to the same result as an uninterrupted one).

    The directory is locked for the whole call (:class:`training.io.DirectoryBusy` when another run holds
    it; ``ValueError`` when it cannot be written, before any training). Raises ``FileExistsError`` when
    ``out`` holds a run and neither ``force`` (start over) nor ``resume`` (continue its checkpoint; the
    settings must match) is given, or holds anything else and ``force`` is not given; ``ValueError``
    naming the checkpoint when it is damaged or of other settings. A directory this call created is
    removed again when it is refused before anything is written into it.
    """
    out = Path(out)
    if force and resume:
        raise ValueError("--force (start over) and --resume (continue the checkpoint) exclude each other")
    if stop_after is not None:
        check_whole("stop_after", stop_after, 1, MAX_STEPS)
    created = not out.exists()
    try:
        with write_lock(out, "marl"):
            claim_run_dir(out, force, resume)
            remove_stale_temporaries(out)  # of a run killed while it wrote a file
            return _train_locked(settings, out, resume, progress, params, stop_after)
    finally:
        if created:
            try:
                out.rmdir()  # only when empty: a refused call leaves no directory behind
            except OSError:
                pass


def _train_locked(
    settings: MARLTrainConfig,
    out: Path,
    resume: bool,
    progress: bool,
    params: GameParams,
    stop_after: int | None,
) -> MARLPolicy:
    from intersection_env.game import symmetric_tie
    from intersection_env.torchrl_adapter import TorchRLIntersectionEnv
    from intersection_env.vector import VectorIntersectionEnv
    from training.dataset.starts import initial_states

    ckpt_path = out / CHECKPOINT
    theta = paper_theta_pair(settings.theta)[1]
    config = PolicyConfig(
        theta=settings.theta,
        action_type="continuous" if settings.action_type == "continuous" else "discrete",
        hidden=settings.hidden,
        params=params.to_dict(),
        algo=settings.algo,
        training=asdict(settings),
    )
    torch.manual_seed(settings.seed)
    net, actor, _, loss = _build(settings, config)
    trained = list(loss.parameters())
    optim = torch.optim.Adam(trained, lr=settings.lr)
    gen = torch.Generator().manual_seed(settings.seed)
    history: dict[str, list] = {"steps": [], "train_social": [], "train_collision": [], "eval": []}
    start_it, seconds = 0, 0.0
    best: dict[str, Any] = {"val_social": -math.inf, "iteration": 0, "state": None}
    if resume:
        shapes = {k: v.shape for k, v in net.state_dict().items()}
        ckpt = read_checkpoint(ckpt_path, asdict(settings), settings.iterations, shapes)
        try:
            loss.load_state_dict(ckpt["loss"])
            optim.load_state_dict(ckpt["optim"])
            torch.set_rng_state(ckpt["torch_rng"])
            gen.set_state(ckpt["gen_rng"])
        except (RuntimeError, ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
            raise state_error(ckpt_path, err) from None
        history, start_it, seconds, best = ckpt["history"], ckpt["iteration"], float(ckpt["seconds"]), ckpt["best"]
    env = TorchRLIntersectionEnv(
        VectorIntersectionEnv(settings.num_envs, theta=settings.theta, action_type=settings.action_type, params=params)
    )
    scale = config.action_scale if settings.action_type == "continuous" else None
    driver = _rollout_policy(actor, theta, scale)
    policy = MARLPolicy(net, config)
    test_x0 = initial_states("test", params)
    test_x0 = test_x0[~symmetric_tie(test_x0, theta)]  # a shared deterministic policy cannot break a tie
    val_x0 = initial_states("train", params)  # 121 x0 off the test mesh (d1 - d2 is never 0 there)
    per_iter = settings.num_envs * params.n_steps
    end_it = settings.iterations if stop_after is None else min(settings.iterations, start_it + stop_after)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=settings.iterations, initial=start_it, desc=f"marl {settings.algo} {settings.theta}", unit="it"
        )
    for it in range(start_it, end_it):
        t0 = time.process_time()
        for group in optim.param_groups:
            group["lr"] = settings.lr * (1.0 - it / settings.iterations)
        net.train()
        data, stats = _collect(env, driver, settings, settings.seed * 1_000_003 + it, theta)
        with torch.no_grad():
            loss.value_estimator(
                data, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
            data["advantage"] = _normalise_advantage(data["advantage"])
        flat = data.reshape(-1)
        # samples are (game, step) pairs holding both cars; a minibatch of M car-steps is M/2 of them
        per_batch = max(1, settings.minibatch // 2)
        for _ in range(settings.epochs):
            perm = torch.randperm(flat.shape[0], generator=gen)
            for s in range(0, flat.shape[0], per_batch):
                sub = flat[perm[s : s + per_batch]]
                ld = loss(sub)
                total = ld["loss_objective"] + ld["loss_critic"] + ld.get("loss_entropy", torch.zeros(()))
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(trained, settings.max_grad_norm)
                optim.step()
        net.eval()
        seconds += time.process_time() - t0
        history["steps"].append((it + 1) * per_iter)
        history["train_social"].append(float(stats["returns"].sum(-1).mean()))
        history["train_collision"].append(float(stats["collided"].mean()))
        if (it + 1) % settings.eval_every == 0 or it + 1 == settings.iterations:
            ev = evaluate_policy(policy, test_x0, params)
            val = float(evaluate_policy(policy, val_x0, params)["returns"].sum(-1).mean())
            history["eval"].append(
                {
                    "steps": (it + 1) * per_iter,
                    "social": float(ev["returns"].sum(-1).mean()),
                    "collision": float(ev["collision"].mean()),
                    "val_social": val,
                }
            )
            if val > best["val_social"]:
                best = {"val_social": val, "iteration": it + 1, "state": copy.deepcopy(net.state_dict())}
        state = {
            "settings": asdict(settings),
            "loss": loss.state_dict(),
            "optim": optim.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "gen_rng": gen.get_state(),
            "history": history,
            "iteration": it + 1,
            "seconds": seconds,
            "best": best,
        }
        write_artefact(ckpt_path, torch_bytes(state))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(social=f"{history['train_social'][-1]:.1f}", coll=f"{history['train_collision'][-1]:.2f}")
    if bar is not None:
        bar.close()
    if settings.select and best["state"] is not None:
        net.load_state_dict(best["state"])
    chosen = best["iteration"] if settings.select and best["state"] is not None else end_it
    info = {**asdict(settings), "cpu_seconds": round(seconds, 1), "saved_iteration": chosen}
    final = MARLPolicy(net, PolicyConfig(**{**config.to_dict(), "training": info}))
    try:
        final.save(out)  # policy.pt and policy.json, each atomically
    except OSError as err:
        raise OSError(f"cannot write the policy into {out}: {err.strerror or err}") from None
    record = {"settings": asdict(settings), "cpu_seconds": seconds, "saved_iteration": chosen, **history}
    write_artefact(out / "history.json", (strict_json(record, indent=None) + "\n").encode())
    title = f"{settings.algo} {settings.theta} (seed {settings.seed})"
    write_artefact(out / "learning_curve.png", lambda fh: plot_history(history, fh, title, chosen * per_iter))
    return final


# ------------------------------------------------------------------------ command line
def settings_from_args(args: argparse.Namespace) -> MARLTrainConfig:
    """The :class:`MARLTrainConfig` of parsed ``marl`` flags (the dataclass defaults for the flags not given).

    Raises :class:`~training.errors.CLIError` naming the flag of a value out of its range.
    """
    theta = parse_thetas(args.theta, default=(MARLTrainConfig.theta,))[0]
    return config_from_args(MARLTrainConfig, args, theta=theta)


def _cmd(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)  # every flag checked before anything is touched
    out = Path(args.out) if args.out else default_run_dir(settings.algo, settings.theta)
    torch.set_num_threads(1)  # tiny networks: one thread is much faster on a shared machine
    policy = train(settings, out, force=args.force, resume=args.resume, progress=not args.quiet)  # errors: main
    seconds = policy.config.training.get("cpu_seconds", float("nan"))
    print(
        f"saved {policy!r} to {out} ({settings.iterations * settings.num_envs * 60:,} game steps, {seconds:.0f} s CPU)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``marl``: its settings' flags generated from :class:`MARLTrainConfig`, then the run-time flags."""
    p = subparsers.add_parser(
        "marl",
        help="train a shared driving policy by multi-agent PPO (IPPO / MAPPO)",
        description="Train one policy shared by both cars by multi-agent PPO on the vector env and save it, "
        "with its learning curve and a checkpoint, into a run directory.",
    )
    add_theta_argument(p, many=False, default=MARLTrainConfig.theta)
    ppo = [f.name for f in fields(MARLTrainConfig) if f.name not in _RUN_FIELDS]
    add_config_arguments(p, MARLTrainConfig, skip=ppo)
    p.add_argument("--out", default=None, metavar="DIR", help="run directory (default: runs/marl/<algo>_<theta>)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    group = p.add_argument_group("PPO", "the recipe of the shipped policies by default")
    add_config_arguments(group, MARLTrainConfig, skip=_RUN_FIELDS)
    p.set_defaults(func=_cmd)
