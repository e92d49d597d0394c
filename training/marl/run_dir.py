"""The run directory of ``python -m training marl``: whether a directory may take a run, its checkpoint, its files.

- :func:`claim_run_dir`: a new or empty directory takes a run; one that holds a run only with ``--force``
  (start over) or ``--resume`` (continue its checkpoint); one that holds anything else only with ``--force``.
- :func:`write_artefact`: every file of a run is replaced atomically (:func:`training.io.atomic_write`), so a
  kill or a full disk leaves the previous file whole; a failure is one ``OSError`` naming the file.
- :func:`read_checkpoint`: ``checkpoint.pt`` read with ``torch.load(weights_only=True)`` (it holds tensors and
  plain data only: a file that holds other objects is refused unread) and checked entry by entry; every
  defect is one ``ValueError`` naming the file and the problem.
- :func:`plot_history`: the learning curve ``learning_curve.png``.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch

from agents.marl_policy import load_untrusted, read_config
from training.io import atomic_write, claim_output_dir

__all__ = [
    "ARTEFACTS",
    "CHECKPOINT",
    "claim_run_dir",
    "holds_run",
    "plot_history",
    "read_checkpoint",
    "remove_stale_temporaries",
    "torch_bytes",
    "write_artefact",
]

CHECKPOINT = "checkpoint.pt"
ARTEFACTS = ("policy.pt", "policy.json", "history.json", "learning_curve.png", CHECKPOINT)
"""The files a run writes into its directory."""
CHECKPOINT_KEYS = ("settings", "loss", "optim", "torch_rng", "gen_rng", "history", "iteration", "seconds", "best")
HISTORY_KEYS = ("steps", "train_social", "train_collision", "eval")
PRUNED_SETTINGS = {"final_std": None, "advantage_norm": "game"}
"""Settings that were switches once and are fixed now: a checkpoint that records these values still resumes."""


def holds_run(out: Path) -> bool:
    """Whether ``out`` holds a run of the trainer (its checkpoint, or a saved MARL policy)."""
    if (out / CHECKPOINT).is_file():
        return True
    read_config(out / "policy.json")  # raises when there is none or it is not a MARL policy's
    return True


def claim_run_dir(out: Path, force: bool, resume: bool) -> None:
    """Refuse ``out`` unless it is new or empty, or it holds a run and ``force`` or ``resume`` says what to do."""
    holds = claim_output_dir(out, "a MARL run", holds_run, force=force, flag="--out")
    if resume and not (out / CHECKPOINT).is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {out / CHECKPOINT}")
    if holds and not (force or resume):
        raise FileExistsError(f"{out} already holds a run; pass --force to overwrite it or --resume to continue it")


def remove_stale_temporaries(out: Path) -> None:
    """Delete the temporary files a killed run left while it was writing (call it holding the lock)."""
    for name in ARTEFACTS:
        for stale in out.glob(f".{name}.*.tmp"):
            stale.unlink()


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` into memory: the file write is then plain bytes, whose failure is a plain ``OSError``
    (``torch.save`` onto a file turns a failed write into a ``RuntimeError`` of its zip writer)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def write_artefact(path: Path, write: bytes | Callable[[BinaryIO], Any]) -> None:
    """:func:`training.io.atomic_write`, a failure (disk full, file size limit) one ``OSError`` naming ``path``."""
    try:
        atomic_write(path, write)
    except OSError as err:
        raise OSError(f"cannot write {path}: {err.strerror or err}; the previous file, if any, is unchanged") from None


def read_checkpoint(
    path: Path, settings: dict[str, Any], iterations: int, actor_shapes: dict[str, torch.Size]
) -> dict[str, Any]:
    """The checkpoint at ``path`` of a run with ``settings`` (``asdict``) and ``iterations``, checked.

    ``actor_shapes``: the actor's parameter shapes (the best iterate's state must have them). The modules'
    and optimiser's states are checked when they are loaded (:func:`state_error`).
    """

    def damaged(what: str) -> ValueError:
        return ValueError(f"--resume: {path} is damaged ({what}); pass --force instead of --resume to start over")

    ckpt = load_untrusted(path)
    if not isinstance(ckpt, dict) or not set(CHECKPOINT_KEYS) <= set(ckpt) or not isinstance(ckpt["settings"], dict):
        raise damaged(f"not a checkpoint of this trainer: it needs the entries {', '.join(CHECKPOINT_KEYS)}")
    saved = {k: v for k, v in ckpt["settings"].items() if not (k in PRUNED_SETTINGS and v == PRUNED_SETTINGS[k])}
    if saved != settings:
        diff = {k: (saved.get(k, "missing"), settings.get(k, "missing")) for k in sorted(set(saved) | set(settings))}
        diff = {k: v for k, v in diff.items() if v[0] != v[1]}
        raise ValueError(
            f"--resume: {path} was made with other settings ({{name: (checkpoint's, this run's)}}: {diff})"
        )
    history, it, seconds, best = ckpt["history"], ckpt["iteration"], ckpt["seconds"], ckpt["best"]
    if not isinstance(history, dict) or not all(isinstance(history.get(k), list) for k in HISTORY_KEYS):
        raise damaged(f"its history must hold the lists {', '.join(HISTORY_KEYS)}")
    whole = isinstance(it, int) and not isinstance(it, bool)
    if not (whole and 0 <= it <= iterations and len(history["steps"]) == it):
        raise damaged(f"iteration {it!r} is not a finished iteration of the run's {iterations}")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
        raise damaged(f"seconds must be a number; got {seconds!r}")
    state = best.get("state", 0) if isinstance(best, dict) else 0
    shapes_ok = isinstance(state, dict) and {k: getattr(v, "shape", None) for k, v in state.items()} == actor_shapes
    if not (isinstance(best, dict) and isinstance(best.get("val_social"), float) and (state is None or shapes_ok)):
        raise damaged("its best iterate must hold val_social, iteration and an actor state of this architecture")
    for key in ("torch_rng", "gen_rng"):
        if not (isinstance(ckpt[key], torch.Tensor) and ckpt[key].dtype == torch.uint8 and ckpt[key].ndim == 1):
            raise damaged(f"{key} must be a generator state (a 1-d uint8 tensor)")
    return ckpt


def state_error(path: Path, err: BaseException) -> ValueError:
    """The one-line error for a checkpoint whose saved module / optimiser / generator state does not load."""
    first = (str(err).strip().splitlines() or [type(err).__name__])[0][:160]
    return ValueError(
        f"--resume: {path} is damaged (its saved state does not fit this run: {first}); "
        "pass --force instead of --resume to start over"
    )


def plot_history(history: dict, path: str | Path | BinaryIO, title: str, selected: int | None = None) -> None:
    """Learning curve (a PNG written to ``path``, a file name or a binary file object): social value and collision
    rate of the training episodes and of the deterministic evaluations (test x0 without ties; train-mesh x0, the
    selection); ``selected``: game steps of the saved iterate."""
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
    fig.savefig(path, format="png")
    plt.close(fig)
