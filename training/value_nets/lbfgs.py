"""Full-batch L-BFGS after Adam, for any loss: the polish of the value and the co-state networks' fits."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import Any

import torch
from tqdm.auto import tqdm

__all__ = ["LBFGS_OVERFLOW_LOSS", "LBFGS_RESTARTS", "finite_grads", "polish_lbfgs"]

LBFGS_RESTARTS = 3
"""How often L-BFGS restarts from the best state, with its step halved, after a chunk ends non-finite."""
LBFGS_OVERFLOW_LOSS = 1e30
"""What the L-BFGS closure reports for a trial point whose loss is not finite."""


def finite_grads(net: torch.nn.Module) -> bool:
    """Whether every gradient ``net`` holds is finite."""
    return all(bool(torch.isfinite(p.grad).all()) for p in net.parameters() if p.grad is not None)


def polish_lbfgs(
    net: torch.nn.Module,
    loss_fn: Callable[[], torch.Tensor],
    val_fn: Callable[[], float] | None,
    iterations: int,
    chunk: int,
    best: tuple[float, dict | None, int],
    deadline: float,
    history: list[dict[str, Any]],
    desc: str = "L-BFGS",
    progress: bool = False,
) -> tuple[tuple[float, dict | None, int], int, str | None]:
    """Full-batch L-BFGS on ``loss_fn()`` (the training loss of all points, a scalar tensor) after Adam, in chunks of
    ``chunk`` iterations with a validation check ``val_fn()`` (lower is better; None: the training loss) after each.

    A trial point whose loss or gradient is not finite is reported to the line search as
    :data:`LBFGS_OVERFLOW_LOSS` without slope, so the search shrinks the step. A chunk that still ends with
    a non-finite loss or non-finite weights is undone: the net goes back to the best state so far and L-BFGS
    starts afresh with half the step, at most :data:`LBFGS_RESTARTS` times. ``best`` = (validation measure, state,
    step) so far; entries are appended to ``history``. Returns ``(best, iterations done, reason)``, ``reason`` None
    when the iterations ran out as configured (``deadline``: a ``time.perf_counter()`` [s]).
    """

    def new_optimiser(lr: float) -> torch.optim.LBFGS:
        return torch.optim.LBFGS(
            net.parameters(), lr=lr, max_iter=chunk, history_size=50, line_search_fn="strong_wolfe"
        )

    def closure():
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        if torch.isfinite(loss):
            loss.backward()
            if finite_grads(net):
                return loss
        # a trial point of the line search whose loss or gradient is not finite: a huge loss with no slope makes
        # the strong-Wolfe search shrink the step (its sufficient-decrease test fails) instead of taking NaN
        opt.zero_grad(set_to_none=True)
        return loss.new_tensor(LBFGS_OVERFLOW_LOSS)

    lr, restarts, reason = 1.0, 0, None
    opt = new_optimiser(lr)
    done = 0
    bar = tqdm(total=iterations, desc=desc, disable=not progress, file=sys.stderr)
    while done < iterations:
        if time.perf_counter() >= deadline:
            reason = f"time budget after {done} L-BFGS iterations"
            break
        loss = float(opt.step(closure).detach())
        done += chunk
        bar.update(chunk)
        weights_ok = all(bool(torch.isfinite(p).all()) for p in net.parameters())
        if not (math.isfinite(loss) and weights_ok):
            if best[1] is not None:
                net.load_state_dict(best[1])
            if restarts == LBFGS_RESTARTS:
                what = "weights" if math.isfinite(loss) else "loss"
                reason = f"L-BFGS non-finite {what} after {done} iterations ({restarts} restarts)"
                break
            restarts += 1
            lr *= 0.5
            opt = new_optimiser(lr)
            history.append({"step": -done, "loss": None, "val_loss": None, "lbfgs_restart_lr": lr})
            continue
        vloss = val_fn() if val_fn is not None else loss
        history.append({"step": -done, "loss": loss, "val_loss": vloss})
        bar.set_postfix(loss=f"{loss:.2e}", val=f"{vloss:.2e}", best=f"{best[0]:.2e}")
        if vloss < best[0]:
            best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()}, -done)
    bar.close()
    return best, done, reason
