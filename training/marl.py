"""``python -m training marl``: multi-agent PPO on the native vector env (docs/marl.md, "the recipe").

One actor is shared by both cars (:class:`agents.marl_policy.PolicyNet`: a car's own ego-first
observation and the two θ, known to both). The critic is the difference between the algorithms:

- ``ippo``: each car's value from its own observation (TorchRL ``MultiAgentMLP``, decentralised,
  parameters shared by the cars);
- ``mappo``: each car's value from the global state (``MultiAgentMLP`` centralised: both cars'
  inputs concatenated, one head per car, since their rewards differ).

PPO through TorchRL: ``ProbabilisticActor`` (Gaussian on the acceleration, or categorical over the
grid), ``ClipPPOLoss`` and its GAE value estimator, on TensorDicts of batch size [games, 60 steps]
with the group ``"car"`` (2 agents) collected from :class:`intersection_env.vector.VectorIntersectionEnv`.
Every game is reset together at each iteration (seed derived from ``--seed`` and the iteration), so
one iteration is one whole episode per game and no rollout is cut at an episode boundary.

Rewards (why they are scaled): the collision term pays −dt·b·C ≈ −500 per step while both cars are
in their danger zones, a normal episode −0.2 … −240 in all. The critic regresses *scaled* returns,
r / :data:`REWARD_SCALE` (a constant, so the optimal policy does not change), with a Huber loss:
collision episodes then weigh as a few units, in the Huber's linear part, and do not drown the
O(0.01–1) differences between good episodes; advantages are normalised per minibatch. Observations
enter as (entry − centre)/scale with fixed constants (:data:`agents.marl_policy.OBS_CENTER`,
``OBS_SCALE``): no running statistics, so a saved policy is a pure function of the observation.

Selection: every ``eval_every`` iterations the deterministic policy plays the 121 x0 of the data set's
train mesh (never the test x0); the iterate with the best mean social value there is the one saved
(the deterministic policy's quality wanders while PPO improves the stochastic one).

Output directory: ``policy.pt`` + ``policy.json`` (the policy object, :class:`agents.marl_policy.MARLPolicy`),
``history.json`` (the learning curve's numbers), ``learning_curve.png`` and ``checkpoint.pt`` (actor,
critic, optimiser and RNG state after the last finished iteration: ``--resume`` continues from it and
ends exactly where an uninterrupted run ends). An existing run directory is never overwritten
without ``--force``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.marl_policy import MARLPolicy, PolicyConfig, PolicyNet, features
from intersection_env.params import ACTION_TYPES, DEFAULT_PARAMS, GameParams, parse_theta_pair
from intersection_env.rewards import physical_collision
from intersection_env.vector import MAX_NUM_ENVS
from training.errors import CLIError

__all__ = ["ALGOS", "REWARD_SCALE", "TrainSettings", "default_run_dir", "register", "train"]

ALGOS = ("ippo", "mappo")
REWARD_SCALE = 100.0
"""Rewards are divided by this before PPO sees them (see the module docstring)."""


@dataclass(frozen=True)
class TrainSettings:
    """Settings of one training run (recorded in ``policy.json`` and the checkpoint)."""

    theta: str = "na_na"
    algo: str = "ippo"
    steps: int = 4_000_000
    """Game steps in all (one step of one game, both cars); rounded up to whole iterations."""
    seed: int = 0
    num_envs: int = 250
    """Games collected together; an iteration is num_envs × 60 game steps."""
    action_type: str = "continuous"
    lr: float = 1e-3
    """Adam learning rate at the start; it decays linearly to 0 over the run."""
    epochs: int = 5
    minibatch: int = 3000
    """Samples (car-steps) per PPO minibatch."""
    clip_epsilon: float = 0.2
    entropy_coef: float = 1e-3
    gamma: float = 1.0
    """Undiscounted: the game's value is the plain sum of rewards over the fixed 3 s horizon (t is observed)."""
    lmbda: float = 0.95
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    init_std: float = 1.0
    """Standard deviation of the Gaussian policy at the start, in units of action_scale (1.0: 5 m/s²)."""
    final_std: float | None = None
    """None (default): the std is a learned parameter; a number: it decays log-linearly to this and is not learned."""
    reward_scale: float = REWARD_SCALE
    advantage_norm: str = "game"
    """How advantages are normalised: per game (default) or over the whole batch (:func:`_normalise_advantage`)."""
    eval_every: int = 2
    """Iterations between deterministic evaluations: train-mesh x0 (the selection), test x0 (the curve)."""
    select: bool = True
    """Save the iterate with the best mean social value on the train-mesh x0 (validation), not the last one."""
    """Iterations between deterministic evaluations on the test-split x0 (learning curve)."""

    def __post_init__(self) -> None:
        name, _ = parse_theta_pair(self.theta)
        object.__setattr__(self, "theta", name)
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; accepted: {', '.join(ALGOS)}")
        if self.action_type not in ACTION_TYPES:
            raise ValueError(f"unknown action_type {self.action_type!r}; accepted: {', '.join(ACTION_TYPES)}")
        for name_ in ("steps", "num_envs", "epochs", "minibatch", "eval_every"):
            if int(getattr(self, name_)) < 1:
                raise ValueError(f"{name_} must be >= 1 (got {getattr(self, name_)!r})")
        if int(self.num_envs) > MAX_NUM_ENVS:
            raise ValueError(f"num_envs must be <= {MAX_NUM_ENVS:,}, the vector env's limit (got {self.num_envs!r})")
        if self.advantage_norm not in ADVANTAGE_NORMS:
            raise ValueError(f"unknown advantage_norm {self.advantage_norm!r}; accepted: {', '.join(ADVANTAGE_NORMS)}")
        if not (self.reward_scale > 0 and self.lr > 0 and self.init_std > 0 and (self.final_std or 1) > 0):
            raise ValueError("reward_scale, lr, init_std and final_std must be > 0")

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


def _build(settings: TrainSettings, config: PolicyConfig) -> tuple[PolicyNet, Any, Any, Any]:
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
            out_keys=[("car", "action")],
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
            out_keys=[("car", "action")],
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
        action=("car", "action"),
        sample_log_prob=("car", "action_log_prob"),
        value=("car", "state_value"),
        done=("car", "done"),
        terminated=("car", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=settings.gamma, lmbda=settings.lmbda)
    return net, actor, critic, loss


def _set_std(net: PolicyNet, settings: TrainSettings, it: int) -> None:
    """The Gaussian's std of iteration ``it``: init_std → final_std, log-linearly over the run."""
    if net.log_std is None or settings.final_std is None:
        return
    frac = it / max(1, settings.iterations - 1)
    log_std = (1 - frac) * math.log(settings.init_std) + frac * math.log(settings.final_std)
    with torch.no_grad():
        net.log_std.fill_(log_std)


# ------------------------------------------------------------------------ rollouts
def _features(obs: np.ndarray, theta: tuple[float, float]) -> torch.Tensor:
    """Features (..., 2, 10) of both cars' observations (..., 2, 7) (row 0 car 1: own θ1, other θ2)."""
    th = np.asarray(theta, dtype=np.float32)
    return features(obs, th, th[::-1])


def _collect(
    env: Any, actor: Any, settings: TrainSettings, seed: int, theta: tuple[float, float], config_scale: float
) -> tuple[Any, dict]:
    """One episode of every game: a TensorDict [num_envs, 60] and the episodes' true returns / collisions."""
    from tensordict import TensorDict

    n, k_steps = settings.num_envs, env.params.n_steps
    obs, _ = env.reset(seed=seed)
    feats, acts, logps, rews, next_feats = [], [], [], [], []
    returns = np.zeros((n, 2))
    collided = np.zeros(n, dtype=bool)
    for k in range(k_steps):
        f = _features(obs, theta)
        with torch.no_grad():
            td = actor(TensorDict({("car", "features"): f}, batch_size=[n]))
        action = td["car", "action"]
        a_np = action.numpy()
        env_action = (a_np[..., 0] * config_scale).astype(np.float64) if settings.action_type == "continuous" else a_np
        obs_next, reward, _, _, infos = env.step(env_action)
        seen = infos["final_observation"] if k == k_steps - 1 else obs_next
        collided |= physical_collision(seen[:, 0, :4].astype(np.float64), env.params)
        returns += reward
        feats.append(f)
        acts.append(action)
        logps.append(td["car", "action_log_prob"])
        rews.append(torch.as_tensor(reward / settings.reward_scale, dtype=torch.float32))
        next_feats.append(_features(seen, theta))
        obs = obs_next
    done = torch.zeros(n, k_steps, 2, 1, dtype=torch.bool)
    done[:, -1] = True
    data = TensorDict(
        {
            ("car", "features"): torch.stack(feats, 1),
            ("car", "action"): torch.stack(acts, 1),
            ("car", "action_log_prob"): torch.stack(logps, 1),
            ("next", "car", "features"): torch.stack(next_feats, 1),
            ("next", "car", "reward"): torch.stack(rews, 1)[..., None],
            ("next", "car", "done"): done,
            ("next", "car", "terminated"): done.clone(),
        },
        batch_size=[n, k_steps],
    )
    return data, {"returns": returns, "collided": collided}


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
ADVANTAGE_NORMS = ("game", "batch")


def _normalise_advantage(adv: torch.Tensor, how: str) -> torch.Tensor:
    """Advantages (games, steps, 2, 1) scaled to zero mean and unit std per game ("game") or over the batch.

    Per game (why): a near-tie x0 where the stochastic policy sometimes collides has advantages of
    ±10 (scaled reward), a clear x0 of ±0.01; normalised over the batch, the clear x0 — most of the
    test x0 — get almost no gradient and the policy never refines its effort there. Scaling each
    game's advantages by its own std weights the x0 equally; every positive per-state weight keeps
    a policy that is best at every state a stationary point, so the target does not change.
    """
    if how == "batch":
        return (adv - adv.mean()) / (adv.std() + 1e-8)
    dims = tuple(range(1, adv.ndim))
    return (adv - adv.mean(dim=dims, keepdim=True)) / (adv.std(dim=dims, keepdim=True) + 1e-6)


def train(
    settings: TrainSettings,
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

    Raises ``FileExistsError`` when ``out`` holds a run and neither ``force`` (start over) nor
    ``resume`` (continue its checkpoint; the settings must match) is given.
    """
    from intersection_env.game import symmetric_tie
    from intersection_env.vector import VectorIntersectionEnv
    from training.dataset import initial_states

    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    if out.exists() and any(out.iterdir()) and not (force or resume):
        raise FileExistsError(f"{out} already holds a run; pass --force to overwrite it or --resume to continue it")
    if resume and not ckpt_path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
    out.mkdir(parents=True, exist_ok=True)
    theta = parse_theta_pair(settings.theta)[1]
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
    fixed = {net.log_std.data_ptr()} if net.log_std is not None and settings.final_std is not None else set()
    trained = [p for p in loss.parameters() if p.data_ptr() not in fixed]  # the std is scheduled, not learned
    optim = torch.optim.Adam(trained, lr=settings.lr)
    gen = torch.Generator().manual_seed(settings.seed)
    history: dict[str, list] = {"steps": [], "train_social": [], "train_collision": [], "eval": []}
    start_it, seconds = 0, 0.0
    best: dict[str, Any] = {"val_social": -math.inf, "iteration": 0, "state": None}
    if resume:
        ckpt = torch.load(ckpt_path, weights_only=False)
        if ckpt["settings"] != asdict(settings):
            raise ValueError(f"--resume: {ckpt_path} was made with other settings ({ckpt['settings']})")
        loss.load_state_dict(ckpt["loss"])
        optim.load_state_dict(ckpt["optim"])
        torch.set_rng_state(ckpt["torch_rng"])
        gen.set_state(ckpt["gen_rng"])
        history, start_it, seconds = ckpt["history"], ckpt["iteration"], ckpt["seconds"]
        best = ckpt["best"]
    env = VectorIntersectionEnv(
        settings.num_envs, theta=settings.theta, action_type=settings.action_type, params=params
    )
    policy = MARLPolicy(net, config)
    test_x0 = initial_states("test", params)
    test_x0 = test_x0[~symmetric_tie(test_x0, theta)]  # a shared deterministic policy cannot break a tie
    val_x0 = initial_states("train", params)  # 121 x0 off the test mesh (d1 - d2 is never 0 there)
    per_iter = settings.num_envs * params.n_steps
    end_it = settings.iterations if stop_after is None else min(settings.iterations, start_it + stop_after)
    iterations = range(start_it, end_it)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=settings.iterations, initial=start_it, desc=f"marl {settings.algo} {settings.theta}", unit="it"
        )
    for it in iterations:
        t0 = time.process_time()
        for group in optim.param_groups:
            group["lr"] = settings.lr * (1.0 - it / settings.iterations)
        _set_std(net, settings, it)
        net.train()
        data, stats = _collect(env, actor, settings, settings.seed * 1_000_003 + it, theta, config.action_scale)
        with torch.no_grad():
            loss.value_estimator(
                data, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
            data["advantage"] = _normalise_advantage(data["advantage"], settings.advantage_norm)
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
        torch.save(
            {
                "settings": asdict(settings),
                "loss": loss.state_dict(),
                "optim": optim.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "gen_rng": gen.get_state(),
                "history": history,
                "iteration": it + 1,
                "seconds": seconds,
                "best": best,
            },
            ckpt_path,
        )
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
    final.save(out)
    (out / "history.json").write_text(
        json.dumps({"settings": asdict(settings), "cpu_seconds": seconds, "saved_iteration": chosen, **history}) + "\n"
    )
    title = f"{settings.algo} {settings.theta} (seed {settings.seed})"
    plot_history(history, out / "learning_curve.png", title, chosen * per_iter)
    return final


def plot_history(history: dict, path: str | Path, title: str, selected: int | None = None) -> None:
    """Learning curve: social value and collision rate of the training episodes and of the deterministic
    evaluations (test x0 without ties; train-mesh x0, the selection); ``selected``: game steps of the saved iterate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.asarray(history["steps"]) / 1e6
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(8, 3), dpi=80)
    ax1.plot(steps, history["train_social"], label="training episodes", lw=1)
    ax2.plot(steps, 100 * np.asarray(history["train_collision"]), label="training episodes", lw=1)
    if history["eval"]:
        es = np.asarray([e["steps"] for e in history["eval"]]) / 1e6
        ax1.plot(es, [e["social"] for e in history["eval"]], "o-", ms=3, label="test x0 without ties (deterministic)")
        ax2.plot(es, [100 * e["collision"] for e in history["eval"]], "o-", ms=3, label="test x0 without ties")
        ax1.plot(
            es, [e.get("val_social", np.nan) for e in history["eval"]], "-", lw=1, label="train-mesh x0 (selection)"
        )
    if selected:
        for ax in (ax1, ax2):
            ax.axvline(selected / 1e6, color="grey", ls=":", lw=1)
    ax1.set_yscale("symlog", linthresh=10)
    ax1.set(xlabel="game steps [M]", ylabel="mean social value v1 + v2", title=title)
    ax2.set(xlabel="game steps [M]", ylabel="collisions [%]", ylim=(-2, 102))
    ax1.legend(fontsize=7)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------ command line
def _cmd(args: argparse.Namespace) -> int:
    try:
        settings = TrainSettings(
            theta=args.theta,
            algo=args.algo,
            steps=args.steps,
            seed=args.seed,
            num_envs=args.num_envs,
            action_type=args.action_type,
        )
    except ValueError as err:
        raise CLIError(str(err)) from None
    out = Path(args.out) if args.out else default_run_dir(settings.algo, settings.theta)
    torch.set_num_threads(1)  # tiny networks: one thread is much faster on a shared machine
    try:
        policy = train(settings, out, force=args.force, resume=args.resume, progress=not args.quiet)
    except FileExistsError as err:
        raise CLIError(str(err)) from None
    seconds = policy.config.training.get("cpu_seconds", float("nan"))
    print(
        f"saved {policy!r} to {out} ({settings.iterations * settings.num_envs * 60:,} game steps, {seconds:.0f} s CPU)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``marl``."""
    p = subparsers.add_parser("marl", help="train a shared driving policy by multi-agent PPO (IPPO / MAPPO)")
    p.add_argument("--theta", default="na_na", help="θ pair: a name (a_na), two names (a,na) or two numbers (1,5)")
    p.add_argument(
        "--algo", default="ippo", choices=ALGOS, help="ippo (own-observation critic) or mappo (global-state critic)"
    )
    p.add_argument("--steps", type=int, default=TrainSettings.steps, help="game steps in all (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env, the networks and the sampling")
    p.add_argument("--num-envs", type=int, default=TrainSettings.num_envs, help="games collected together")
    p.add_argument("--action-type", default="continuous", choices=ACTION_TYPES, help="Gaussian acceleration or grid")
    p.add_argument("--out", default=None, help="run directory (default runs/marl/<algo>_<theta>)")
    p.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd)
