"""Per-step decision time of one policy object under each decision rule, and of the batched engine.

Usage::

    python benchmarks/policy_step.py [--rule both|value|costate] [--values auto|shipped|analytic|untrained]
                                     [--episodes 20] [--sweep] [--hypotheses paper|lattice|θ,θ,…]

Targets: a ``"costate"`` decision (the co-state networks' clip(λ̂[v]/2) and the truncated-Gaussian likelihood)
≤ 0.3 ms median, a ``"value"`` decision (Q of every grid action under every θ pair) ≤ 1 ms; with
``--hypotheses lattice`` (10 types per car: θ ∈ {1, …, 5} × {n, ln}, the θ-conditioned co-state network over the
25 θ pairs, a 10×10 belief) a decision ≤ 1 ms (``"value"``: the θ-conditioned value network).

``--values auto`` (default) uses the shipped value networks when they are in ``agents/models``
and the closed-form test double of ``tests/analytic_values.py`` otherwise; ``untrained``
builds networks of the shipped architecture with seeded random weights (same cost as the
trained ones, to time the agents before the models exist; ``--arch`` picks the preset). The decision time
is measured around :meth:`GamePolicy.act` alone (belief update + estimate + Q + argmax), in
the plain PettingZoo loop of the real environment. ``--sweep`` also times the batched engine
on the default interaction space of the evaluation (docs/evaluation.md: 36 x0 × 2 priors × 2 θ* × 5 empathy pairs = 720
episodes of 60 steps).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.hypotheses import PAPER_HYPOTHESES, hypothesis_set  # noqa: E402
from agents.policies import EmpatheticPolicy, NonEmpatheticPolicy  # noqa: E402
from intersection_env.params import AGENTS, THETA_PAIRS  # noqa: E402


def value_set(kind: str, arch: str = "branched", hypotheses=None):
    """(value set, label) for ``kind`` in auto | shipped | analytic | untrained; for a hypothesis set beyond the
    paper's, the shipped θ-conditioned value network over its pairs."""
    if hypotheses is not None and hypotheses.theta_pairs != THETA_PAIRS:
        from agents.value_net import load_conditioned_value_model

        pairs = hypotheses.theta_pairs
        return load_conditioned_value_model(theta_pairs=pairs), f"conditioned network, {len(pairs)} pairs"
    if kind == "untrained":
        import torch

        from agents.value_net import ARCH_PRESETS, ValueModel, ValueModelSet, ValueNetwork
        from intersection_env.params import theta_pair

        g = torch.Generator().manual_seed(0)
        nets = [ValueNetwork(theta_pair(p), arch=ARCH_PRESETS[arch], generator=g) for p in THETA_PAIRS]
        models = [ValueModel(p, n) for p, n in zip(THETA_PAIRS, nets, strict=True)]
        return ValueModelSet(models), f"untrained '{arch}' networks"
    if kind in ("auto", "shipped"):
        try:
            from agents.value_net import load_value_models

            return load_value_models(), "shipped value networks"
        except (ImportError, FileNotFoundError, ValueError) as err:
            if kind == "shipped":
                raise SystemExit(f"shipped value models unavailable: {err}") from err
    sys.path.insert(0, str(ROOT / "tests"))
    from analytic_values import AnalyticValueSet

    return AnalyticValueSet(), "analytic test double (tests/analytic_values.py)"


def costate_set(kind: str, hypotheses=None):
    """(co-state set, label): the shipped co-state networks, or seeded untrained ones of the same size; for a
    hypothesis set beyond the paper's, the shipped θ-conditioned network over its pairs."""
    if hypotheses is not None and hypotheses.theta_pairs != THETA_PAIRS:
        from agents.costate_net import load_conditioned_costate_model

        pairs = hypotheses.theta_pairs
        return load_conditioned_costate_model(theta_pairs=pairs), f"conditioned network, {len(pairs)} pairs"
    if kind != "untrained":
        try:
            from agents.costate_net import load_costate_models

            return load_costate_models(), "shipped co-state networks"
        except (ImportError, FileNotFoundError, ValueError) as err:
            if kind == "shipped":
                raise SystemExit(f"shipped co-state networks unavailable: {err}") from err
    import torch

    from agents.costate_net import CostateModelSet, CostateNetwork
    from intersection_env.params import theta_pair

    g = torch.Generator().manual_seed(0)
    return CostateModelSet([(p, CostateNetwork(theta_pair(p), generator=g)) for p in THETA_PAIRS]), "untrained"


def time_policy(vs, episodes: int, rule: str = "value", hypotheses=None) -> tuple[list[float], float]:
    """(wall seconds of each act() call, CPU seconds per call) over ``episodes`` env episodes, E and NE car.

    CPU time (``time.process_time``) is reported beside wall time because these machines are shared: it
    is what the decision costs, whatever else runs.
    """
    from intersection_env.environment import parallel_env

    env = parallel_env()
    nets = {"value_set": vs} if rule == "value" else {"costate_set": vs}
    nets["hypotheses"] = hypotheses
    policies = {
        AGENTS[0]: EmpatheticPolicy(AGENTS[0], "a", prior="na", decision_rule=rule, **nets),
        AGENTS[1]: NonEmpatheticPolicy(AGENTS[1], "a", prior="na", decision_rule=rule, **nets),
    }
    times = []
    cpu = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep, options={"theta": (1.0, 1.0)})
        while env.agents:
            actions = {}
            for a in env.agents:
                c0, t0 = time.process_time(), time.perf_counter()
                actions[a] = policies[a].act(obs[a])
                times.append(time.perf_counter() - t0)
                cpu += time.process_time() - c0
            obs, *_ = env.step(actions)
    return times, cpu / len(times)


def time_sweep(vs, rule: str = "value") -> tuple[int, float]:
    """(episodes, seconds) of the default interaction space in the batched engine."""
    from agents.rollout import Scenario, run_scenarios

    scenarios = [
        Scenario((float(d1), 18.0, float(d2), 18.0), prior, (th, th), empathy=emp)
        for d1 in range(15, 21)
        for d2 in range(15, 21)
        for prior in ("na", "a")
        for th in ("a", "na")
        for emp in (("e", "e"), ("ne", "ne"), ("e", "ne"), ("ne", "e"), ("complete", "complete"))
    ]
    t0 = time.perf_counter()
    nets = {"value_set": vs} if rule == "value" else {"costate_set": vs}
    run_scenarios(scenarios, decision_rule=rule, **nets)
    return len(scenarios), time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rule", choices=("both", "value", "costate"), default="both")
    parser.add_argument("--values", choices=("auto", "shipped", "analytic", "untrained"), default="auto")
    parser.add_argument("--arch", default="branched", help="architecture preset for --values untrained")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--sweep", action="store_true", help="also time the batched engine on 720 episodes")
    parser.add_argument("--hypotheses", default="paper", help="the belief's type set: paper, lattice or θ,θ,…[/λ,…]")
    args = parser.parse_args()
    hyp = hypothesis_set(args.hypotheses)
    rules = ("costate", "value") if args.rule == "both" else (args.rule,)
    if hyp != PAPER_HYPOTHESES and args.sweep:
        parser.error("--hypotheses beyond the paper's set times act() only (no --sweep)")
    print(f"hypotheses: {hyp.n_beta} per car ({', '.join(hyp.beta_names)})")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'rule':<8} {'measure':<38} {'value':>10}")
    for rule in rules:
        nets, label = value_set(args.values, args.arch, hyp) if rule == "value" else costate_set(args.values, hyp)
        time_policy(nets, 1, rule, hyp)  # warm-up (imports, allocations)
        wall, cpu = time_policy(nets, args.episodes, rule, hyp)
        times = np.array(wall) * 1e3
        rows = [
            ("networks", label),
            ("act() calls", f"{times.size:d}"),
            ("decision time, median [ms]", f"{statistics.median(times):.3f}"),
            ("decision time, mean [ms]", f"{times.mean():.3f}"),
            ("decision time, 99th percentile [ms]", f"{np.percentile(times, 99):.3f}"),
            ("decision CPU time, mean [ms]", f"{cpu * 1e3:.3f}"),
            ("target, median [ms]", f"{0.3 if rule == 'costate' and hyp == PAPER_HYPOTHESES else 1.0:.3f}"),
        ]
        if args.sweep:
            c0 = time.process_time()
            n, sec = time_sweep(nets, rule)
            rows += [
                ("engine: episodes x 60 steps", f"{n:d}"),
                ("engine: wall time [s]", f"{sec:.2f}"),
                ("engine: CPU time, all threads [s]", f"{time.process_time() - c0:.2f}"),
            ]
        for name, value in rows:
            print(f"{rule:<8} {name:<38} {value:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
