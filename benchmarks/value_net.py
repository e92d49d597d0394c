"""Per-call latency of the value networks (all four θ pairs in one batched call).

    python benchmarks/value_net.py [--shipped]

Prints, for several points-per-θ-pair N, the wall and CPU time of one ``ValueModelSet.values`` call (numpy
float64, the path the agents use at every batch size) and of the float32 torch forward for reference, and of one
single-model co-state call, for the shipped networks (``--shipped``) or untrained ones of the shipped
architectures. CPU time is reported beside wall time because the machines this runs on are shared.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from agents.value_net import (
    ARCH_PRESETS,
    TorchOps,
    ValueModel,
    ValueModelSet,
    ValueNetwork,
    load_value_models,
    stacked_forward,
)
from intersection_env.params import THETA_PAIRS, theta_pair


def _time(fn, reps: int) -> tuple[float, float]:
    fn()  # warm-up
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - w0) / reps, (time.process_time() - c0) / reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shipped", action="store_true", help="time the shipped models instead of untrained ones")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.shipped:
        models = load_value_models()
        label = "shipped"
    else:
        g = torch.Generator().manual_seed(0)
        arch = {p: ARCH_PRESETS["branched_mirror" if p in ("a_a", "na_na") else "branched"] for p in THETA_PAIRS}
        nets = [ValueNetwork(theta_pair(p), arch=arch[p], generator=g) for p in THETA_PAIRS]
        models = ValueModelSet([ValueModel(p, n) for p, n in zip(THETA_PAIRS, nets, strict=True)])
        label = "untrained"
    print(f"{label} networks, arch {models.arch}; values() is numpy float64; torch threads {args.threads}")
    print(
        f"{'N per pair':>10s} {'values wall':>11s} {'values cpu':>10s} {'torch wall':>11s} {'torch cpu':>10s} [us/call]"
    )
    # float32 torch copies of the stacked weights (one stack per kind, as values() runs them), for the torch forward
    stacks = [
        (
            idx,
            arch,
            [torch.from_numpy(a).float() for a in w],
            [torch.from_numpy(a).float() for a in b],
            {k: torch.from_numpy(v).float() for k, v in buf.items()},
        )
        for idx, arch, w, b, buf in models.stacks
    ]
    rng = np.random.default_rng(0)
    for n in (1, 10, 40, 200, 1000, 10000):
        x = rng.uniform([15.0, 10.0, 15.0, 10.0], [80.0, 25.0, 80.0, 25.0], size=(len(models), n, 4))
        t = rng.uniform(0.0, 3.0, size=(len(models), n))
        reps = max(3, min(2000, 20000 // n))

        def numpy_call(x=x, t=t) -> None:
            models.values(x, t)

        def torch_call(x=x, t=t) -> None:
            with torch.inference_mode():
                for idx, arch, w32, b32, buf32 in stacks:
                    xs, ts = torch.from_numpy(x[idx]).float(), torch.from_numpy(t[idx]).float()
                    stacked_forward(w32, b32, buf32, xs, ts, arch, TorchOps, models.params)

        nw, nc = _time(numpy_call, reps)
        tw, tc = _time(torch_call, reps)
        print(f"{n:10d} {1e6 * nw:11.0f} {1e6 * nc:10.0f} {1e6 * tw:11.0f} {1e6 * tc:10.0f}")
    single = models[THETA_PAIRS[0]]
    x = rng.uniform([15.0, 10.0, 15.0, 10.0], [80.0, 25.0, 80.0, 25.0], size=(10, 4))
    t = rng.uniform(0.0, 3.0, size=10)
    cw, cc = _time(lambda: single.costate(x, t), 200)
    print(f"single-model co-state, N = 10: {1e6 * cw:.0f} us wall, {1e6 * cc:.0f} us cpu")


if __name__ == "__main__":
    main()
