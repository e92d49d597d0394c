"""Training pipeline on a tiny closed-form data set (CI never trains on the real data)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.value_net import MODEL_DIR, load_value_model
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS
from training.__main__ import main
from training.dataset.format import case_id, load_split, new_manifest, write_case, write_manifest
from training.value_nets.accuracy import accuracy, value_report
from training.value_nets.closed_loop import closed_loop_report
from training.value_nets.config import DEFAULT_OUT, RECIPES, TrainConfig
from training.value_nets.fit import train_value_model
from training.value_nets.points import mirror, split_cases

REPO_DATA = Path(__file__).resolve().parents[1] / "data" / "nash"


def closed_form(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth stand-in for the equilibrium values and its exact gradient: V (M, 2), ∇ₓV (M, 2, 4)."""
    d1, v1, d2, v2 = x.T
    a1, a2 = np.tanh((d1 - 30.0) / 4.0), np.tanh((d2 - 28.0) / 5.0)
    value = np.column_stack(
        [
            -50.0 - 40.0 * a1 - 2.0 * (v1 - 18.0) ** 2 + 10.0 * t,
            -80.0 - 30.0 * a2 - (v2 - 16.0) ** 2 + 5.0 * t + 0.5 * (d1 - 30.0),
        ]
    )
    grad = np.zeros((len(t), 2, 4))
    grad[:, 0, 0] = -10.0 * (1.0 - a1**2)
    grad[:, 0, 1] = -4.0 * (v1 - 18.0)
    grad[:, 1, 0] = 0.5
    grad[:, 1, 2] = -6.0 * (1.0 - a2**2)
    grad[:, 1, 3] = -2.0 * (v2 - 16.0)
    return value, grad


def write_tiny_dataset(directory: Path, theta: str = "a_a") -> None:
    """Straight-line trajectories (constant speeds) from a grid of x0, labelled with :func:`closed_form`."""
    manifest = new_manifest(DEFAULT_PARAMS, {"kind": "closed-form test data"}, "test")
    # t ≤ 0.5 s keeps every car short of the zone exit (d ≤ 30 m < 38.75 m), where the networks' learnt part is
    # switched off by construction (there V̂ is the free value)
    t = np.linspace(0.0, 0.5, 21)
    speeds = [(v1, v2) for v1 in (16.0, 18.0, 20.0) for v2 in (16.0, 18.0, 20.0)]
    x0s = {
        "train": [(d1, v1, d2, v2) for d1 in (15.0, 20.0) for d2 in (15.0, 20.0) for v1, v2 in speeds],
        "test": [(17.5, 18.0, 17.5, 18.0), (16.0, 17.0, 19.0, 19.0)],  # inside the training hull
    }
    for split, starts in x0s.items():
        for k, x0 in enumerate(starts):
            d1, v1, d2, v2 = x0
            x = np.column_stack([d1 + v1 * t, np.full_like(t, v1), d2 + v2 * t, np.full_like(t, v2)])
            value, grad = closed_form(x, t)
            cid = case_id(theta, split, k)
            rel = write_case(directory, cid, t, x, grad, value)
            manifest["cases"][cid] = {
                "theta": theta,
                "split": split,
                "certified": True,
                "file": rel,
                "x0": list(x0),
                "first": 1,
            }
    write_manifest(directory, manifest)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("nash")
    write_tiny_dataset(directory)
    return directory


PLAIN = {
    "arch": "branched",  # the closed form is not symmetric under swapping the cars: no branched_mirror
    "splits": ("train",),
    "costate_weight": 1.0,
    "own_costate_weight": 1.0,
    "value_gradient": False,
    "threads": 1,
    "case_balance": 0.0,
    "split_weights": {},
    "time_stride": 1,
    "swap_twin": False,
}
"""Every recipe field set: the paper's plain loss on the t = 0 grid's points (what the tiny data sets have)."""


def _config(data: Path, **kw) -> TrainConfig:
    base = {
        **PLAIN,
        "theta": "a_a",
        "data": str(data),
        "hidden": 16,
        "epochs": 100,
        "lbfgs_steps": 100,
        "batch_size": 0,
        "mirror": False,  # the closed form is not symmetric under swapping the cars
        "val_every": 25,
        "max_minutes": 1.0,
    }
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def trained(tiny_data):
    return train_value_model(_config(tiny_data), progress=False)


def test_training_fits_closed_form(tiny_data, trained) -> None:
    test = load_split(tiny_data, "a_a", "test")
    acc = accuracy(trained.model, test.x, test.t, test.value, test.costate)
    # independent evaluation of the same metrics from the closed form
    v_hat = trained.model(test.x, test.t)
    v_true, g_true = closed_form(test.x.astype(np.float64), test.t.astype(np.float64))
    assert acc["value_rel_mae"] == pytest.approx(np.abs(v_hat - v_true).mean() / np.abs(v_true).mean(), rel=1e-3)
    assert acc["value_rel_mae"] < 0.03  # unseen trajectories, 36 training cases
    assert acc["costate_rel_err"] < 0.2
    assert trained.metrics["train"]["value_rel_mae"] < 0.02  # the optimiser really fits
    lam = trained.model.costate(test.x, test.t)
    err = np.linalg.norm(lam - g_true, axis=-1).mean() / np.linalg.norm(g_true, axis=-1).mean()
    assert err == pytest.approx(acc["costate_rel_err"], rel=1e-3)
    m = trained.metrics
    assert m["n_train_cases"] + m["n_val_cases"] == 36 and m["n_val_cases"] >= 1
    assert m["val"]["value_rel_mae"] < 0.03 and m["lbfgs_steps"] == 100


def test_accuracy_metric_by_hand() -> None:
    class Offset:
        """V̂ = V + 1 everywhere, ∇V̂ = λ + (1, 0, 0, 0): the errors are known by hand."""

        def __call__(self, x, t):
            return closed_form(x, t)[0] + 1.0

        def costate(self, x, t):
            g = closed_form(x, t)[1].copy()
            g[..., 0] += 1.0
            return g

    x = np.array([[20.0, 18.0, 20.0, 18.0], [36.0, 15.0, 33.0, 20.0]])
    t = np.array([0.0, 1.0])
    v, g = closed_form(x, t)
    acc = accuracy(Offset(), x, t, v, g)
    assert acc["value_rel_mae"] == pytest.approx(1.0 / np.abs(v).mean())
    assert acc["costate_rel_err"] == pytest.approx(1.0 / np.linalg.norm(g, axis=-1).mean())


def test_validation_split_is_by_case_and_seeded() -> None:
    tr, va = split_cases(121, 0.15, seed=3)
    assert len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == 121 and len(va) == 18
    _, va2 = split_cases(121, 0.15, seed=3)
    np.testing.assert_array_equal(va, va2)
    assert not np.array_equal(va, split_cases(121, 0.15, seed=4)[1])
    assert len(split_cases(1, 0.5, seed=0)[0]) == 1  # never an empty training set


def test_same_seed_same_weights(tiny_data) -> None:
    a = train_value_model(_config(tiny_data, epochs=15, lbfgs_steps=0, seed=5), progress=False).model.network
    b = train_value_model(_config(tiny_data, epochs=15, lbfgs_steps=0, seed=5), progress=False).model.network
    c = train_value_model(_config(tiny_data, epochs=15, lbfgs_steps=0, seed=6), progress=False).model.network
    for wa, wb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(wa, wb)
    assert not all(torch.equal(wa, wc) for wa, wc in zip(a.parameters(), c.parameters(), strict=True))


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="a_a, a_na, na_a, na_na"):
        TrainConfig(theta="x")
    with pytest.raises(ValueError, match=r"accepted: branched, branched_mirror$"):
        TrainConfig(arch="big")
    with pytest.raises(ValueError, match=r"unknown recipe 'paper'; accepted: shipped, aggregate$"):
        TrainConfig(recipe="paper")
    with pytest.raises(ValueError, match=r"needs a θ pair with θ1 = θ2 \(a_a, na_na\); got a_na"):
        TrainConfig(theta="a_na", arch="branched_mirror")
    for spelling in ("na_a", ("na", "a"), "na,a", (5, 1), "5,1"):  # the one θ parser: names and numbers
        assert TrainConfig(theta=spelling).theta == "na_a"
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)


def test_cli_train_and_report(tiny_data, tmp_path, capsys) -> None:
    out = tmp_path / "models"
    argv = [
        "train",
        "--theta",
        "a_a",
        "--data",
        str(tiny_data),
        "--out",
        str(out),
        "--epochs",
        "40",
        "--hidden",
        "8",
        "--lbfgs-steps",
        "20",
        "--recipe",
        "aggregate",
    ]
    assert main([*argv, "--arch", "branched", "--seed", "2", "--no-progress"]) == 0
    side = json.loads((out / "a_a.json").read_text())
    assert side["train_config"]["arch"] == "branched" and side["train_config"]["seed"] == 2
    assert side["train_config"]["recipe"] == "aggregate" and side["train_config"]["lbfgs_steps"] == 20
    assert not side["arch"]["mirror"] and side["arch"]["hidden"] == 8
    assert side["game_params"] == DEFAULT_PARAMS.to_dict()
    before = (out / "a_a.pt").read_bytes()
    assert main([*argv, "--skip-existing", "--no-progress"]) == 0  # resuming leaves finished models alone
    assert (out / "a_a.pt").read_bytes() == before
    capsys.readouterr()
    assert main(["value-report", "--data", str(tiny_data), "--models", str(out), "--theta", "a_a", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    model = load_value_model("a_a", out)
    test = load_split(tiny_data, "a_a", "test")
    assert report["a_a"]["value_rel_mae"] == pytest.approx(
        accuracy(model, test.x, test.t, test.value, test.costate)["value_rel_mae"]
    )
    visited = {"visited_value_rel_mae", "visited_costate_rel_err", "visited_free_value_violations"}
    visited |= {"visited_q_agreement", "visited_q_regret_mean", "visited_q_regret_max"}
    visited |= {"x0_value_rel_mae", "n_states", "n_x0", "n_q_triples"}
    visited |= {"visited_q_agreement_by_set", "n_q_triples_by_set"}  # the shipped sets, pooled
    test_keys = {"value_rel_mae", "costate_rel_err", "gradient_rel_err", "gradient_costate_gap"}
    assert set(report["a_a"]) == test_keys | visited | {"costate_nets"}
    # the co-state networks' test error, by hand: Σ|λ̂ᵢ[vᵢ] − λᵢ[vᵢ]| / Σ|λᵢ[vᵢ]| of the shipped a_a network
    from agents.costate_net import load_costate_models

    lam_hat = load_costate_models(["a_a"]).costates(test.x[None], test.t[None])[0]
    lam = np.stack([test.costate[:, 0, 1], test.costate[:, 1, 3]], -1).astype(np.float64)
    by_hand = np.abs(lam_hat - lam).sum() / np.abs(lam).sum()
    assert report["a_a"]["costate_nets"]["test_rel_err"] == pytest.approx(by_hand, rel=1e-9)
    # the tiny data set has no value-gradient files
    assert report["a_a"]["gradient_rel_err"] is None and report["a_a"]["gradient_costate_gap"] is None
    # a named visited-state set that does not exist is a clear error, not a silently empty table
    assert main(["value-report", "--data", str(tiny_data), "--models", str(out), "--visited", str(tmp_path)]) == 2
    assert "no visited-state test set at" in capsys.readouterr().err
    # a missing model is a clear error, not a traceback
    assert main(["value-report", "--data", str(tiny_data), "--models", str(tmp_path / "none"), "--theta", "a_a"]) == 2
    assert "train it with" in capsys.readouterr().err


def _real_test_split_present() -> bool:
    try:
        cases = json.loads((REPO_DATA / "manifest.json").read_text())["cases"].values()
    except (OSError, ValueError, KeyError):
        return False
    have = {(c["theta"], c["split"]) for c in cases}
    return all((theta, "test") in have for theta in THETA_PAIRS) and (MODEL_DIR / "a_a.pt").is_file()


# Bounds asserted on the shipped models as they stand (value-report over the three seeds, networks fitted to the
# value gradients: test split 0.1–0.7 % values, 0.5–2.5 % gradients against ∇V (co-states λ: up to 30 %, they are
# not ∇V here); at the visited states of the two shipped sets, pooled: values 0.1–1.0 %, Q argmax agreement
# 96.5–100 % (the target is 95 %); fresh x0 0.1–0.9 %).
SHIPPED_VALUE_MAE_BOUND = 0.015
COSTATE_TARGET = 0.25
LAMBDA_BOUND = 0.35
SHIPPED_VISITED_VALUE_BOUND = 0.02
SHIPPED_Q_AGREEMENT_BOUND = 0.95
SHIPPED_X0_VALUE_BOUND = 0.02


@pytest.mark.skipif(
    not _real_test_split_present(),
    reason="data/nash has no test split (regenerate: `python -m training generate`), or no shipped models",
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shipped_models_accuracy_on_test_split(seed) -> None:
    from agents.value_net import seed_model_dir

    report = value_report(REPO_DATA, models=seed_model_dir(seed))
    assert set(report) == set(THETA_PAIRS)
    for theta, r in report.items():
        assert r.value_rel_mae <= SHIPPED_VALUE_MAE_BOUND, (theta, r)
        # the networks fit the value gradients: their error there is the target; λ differs from ∇V by up to
        # 30 % on a_a's test split, and the gradient files of the test split are committed
        assert r.gradient_rel_err is not None and r.gradient_rel_err <= COSTATE_TARGET, (theta, r)
        assert r.costate_rel_err <= LAMBDA_BOUND, (theta, r)
        assert r.visited is not None, "data/visited is shipped: value-report must measure there"
        # both shipped sets are pooled; their triples add up
        shipped = {"visited", "visited_costate_nets", "visited_gradient_nets"}
        assert set(r.visited["n_q_triples_by_set"]) == shipped, r.visited
        assert sum(r.visited["n_q_triples_by_set"].values()) == r.visited["n_q_triples"]
        assert r.visited["visited_value_rel_mae"] <= SHIPPED_VISITED_VALUE_BOUND, (theta, r.visited)
        assert r.visited["visited_free_value_violations"] == 0.0, (theta, r.visited)
        assert r.visited["visited_q_agreement"] >= SHIPPED_Q_AGREEMENT_BOUND, (theta, r.visited)
        assert r.visited["x0_value_rel_mae"] <= SHIPPED_X0_VALUE_BOUND, (theta, r.visited)


@pytest.mark.skipif(
    not _real_test_split_present(),
    reason="data/nash has no test split (regenerate: `python -m training generate`), or no shipped models",
)
def test_value_report_gives_the_exact_gradients_distance_from_the_costates() -> None:
    """``gradient_costate_gap`` is mean‖∇V − λ‖ / mean‖λ‖ of the targets (by hand), and the network's λ error lies
    within the triangle inequality's band around it: |err_λ − gap| ≤ err_∇V · mean‖∇V‖ / mean‖λ‖."""
    from training.dataset.gradients import load_gradients

    report = value_report(REPO_DATA, thetas=("a_a", "na_na"))
    for theta, r in report.items():
        test = load_split(REPO_DATA, theta, "test")
        grad = load_gradients(REPO_DATA, test).astype(np.float64)
        lam = test.costate.astype(np.float64)
        lam_norm = np.linalg.norm(lam, axis=-1).sum()
        pairs = zip(grad.reshape(-1, 4), lam.reshape(-1, 4), strict=True)
        gap = sum(np.sqrt(((g - c) ** 2).sum()) for g, c in pairs) / lam_norm
        assert r.gradient_costate_gap == pytest.approx(gap, rel=1e-9)
        band = r.gradient_rel_err * np.linalg.norm(grad, axis=-1).sum() / lam_norm
        assert abs(r.costate_rel_err - r.gradient_costate_gap) <= band * (1 + 1e-6), (theta, r)
    # a_a: the exact value gradients alone are further than the 25 % λ target from the co-states (docs)
    assert report["a_a"].gradient_costate_gap > COSTATE_TARGET


REMOVED_OFF = {"hji_weight": 0.0, "weight_decay": 0.0, "split_balance": 0.0, "collocation": None}
"""Fields of earlier TrainConfigs whose features were removed, with the value that switched them off (None: any;
the HJI collocation points were drawn only with an HJI weight)."""
LOCATIONS = ("data", "out")
"""Fields that say where a run read and wrote, not how it trained."""


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_default_config_of_each_theta_pair_is_the_one_its_shipped_network_was_trained_with(seed) -> None:
    """For every shipped file, TrainConfig(theta=T, seed=K) with nothing else equals the config saved in the file,
    field by field (a swap twin carries the config of the run that made it, which that run's default equals); the
    removed features were off in every shipped run."""
    from dataclasses import asdict

    from agents.value_net import seed_model_dir

    for theta in THETA_PAIRS:
        model = load_value_model(theta, directory=seed_model_dir(seed))
        saved = json.loads(model_path_json(seed_model_dir(seed), theta).read_text())["train_config"]
        assert saved == model.metadata["train_config"]  # the sidecar is the file's own record
        trainer = RECIPES["shipped"].twins.get(theta, theta)
        assert model.metadata.get("swap_of") == (trainer if trainer != theta else None), theta
        resolved = asdict(TrainConfig(theta=trainer, seed=seed))
        for name, off in REMOVED_OFF.items():
            assert off is None or saved.pop(name) == off, (theta, name)
            saved.pop(name, None)
        assert set(saved) == set(resolved) - {"recipe"}, theta
        for name, value in saved.items():
            want = resolved[name]
            if name in LOCATIONS:
                continue
            assert (tuple(value) if isinstance(value, list) else value) == want, (theta, name, value, want)
        assert Path(saved["data"]).parts[-2:] == Path(resolved["data"]).parts[-2:] == ("data", "nash")


def model_path_json(directory: Path, theta: str) -> Path:
    """The sidecar of a model file."""
    from agents.value_net import model_path

    return model_path(theta, directory).with_suffix(".json")


class _Captured:
    """Stands in for run_train: records the configs the CLI would train and returns plausible metrics."""

    def __init__(self) -> None:
        self.configs: list[TrainConfig] = []

    def __call__(self, config: TrainConfig, progress: bool = True, force: bool = False):
        from training.value_nets.fit import TrainResult

        self.configs.append(config)
        acc = {"value_rel_mae": 0.0, "costate_rel_err": 0.0}
        return TrainResult(None, {"train_seconds": 0.0, "steps": 0, "stop_reason": "test", "train": acc})


def _cli_configs(monkeypatch, argv: list[str]) -> list[TrainConfig]:
    import training.value_nets.fit as fit

    captured = _Captured()
    monkeypatch.setattr(fit, "run_train", captured)
    assert main(["train", *argv]) == 0
    return captured.configs


SHIPPED_COMMAND_LINES = {
    "a_na": "--theta a_na --swap-twin --arch branched --splits train wide agg1 agg2 train_other --value-gradient "
    "--costate-weight 0.1 --own-costate-weight 5 --lbfgs-steps 20000 --max-minutes 19 --threads 2 --case-balance 0.5 "
    "--split-weight train=10 train_other=10 --time-stride 3",
    "a_a": "--theta a_a --arch branched_mirror --splits train wide agg1 agg2 train_other --value-gradient "
    "--costate-weight 0.1 --own-costate-weight 5 --lbfgs-steps 9000 --max-minutes 9.5 --threads 2 --case-balance 0.5 "
    "--split-weight train=10 train_other=10 --time-stride 3",
    "na_na": "--theta na_na --arch branched_mirror --splits train wide agg1 agg2 --value-gradient --costate-weight 1 "
    "--own-costate-weight 5 --lbfgs-steps 9000 --max-minutes 9.5 --threads 2 --case-balance 0.5 --split-weight "
    "train=10 --time-stride 3",
}
"""The command lines the shipped networks were trained with (seed 0), every setting spelt out."""


def test_train_without_flags_runs_the_shipped_command_lines(tmp_path, monkeypatch, capsys) -> None:
    """`train` alone plans three runs, a_a, a_na (writing na_a as its twin) and na_na, each with exactly the config
    of its spelt-out shipped command line; `--theta na_a` alone is the a_na run; `--recipe aggregate` is an
    aggregation round's run."""
    from dataclasses import asdict

    out = ["--out", str(tmp_path)]
    runs = _cli_configs(monkeypatch, out)
    assert [(c.theta, c.swap_twin) for c in runs] == [("a_a", False), ("a_na", True), ("na_na", False)]
    for config in runs:
        spelt = _cli_configs(monkeypatch, [*SHIPPED_COMMAND_LINES[config.theta].split(), *out])
        assert [asdict(c) for c in spelt] == [asdict(config)], config.theta
    assert [asdict(c) for c in _cli_configs(monkeypatch, ["--theta", "na_a", *out])] == [asdict(runs[1])]
    assert "na_a: written by the a_na run as its swap twin" in capsys.readouterr().out
    alone = _cli_configs(monkeypatch, ["--theta", "na_a", "--no-swap-twin", *out])
    assert [(c.theta, c.swap_twin) for c in alone] == [("na_a", False)]
    rounds = _cli_configs(monkeypatch, ["--recipe", "aggregate", "--theta", "a_na", *out])
    assert asdict(rounds[0]) == asdict(TrainConfig(theta="a_na", recipe="aggregate", out=str(tmp_path)))


def test_the_aggregate_recipe_keeps_the_settings_the_rounds_were_trained_with(tmp_path) -> None:
    """Every round of `aggregate` trains with the aggregate recipe: C = 0.1, own-speed weight 5, 1500 L-BFGS
    iterations, an 8-minute clock, case balance 0.5 and otherwise the plain settings (one thread, every point, no
    split weights, co-state targets), as the shipped rounds agg1 and agg2 were; its own train settings go on top."""
    from training.dataset.aggregate import AggregateConfig, round_trainings

    cfg = AggregateConfig(data=str(tmp_path / "data"), out=str(tmp_path / "out"), train={"seed": 3})
    todo = round_trainings(cfg, tmp_path / "out" / "round1", ("train", "agg1"))
    assert [c.theta for c in todo] == list(THETA_PAIRS)
    want = {"costate_weight": 0.1, "own_costate_weight": 5.0, "lbfgs_steps": 1500, "max_minutes": 8.0}
    want |= {"case_balance": 0.5, "threads": 1, "time_stride": 1, "split_weights": {}, "value_gradient": False}
    want |= {"swap_twin": False, "seed": 3, "recipe": "aggregate", "splits": ("train", "agg1")}
    for c in todo:
        assert {k: getattr(c, k) for k in want} == want, c.theta
        assert c.arch == ("branched_mirror" if c.theta in ("a_a", "na_na") else "branched")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "0", "-1", "soon"])
def test_max_minutes_must_be_a_finite_positive_number(tmp_path, capsys, bad: str) -> None:
    """`--max-minutes nan` would switch the clock off (every comparison with NaN is false): refused, naming the flag,
    before anything is written; the config refuses it too."""
    out = tmp_path / "models"
    assert main(["train", "--theta", "a_a", "--out", str(out), f"--max-minutes={bad}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --max-minutes:") and "number > 0" in err and repr(bad) in err and err.count("\n") == 1
    assert not out.exists()
    if bad != "soon":
        with pytest.raises(ValueError, match="max_minutes must be a finite number > 0"):
            TrainConfig(max_minutes=float(bad))


class ZeroValues:
    """A ValueSet with V̂ ≡ 0: argmax Q is then argmax of dt·fᵢ, i.e. u = 0 for both cars."""

    theta_pairs = ("a_na",)
    params = DEFAULT_PARAMS

    def values(self, x, t):
        return np.zeros((*np.shape(t), 2))


def test_complete_information_rollout_needs_only_the_true_pair_against_hand_computation() -> None:
    """The engine plays complete information with a one-pair value set (the closed-loop check's use)."""
    from agents.rollout import Scenario, run_scenarios
    from intersection_env.rewards import collision_term, terminal_reward

    x0 = np.array([[20.0, 18.0, 15.0, 18.0], [15.0, 17.0, 19.0, 18.5]])
    scenarios = [Scenario(tuple(x), theta=("a", "na"), empathy=("complete", "complete")) for x in x0]
    batch = run_scenarios(scenarios, ZeroValues(), observation_dtype=np.float64, decision_rule="value")
    states, ret = batch.states, batch.values
    p = DEFAULT_PARAMS
    t = np.arange(p.n_steps + 1) * p.dt
    # u = 0 throughout: constant speeds, return = −b·Σ dt·C(x_k) + cᵢ(x_T)
    straight = x0[:, None, :] + t[None, :, None] * np.array([1.0, 0.0, 1.0, 0.0]) * x0[:, None, [1, 1, 3, 3]]
    np.testing.assert_allclose(states, straight, atol=1e-9)
    penalty = p.collision_weight * p.dt * collision_term(straight[:, :-1], np.array([1.0, 5.0])).sum(axis=1)
    np.testing.assert_allclose(ret, terminal_reward(straight[:, -1]) - penalty[:, None], rtol=1e-10)
    np.testing.assert_allclose(batch.beliefs, np.broadcast_to(batch.beliefs[:, :1], batch.beliefs.shape))
    # a car that estimates needs all four pairs, and so does a scenario with another true pair
    with pytest.raises(ValueError, match="lacks theta pair"):
        run_scenarios(
            [Scenario(tuple(x0[0]), theta=("a", "na"), empathy=("e", "complete"))], ZeroValues(), decision_rule="value"
        )
    with pytest.raises(ValueError, match=r"lacks theta pair.*'a_a'"):
        run_scenarios(
            [Scenario(tuple(x0[0]), theta=("a", "a"), empathy=("complete", "complete"))],
            ZeroValues(),
            decision_rule="value",
        )


def test_closed_loop_report_on_tiny_data(tiny_data, trained, tmp_path, capsys) -> None:
    trained.model.save(tmp_path / "a_a.pt")
    report = closed_loop_report(tiny_data, tmp_path, ("a_a",), decision_rule="value")["a_a"]
    test = load_split(tiny_data, "a_a", "test")
    assert report.n_cases == len(test.case_ids) == 2
    for k, case in enumerate(report.cases):
        v0 = test.value[(test.case == k) & (test.t == 0.0)][0]
        assert case.bvp_social_value == pytest.approx(float(v0.sum()), rel=1e-6)
        gap = (case.closed_loop_social_value - case.bvp_social_value) / abs(case.bvp_social_value)
        assert case.rel_gap == pytest.approx(gap)
        assert case.symmetric_tie == (k == 0)  # (17.5, 18, 17.5, 18) under a_a
    assert report.both <= min(report.same_first, report.within_tolerance)
    # these trajectories stop at 0.5 s: no replay of the equilibrium over the horizon
    assert math.isnan(report.replay_within_tolerance) and math.isnan(report.cases[0].replay_social_value)
    cl = ["closed-loop", "--decision-rule", "value", "--data", str(tiny_data), "--models", str(tmp_path)]
    cl += ["--reference", "0"]
    assert main([*cl, "--theta", "a,a", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)["a_a"]  # strict JSON: NaN is null
    assert printed["n_cases"] == 2 and printed["replay_within_tolerance"] is None
    assert set(printed) == set(report.to_dict()) and set(printed["cases"][0]) == set(report.to_dict()["cases"][0])
    args = [*cl, "--theta", "a_a", "--dt", "0.1"]
    assert main(args) == 0
    assert "every 0.1 s" in capsys.readouterr().out
    assert main([*args[:-1], "0.07"]) == 2
    assert "whole multiple of dt" in capsys.readouterr().err


def test_closed_loop_reference_is_the_receding_nash_rollout_of_the_sampled_x0(tiny_data, trained, tmp_path, capsys):
    """--reference N: the receding-horizon Nash reference on N evenly spaced test x0, its numbers those of
    receding_nash_rollout on that x0 (a second call), printed beside the closed loop's on the same x0."""
    from intersection_env.nash import receding_nash_rollout

    trained.model.save(tmp_path / "a_a.pt")
    args = ["closed-loop", "--data", str(tiny_data), "--models", str(tmp_path), "--theta", "a_a", "--dt", "0.5"]
    assert main([*args, "--reference", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["a_a"]
    ref, case = out["reference"], out["cases"][0]
    assert ref["cases"] == [case["case"]] and ref["n_fallbacks"] == 0
    r = receding_nash_rollout(case["x0"], "a_a", replace(DEFAULT_PARAMS, dt=0.5))
    assert ref["social_values"] == pytest.approx([r.social_value], rel=1e-9)
    gap = (r.social_value - case["bvp_social_value"]) / abs(case["bvp_social_value"])
    assert ref["rel_gaps"] == pytest.approx([gap]) and ref["median_abs_gap"] == pytest.approx(abs(gap))
    assert ref["within_tolerance"] == float(abs(gap) <= 0.05) and ref["same_first"] == float(r.first == 1)
    assert ref["rule_median_abs_gap"] == pytest.approx(abs(case["rel_gap"]))
    assert ref["rule_same_first"] == float(case["closed_loop_first"] == case["bvp_first"])
    assert main([*args, "--reference", "-1"]) == 2
    assert capsys.readouterr().err.startswith("error: --reference: must be a whole number >= 0")


def test_closed_loop_replay_reference_on_the_shipped_data() -> None:
    """The replayed equilibrium is :func:`replay_return` of each case; with dt = 0.01 it is within 1 % of V(0)."""
    from intersection_env.nash import replay_return

    report = closed_loop_report(REPO_DATA, None, ("na_a",), replace(DEFAULT_PARAMS, dt=0.01))["na_a"].to_dict()
    test = load_split(REPO_DATA, "na_a", "test")
    k = 7
    m = test.case == k  # the stored points of a case are in time order: no helper needed here
    ret, _ = replay_return(test.t[m], test.costate[m], test.x0[k], (5.0, 1.0), replace(DEFAULT_PARAMS, dt=0.01))
    case = report["cases"][k]
    assert case["replay_social_value"] == pytest.approx(ret.sum(), rel=1e-12)
    assert case["rel_gap_env"] == pytest.approx((case["closed_loop_social_value"] - ret.sum()) / abs(ret.sum()))
    assert report["replay_within_tolerance"] == 1.0 and report["replay_median_abs_gap"] < 0.01


def test_value_report_separates_symmetric_ties(tiny_data, trained, tmp_path) -> None:
    """Test x0 (17.5, 18, 17.5, 18) under a_a is a symmetric tie; the diagnostic leaves exactly it out."""
    trained.model.save(tmp_path / "a_a.pt")
    r = value_report(tiny_data, tmp_path, ("a_a",))["a_a"]
    assert r.n_tie_cases == 1 and r.n_cases == 2
    test = load_split(tiny_data, "a_a", "test")
    other = test.case == next(k for k, x0 in enumerate(test.x0) if x0[0] != x0[2])
    sub = accuracy(trained.model, test.x[other], test.t[other], test.value[other], test.costate[other])
    assert r.value_rel_mae_excl_ties == pytest.approx(sub["value_rel_mae"])
    assert r.costate_rel_err_excl_ties == pytest.approx(sub["costate_rel_err"])


def test_mirror_swaps_cars_consistently(tiny_data) -> None:
    """Mirrored co-states are the gradients of the mirrored values (checked by central differences)."""
    data = load_split(tiny_data, "a_a", "train")
    m = mirror(data)
    assert m.x.dtype == data.x.dtype and m.costate.dtype == data.costate.dtype
    perm = [2, 3, 0, 1]  # written out here, independently of intersection_env.game.SWAP
    np.testing.assert_array_equal(m.x0, data.x0[:, perm])

    def mirrored_value(xp: np.ndarray) -> np.ndarray:  # V'(x') = swap(V(P x'))
        return closed_form(xp[:, perm], m.t.astype(np.float64))[0][:, ::-1]

    xp = m.x.astype(np.float64)
    np.testing.assert_allclose(mirrored_value(xp), m.value, rtol=1e-5, atol=1e-4)
    h = 1e-4
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        fd = (mirrored_value(xp + e) - mirrored_value(xp - e)) / (2 * h)
        np.testing.assert_allclose(m.costate[:, :, k], fd, rtol=1e-4, atol=1e-3)
    twice = mirror(m)
    np.testing.assert_array_equal(twice.x, data.x)
    np.testing.assert_array_equal(twice.costate, data.costate)


def test_mirror_cases_join_training_only(tiny_data) -> None:
    r = train_value_model(_config(tiny_data, epochs=2, lbfgs_steps=0, mirror=True), progress=False)
    m = r.metrics
    # a_a is its own mirror: the mirror images of validation cases stay out of training
    assert m["n_mirror_cases"] == m["n_train_cases"]
    assert m["n_train_points"] == 2 * 21 * m["n_train_cases"]


def test_dropping_resolved_points_leaves_the_gradient_unchanged() -> None:
    """Where the learnt part is gated off the value and co-state terms do not depend on the weights: same gradient
    without those points. (The branch hinge compares the ungated heads; dropping the points leaves it out there, so
    it is off in this batch, as at points of equilibria the game does not select.)"""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.loss import supervised_loss
    from training.value_nets.points import drop_resolved

    rng = np.random.default_rng(0)
    n = 400
    x = rng.uniform([15.0, 10.0, 15.0, 10.0], [70.0, 25.0, 70.0, 25.0], size=(n, 4))
    batch = {
        "x": torch.tensor(x, dtype=torch.float64),
        "t": torch.tensor(rng.uniform(0.0, 3.0, n)),
        "value": torch.tensor(rng.normal(-20.0, 5.0, (n, 2))),
        "costate": torch.tensor(rng.normal(0.0, 3.0, (n, 2, 4))),
        "branch": torch.tensor(rng.integers(0, 2, n)),
        "selected": torch.zeros(n, dtype=torch.bool),
    }
    kept = drop_resolved(batch, DEFAULT_PARAMS)
    assert 0 < kept["t"].shape[0] < n
    # by hand: kept iff both cars are short of the exit by more than ln(1e6)/γ ≈ 1.4 m (or both nearly so)
    d = x[:, 0::2]
    gate = np.prod(1.0 / (1.0 + np.exp(10.0 * (d - DEFAULT_PARAMS.zone_exit))), axis=1)
    assert kept["t"].shape[0] == int((gate >= 1e-6).sum())
    torch.manual_seed(0)  # the weights' initialisation: the same network in every run
    net = ValueNetwork((1.0, 1.0), DEFAULT_PARAMS, ARCH_PRESETS["branched_mirror"], Normalisation()).double()

    def grad(b: dict, scale: float) -> torch.Tensor:
        net.zero_grad()
        (scale * supervised_loss(net, b, 400.0, 5000.0, 1.0, create_graph=True)[0]).backward()
        return torch.cat([p.grad.flatten() for p in net.parameters()])

    g_all = grad(batch, 1.0)
    g_kept = grad(kept, kept["t"].shape[0] / n)
    torch.testing.assert_close(g_kept, g_all, rtol=1e-5, atol=1e-8 * float(g_all.abs().max()))


def test_time_stride_keeps_every_nth_point_of_each_case(tiny_data) -> None:
    from training.value_nets.points import subset_points

    data = load_split(tiny_data, "a_a", "train")
    cases = np.array([0, 3, 5])
    sub = subset_points(data, cases, stride=4)
    want = np.concatenate([data.x[data.case == k][::4] for k in cases])
    np.testing.assert_array_equal(sub["x"].numpy(), want)
    with pytest.raises(ValueError, match="time_stride"):
        TrainConfig(time_stride=0)


def _random_batch(seed: int, n: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    return {
        "x": torch.tensor(rng.uniform([15.0, 15.0, 15.0, 15.0], [30.0, 21.0, 30.0, 21.0], size=(n, 4))),
        "t": torch.tensor(rng.uniform(0.0, 3.0, n)),
        "value": torch.tensor(rng.normal(-20.0, 5.0, (n, 2))),
        "costate": torch.tensor(rng.normal(0.0, 3.0, (n, 2, 4))),
        "branch": torch.tensor(rng.integers(0, 2, n)),
    }


def _by_hand(net, batch: dict[str, torch.Tensor]):
    """Each point's own head, its co-states and the hinge relu(S_own − S_other + margin)², in numpy."""
    from training.value_nets.loss import BRANCH_MARGIN

    x = batch["x"].detach().requires_grad_(True)
    heads, social = net.branch_values(x, batch["t"])
    rows, own = torch.arange(len(batch["t"])), batch["branch"]
    v = heads[rows, own]
    lam = torch.stack([torch.autograd.grad(v[:, i].sum(), x, retain_graph=True)[0] for i in range(2)], 1)
    social = social.detach().numpy()
    hinge = np.maximum(social[rows, own] - social[rows, 1 - own] + BRANCH_MARGIN * net.arch.branch_width, 0.0) ** 2
    return v.detach().numpy(), lam.numpy(), hinge


def test_own_costate_weight_scales_only_the_control_components() -> None:
    """Loss with own weight W = the plain loss + (W − 1)·C·mean Σᵢ (∂V̂ᵢ/∂vᵢ − λᵢ[vᵢ])² / s_λ², by hand in numpy, each
    point on its own head, plus the branch hinge."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.loss import supervised_loss

    batch = _random_batch(3, 50)
    net = ValueNetwork((1.0, 5.0), DEFAULT_PARAMS, ARCH_PRESETS["branched"], Normalisation()).double()
    plain, lv, ll = (float(a.detach()) for a in supervised_loss(net, batch, 400.0, 5000.0, 0.1, create_graph=False))
    weighted, lv5, _ = (float(a.detach()) for a in supervised_loss(net, batch, 400.0, 5000.0, 0.1, False, 5.0))
    v, lam, hinge = _by_hand(net, batch)
    err = (lam - batch["costate"].numpy()) ** 2
    own = (err[:, 0, 1] + err[:, 1, 3]).mean() / 5000.0
    assert lv == pytest.approx(((v - batch["value"].numpy()) ** 2).sum(-1).mean() / 400.0, rel=1e-10)
    assert lv5 == pytest.approx(lv) and plain == pytest.approx(lv + 0.1 * ll + hinge.mean() / 400.0, rel=1e-10)
    assert hinge.mean() > 0  # the hinge term is really there
    assert weighted == pytest.approx(plain + 4.0 * 0.1 * own, rel=1e-10)
    with pytest.raises(ValueError, match="own_costate_weight"):
        TrainConfig(own_costate_weight=0.0)


def test_point_weights_scale_each_point_s_errors_by_hand() -> None:
    """With per-point weights w the loss is mean(w·‖V̂ − V‖²)/s_V² + C·mean(w·‖∇V̂ − λ‖²)/s_λ² + mean(w·hinge)/s_V²,
    by hand in numpy."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.loss import supervised_loss

    n = 40
    batch = _random_batch(4, n)
    w = np.random.default_rng(5).uniform(0.1, 3.0, n)
    net = ValueNetwork((1.0, 5.0), DEFAULT_PARAMS, ARCH_PRESETS["branched"], Normalisation()).double()
    weighted = {**batch, "w": torch.tensor(w)}
    total, lv, ll = (float(a.detach()) for a in supervised_loss(net, weighted, 400.0, 5000.0, 0.1, False))
    v, lam, hinge = _by_hand(net, batch)
    ev = ((v - batch["value"].numpy()) ** 2).sum(-1)
    el = ((lam - batch["costate"].numpy()) ** 2).sum((-1, -2))
    assert lv == pytest.approx((w * ev).mean() / 400.0, rel=1e-12)
    assert ll == pytest.approx((w * el).mean() / 5000.0, rel=1e-12)
    assert total == pytest.approx(lv + 0.1 * ll + (w * hinge).mean() / 400.0, rel=1e-12)


@pytest.mark.parametrize("power", [0.5, 1.0])
def test_case_balance_weights_each_case_by_its_value_scale(tmp_path, power) -> None:
    """case_balance p: the recorded scale s_V² is the w-weighted mean of ΣV², w ∝ (m_c + median m)^-p by case."""
    from training.dataset.format import load_split

    data = load_split(REPO_DATA, "na_na", "train")
    cfg = TrainConfig(**{**PLAIN, "theta": "na_na", "out": str(tmp_path), "epochs": 1, "lbfgs_steps": 0,
                         "val_fraction": 0.0, "mirror": False, "arch": "branched_mirror", "case_balance": power,
                         "drop_resolved": False})  # fmt: skip
    metrics = train_value_model(cfg, data=data, progress=False).metrics
    v2 = (data.value.astype(np.float32).astype(np.float64) ** 2).sum(-1)
    m_case = np.array([v2[data.case == c].mean() for c in range(len(data.case_ids))])
    w = (m_case[data.case] + np.median(m_case[data.case])) ** -power
    w /= w.mean()
    assert metrics["loss_scales"]["s_v2"] == pytest.approx((v2 * w).mean(), rel=1e-4)
    plain = train_value_model(TrainConfig(**{**cfg.__dict__, "case_balance": 0.0}), data=data, progress=False)
    assert plain.metrics["loss_scales"]["s_v2"] == pytest.approx(v2.mean(), rel=1e-4)


def _train_parser_defaults(argv: list[str]):
    import argparse

    from training.value_nets.fit import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_default_output_is_outside_the_package(tmp_path, monkeypatch) -> None:
    """`train` without --out writes under the current directory, never into the shipped agents/models."""
    monkeypatch.chdir(tmp_path)
    configs = _cli_configs(monkeypatch, ["--theta", "a_a"])
    out = Path(configs[0].out).resolve()
    assert out == (tmp_path / DEFAULT_OUT).resolve() and TrainConfig().out == DEFAULT_OUT
    assert MODEL_DIR.resolve() not in (out, *out.parents) and MODEL_DIR.parent.resolve() not in (out, *out.parents)


def test_train_refuses_to_replace_an_existing_model_before_training(tiny_data, trained, tmp_path, capsys) -> None:
    """A model already in --out is kept unless --force; the refusal comes before any θ pair is trained."""
    out = tmp_path / "models"
    trained.model.save(out / "na_na.pt")
    before = (out / "na_na.pt").read_bytes()
    quick = ["--data", str(tiny_data), "--out", str(out), "--epochs", "3", "--lbfgs-steps", "0", "--hidden", "8"]
    quick += ["--recipe", "aggregate", "--arch", "branched"]
    argv = ["train", "--theta", "a_a", "--theta", "na_na", *quick, "--no-mirror", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(out / "na_na.pt") in err and "--force" in err
    assert (out / "na_na.pt").read_bytes() == before and not (out / "a_a.pt").exists()  # nothing trained
    with pytest.raises(FileExistsError, match=r"na_na\.pt"):
        from training.value_nets.fit import run_train

        run_train(_config(tiny_data, theta="na_na", out=str(out)))
    # --force replaces it (a_a data stand in for na_na here: only the file handling is under test)
    trained.model.save(out / "a_a.pt")
    a_before = (out / "a_a.pt").read_bytes()
    assert main(["train", "--theta", "a_a", *quick, "--no-mirror", "--no-progress", "--force"]) == 0
    assert (out / "a_a.pt").read_bytes() != a_before


def test_swap_twin_run_writes_the_mirror_pair_beside_it(tmp_path, capsys) -> None:
    """One a_na run with swap_twin writes a_na.pt and na_a.pt, na_a being a_na read with the cars swapped; an
    existing twin is kept unless forced, before any training; a_a has no twin."""
    from agents.value_net import load_value_model
    from training.value_nets.fit import run_train

    data = tmp_path / "nash"
    write_tiny_dataset(data, theta="a_na")
    out = tmp_path / "models"
    run_train(_config(data, theta="a_na", out=str(out), swap_twin=True, epochs=5, lbfgs_steps=0))
    a_na, na_a = load_value_model("a_na", out), load_value_model("na_a", out)
    assert na_a.metadata["swap_of"] == "a_na" and na_a.metadata["train_config"]["theta"] == "a_na"
    x = np.array([[17.0, 18.0, 21.0, 17.5], [30.0, 12.0, 25.0, 20.0]])
    t = np.array([0.2, 0.7])
    np.testing.assert_allclose(na_a(x, t), a_na(x[:, [2, 3, 0, 1]], t)[:, ::-1], rtol=1e-6)
    (out / "a_na.pt").unlink()
    twin_before = (out / "na_a.pt").read_bytes()
    with pytest.raises(FileExistsError, match=r"na_a\.pt"):
        run_train(_config(data, theta="a_na", out=str(out), swap_twin=True, epochs=5, lbfgs_steps=0))
    assert not (out / "a_na.pt").exists() and (out / "na_a.pt").read_bytes() == twin_before
    with pytest.raises(ValueError, match="swap_twin needs a θ pair with θ1 ≠ θ2"):
        TrainConfig(theta="a_a", swap_twin=True)
    assert main(["train", "--theta", "na_na", "--swap-twin", "--out", str(out)]) == 2
    assert "error: --swap-twin: needs a θ pair with θ1 ≠ θ2" in capsys.readouterr().err


def test_train_cli_theta_spellings_and_bad_theta(tmp_path, capsys) -> None:
    assert main(["train", "--theta", "aggressive", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --theta") and "a_a, a_na, na_a, na_na" in err and "\n" not in err
    assert main(["value-report", "--theta", "7,7", "--models", str(tmp_path)]) == 2
    assert "--theta" in capsys.readouterr().err
    from training.value_nets.accuracy import theta_names

    assert theta_names(["a,na", (5, 5), "a_na"]) == ("a_na", "na_na")


def _command_parser(module: str, command: str):
    import argparse
    import importlib

    sub = argparse.ArgumentParser().add_subparsers()
    importlib.import_module(module).register(sub)
    return sub.choices[command]


@pytest.mark.parametrize(
    ("module", "command"),
    [
        ("training.value_nets.fit", "train"),
        ("training.value_nets.accuracy", "value-report"),
        ("training.value_nets.closed_loop", "closed-loop"),
    ],
)
def test_theta_takes_several_words_and_repeats_in_every_value_net_command(module, command) -> None:
    from training.cli import parse_thetas

    parser = _command_parser(module, command)
    args = parser.parse_args(["--theta", "a,a", "1,5", "--theta", "na_na", "a_a"])
    assert parse_thetas(args.theta) == ("a_a", "a_na", "na_na")
    assert parse_thetas(parser.parse_args([]).theta) == THETA_PAIRS
    assert "docs/" not in parser.format_help()


def test_train_flags_come_from_the_config_and_recipe_fields_default_to_the_recipe(tmp_path, monkeypatch) -> None:
    """Every TrainConfig field but theta is a flag of `train`; a field a recipe fills in (RECIPE_FIELDS) says its
    default is the recipe's, every other one states the dataclass's default; several θ pairs in one --theta."""
    from dataclasses import MISSING, fields

    from training.value_nets.config import RECIPE_FIELDS

    parser = _command_parser("training.value_nets.fit", "train")
    helps = {a.dest: a.help for a in parser._actions}
    for f in fields(TrainConfig):
        if f.name == "theta":
            continue
        assert f.name in helps, f.name
        if f.name in RECIPE_FIELDS:
            assert helps[f.name].endswith("(default: the recipe's for the θ pair)"), f.name
        elif f.name not in ("data", "hidden"):  # a path and "the architecture's" are said in words
            assert f.default is not MISSING and helps[f.name].endswith(f"(default: {f.default})"), f.name
    runs = _cli_configs(monkeypatch, ["--theta", "a_a", "na_na", "--out", str(tmp_path), "--seed", "4"])
    assert [(c.theta, c.seed, c.out) for c in runs] == [("a_a", 4, str(tmp_path)), ("na_na", 4, str(tmp_path))]


@pytest.mark.parametrize(
    ("flags", "start"),
    [
        (["--tolerance", "-1"], "error: --tolerance: must be a finite number >= 0"),
        (["--dt", "0.07"], "error: --dt: GameParams.horizon must be a whole multiple of dt"),
        (["--dt", "0"], "error: --dt: invalid number > 0 value: '0'"),
        (["--grid", "nan"], "error: --grid: invalid finite number value: 'nan'"),
        (["--reward", "exact"], "error: --reward: invalid choice: 'exact'"),
        (["--theta", "a_b"], "error: --theta: "),
    ],
)
def test_closed_loop_bad_flags_are_one_line_naming_the_flag_before_any_model_is_read(
    flags, start, tmp_path, capsys
) -> None:
    assert main(["closed-loop", "--models", str(tmp_path / "none"), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(start) and err.count("\n") == 1, err


# ------------------------------------------------------------------ bound, splits
def _torch_free_value(params):
    """intersection_env.game's free value on torch tensors (the formula the networks evaluate)."""
    from intersection_env.game import free_value_core

    return lambda x, t: free_value_core(x[:, 0::2], x[:, 1::2], (params.horizon - t)[:, None], params, torch.clamp)


def test_trained_net_never_exceeds_the_free_value(trained) -> None:
    from intersection_env.game import free_value as free_value_bound

    rng = np.random.default_rng(3)
    x = rng.uniform([-10.0, 0.0, -10.0, 0.0], [100.0, 40.0, 100.0, 40.0], size=(20000, 4))
    t = rng.uniform(0.0, DEFAULT_PARAMS.horizon, size=20000)
    from agents.value_net import ValueModelSet

    # the numpy float64 path (what the agents query) against the game's bound itself
    assert (ValueModelSet([trained.model]).values(x[None], t[None])[0] <= free_value_bound(x, t)).all()
    # the float32 torch path (training) against the same formula in float32
    x32, t32 = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)
    with torch.no_grad():
        assert (trained.model.network(x32, t32) <= _torch_free_value(DEFAULT_PARAMS)(x32, t32)).all()


def test_multi_split_training_concatenates_splits(tiny_data) -> None:
    from training.value_nets.points import load_training_data

    both = load_training_data(str(tiny_data), "a_a", ("train", "test"), DEFAULT_PARAMS)
    train, test = load_split(tiny_data, "a_a", "train"), load_split(tiny_data, "a_a", "test")
    assert len(both.case_ids) == len(train.case_ids) + len(test.case_ids)
    assert len(both.t) == len(train.t) + len(test.t)
    result = train_value_model(_config(tiny_data, splits=("train", "test"), epochs=5, lbfgs_steps=0), progress=False)
    assert result.metrics["n_train_cases"] + result.metrics["n_val_cases"] == 38
    with pytest.raises(ValueError, match="no certified cases for theta=a_a, split=nope"):
        train_value_model(_config(tiny_data, splits=("train", "nope"), epochs=5), progress=False)


def test_cli_passes_splits_and_seed_and_refuses_a_bad_split(tiny_data, tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    argv = ["train", "--theta", "a_a", "--data", str(tiny_data), "--out", str(out), "--epochs", "3"]
    argv += ["--lbfgs-steps", "0", "--hidden", "8", "--no-progress", "--no-mirror", "--no-value-gradient"]
    assert main([*argv, "--splits", "train", "test", "--seed", "3", "--time-stride", "1"]) == 0
    saved = json.loads((out / "a_a.json").read_text())
    cfg = saved["train_config"]
    assert cfg["splits"] == ["train", "test"] and cfg["seed"] == 3 and cfg["time_stride"] == 1
    assert cfg["arch"] == "branched_mirror" and saved["arch"]["mirror"] is True  # the shipped recipe's, for a_a
    assert saved["metrics"]["n_train_cases"] + saved["metrics"]["n_val_cases"] == 38
    capsys.readouterr()
    assert main([*argv, "--force", "--splits", "train", "bogus"]) == 2
    assert "split=bogus" in capsys.readouterr().err


def test_lbfgs_line_search_steps_over_a_non_finite_loss(tiny_data, monkeypatch) -> None:
    """Trial points whose loss is not finite are reported to the line search as a huge loss without slope: the
    run goes on with finite weights, and L-BFGS still improves on Adam's state."""
    import training.value_nets.loss as tv

    real, calls = tv.supervised_loss, {"n": 0}

    def poisoned(net, batch, s_v2, s_l2, c, create_graph, *rest):
        out = real(net, batch, s_v2, s_l2, c, create_graph, *rest)
        if create_graph:  # training calls (Adam's and L-BFGS's closure); validation passes False
            calls["n"] += 1
            if calls["n"] in (3, 4, 7):  # call 1 is the one Adam step; 2 is L-BFGS's first evaluation
                return (out[0] * math.nan, *out[1:])
        return out

    monkeypatch.setattr(tv, "supervised_loss", poisoned)
    m = train_value_model(_config(tiny_data, epochs=1, lbfgs_steps=50), progress=False).metrics
    assert calls["n"] > 7 and m["stop_reason"] == "epochs" and m["lbfgs_steps"] == 50
    assert not [h for h in m["history"] if "lbfgs_restart_lr" in h]
    assert m["best_step"] < 0  # a state found by L-BFGS was kept


@pytest.mark.parametrize(("corrupted_chunks", "lbfgs_steps"), [(1, 50), (10_000, 100)])
def test_lbfgs_restarts_from_the_best_state_when_the_weights_go_non_finite(
    tiny_data, monkeypatch, corrupted_chunks, lbfgs_steps
) -> None:
    """A chunk of L-BFGS that leaves non-finite weights is undone (back to the best state, half the step); if it
    keeps happening the run stops with that reason, never mislabelled "time budget", and the kept net is finite."""
    real_step, chunks = torch.optim.LBFGS.step, {"n": 0}

    def corrupting_step(self, closure):
        loss = real_step(self, closure)
        chunks["n"] += 1
        if chunks["n"] <= corrupted_chunks:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(math.nan)
        return loss

    monkeypatch.setattr(torch.optim.LBFGS, "step", corrupting_step)
    result = train_value_model(_config(tiny_data, epochs=1, lbfgs_steps=lbfgs_steps), progress=False)
    m = result.metrics
    restarts = [h["lbfgs_restart_lr"] for h in m["history"] if "lbfgs_restart_lr" in h]
    params = torch.cat([p.detach().flatten() for p in result.model.network.parameters()])
    assert torch.isfinite(params).all()
    assert m["lbfgs_steps"] == lbfgs_steps  # an undone chunk counts: the work stays bounded
    if corrupted_chunks == 1:  # after the restart the configured iterations finish
        assert restarts == [0.5] and m["stop_reason"] == "epochs" and m["best_step"] < 0
    else:
        assert restarts == [0.5, 0.25, 0.125]
        # the chunk's loss was finite, its end point's weights were not: the reason says which
        assert m["stop_reason"] == f"L-BFGS non-finite weights after {4 * 25} iterations (3 restarts)"
        assert m["best_step"] == 0  # Adam's state is what is left


def test_split_weights_scale_each_split_s_points_by_hand(tmp_path) -> None:
    """split_weights {"train": 4}: the t = 0 grid's points weigh 4x the wide ones (normalised to mean 1), so the
    recorded scale s_V² is that weighted mean of ΣV²; bad weights are refused by name."""
    from training.dataset.format import load_splits
    from training.value_nets.points import case_split

    data = load_splits(REPO_DATA, "na_na", ("train", "wide"))
    cfg = TrainConfig(**{**PLAIN, "theta": "na_na", "out": str(tmp_path), "epochs": 1, "lbfgs_steps": 0,
                         "val_fraction": 0.0, "mirror": False, "arch": "branched_mirror", "splits": ("train", "wide"),
                         "split_weights": {"train": 4.0}, "drop_resolved": False})  # fmt: skip
    metrics = train_value_model(cfg, data=data, progress=False).metrics
    v2 = (data.value.astype(np.float32).astype(np.float64) ** 2).sum(-1)
    is_train = np.array([cid.split("/")[1].startswith("train_") for cid in data.case_ids])[data.case]
    w = np.where(is_train, 4.0, 1.0)
    assert 0 < is_train.mean() < 1
    assert metrics["loss_scales"]["s_v2"] == pytest.approx((v2 * w).sum() / w.sum(), rel=1e-4)
    assert case_split("mirror:a_na/agg1_012") == "agg1" and case_split("na_na/train_000") == "train"
    for bad in ({"train": 0.0}, {"train": math.inf}, {"": 2.0}):
        with pytest.raises(ValueError, match="split_weights"):
            TrainConfig(split_weights=bad)


def test_train_cli_split_weight_flag(capsys) -> None:
    args = _train_parser_defaults(["train", "--split-weight", "train=10", "agg1=0.5"])
    assert dict(args.split_weights) == {"train": 10.0, "agg1": 0.5}
    with pytest.raises(SystemExit):
        _train_parser_defaults(["train", "--split-weight", "train"])
    assert "SPLIT=W" in capsys.readouterr().err


# ------------------------------------------------------------------------ two equilibrium branches
def _two_branch_penalty(x: np.ndarray) -> np.ndarray:
    """Penalties V_free − V (M, 2) that jump at d1 = d2: the car ahead goes first and pays 1, the other 15 ∓ 2Δ.

    Branch "car 1 first" (1, 15 − 2Δ) and "car 2 first" (15 + 2Δ, 1), Δ = d1 − d2: social penalties 16 ∓ 2Δ, so
    the smaller one (the max V1 + V2 rule) is car 1 first exactly when car 1 is ahead.
    """
    delta = x[:, 0] - x[:, 2]
    first1 = np.column_stack([np.ones_like(delta), 15.0 - 2.0 * delta])
    first2 = np.column_stack([15.0 + 2.0 * delta, np.ones_like(delta)])
    return np.where((delta > 0)[:, None], first1, first2)


def _write_two_branch_dataset(directory: Path) -> None:
    from intersection_env.game import free_value as free_value_bound

    manifest = new_manifest(DEFAULT_PARAMS, {"kind": "two-branch test data"}, "test")
    t = np.linspace(0.0, 0.5, 21)  # d ≤ 30 m: short of both zones, the gate is 1
    starts = {
        "train": [(18.0 + dl, v, 18.0, v) for dl in (-3.0, -2.0, -1.0, -0.5, 0.5, 1.0, 2.0, 3.0) for v in (16.0, 20.0)],
        "test": [(18.0 + dl, 18.0, 18.0, 18.0) for dl in (-0.75, -0.25, 0.25, 0.75)],
    }
    for split, x0s in starts.items():
        for k, (d1, v1, d2, v2) in enumerate(x0s):
            x = np.column_stack([d1 + v1 * t, np.full_like(t, v1), d2 + v2 * t, np.full_like(t, v2)])
            value = free_value_bound(x, t) - _two_branch_penalty(x)
            cid = case_id("a_a", split, k)
            rel = write_case(directory, cid, t, x, np.zeros((len(t), 2, 4)), value)
            manifest["cases"][cid] = {
                "theta": "a_a",
                "split": split,
                "certified": True,
                "file": rel,
                "x0": [d1, v1, d2, v2],
            }
    write_manifest(directory, manifest)


def test_case_branches_read_who_reaches_the_zone_first_and_mirror_swaps_them(tmp_path) -> None:
    from training.value_nets.points import case_branches

    _write_two_branch_dataset(tmp_path)
    data = load_split(tmp_path, "a_a", "train")
    ahead = np.array([data.x0[k, 0] > data.x0[k, 2] for k in range(len(data.case_ids))])
    np.testing.assert_array_equal(case_branches(data), np.where(ahead, 0, 1))  # equal speeds: the car ahead
    np.testing.assert_array_equal(case_branches(mirror(data)), np.where(ahead, 1, 0))


@pytest.mark.skipif(not (REPO_DATA / "manifest.json").is_file(), reason="no data set in data/nash")
def test_case_branches_agree_with_the_solver_s_first_car_on_the_data_set() -> None:
    from training.value_nets.points import case_branches

    manifest = json.loads((REPO_DATA / "manifest.json").read_text())
    data = load_split(REPO_DATA, "a_na", "test")
    solver = np.array([manifest["cases"][c]["first"] - 1 for c in data.case_ids])
    np.testing.assert_array_equal(case_branches(data), solver)


@pytest.mark.parametrize("arch", ["branched", "branched_mirror"])
def test_branched_net_learns_a_value_that_jumps_where_the_first_car_changes(tmp_path, arch: str) -> None:
    """Two smooth branches and the max V1 + V2 selection fit a value that jumps by 14 at d1 = d2: on unseen starts
    0.25 and 0.75 m either side of the jump each test point takes its own branch, and the values are close. The
    mirror net learns both sides from the cases alone (no mirrored copies are added)."""
    _write_two_branch_dataset(tmp_path)
    test = load_split(tmp_path, "a_a", "test")
    from agents.value_net import ARCH_PRESETS

    mirror_net = ARCH_PRESETS[arch].mirror  # asked to add mirrored cases, which it must not need
    cfg = _config(
        tmp_path,
        arch=arch,
        costate_weight=0.0,
        epochs=300,
        lbfgs_steps=200,
        val_fraction=0.0,
        mirror=mirror_net,
        max_minutes=30.0,  # a safety cap only: the iteration counts end the fit, so a loaded machine fits the same
    )
    result = train_value_model(cfg, progress=False)
    model = result.model
    assert result.metrics["n_mirror_cases"] == 0
    with torch.no_grad():
        _, social = model.network.branch_values(torch.tensor(test.x), torch.tensor(test.t))
    chosen = np.where(social[:, 0].numpy() < social[:, 1].numpy(), 0, 1)
    np.testing.assert_array_equal(chosen, np.where(test.x[:, 0] > test.x[:, 2], 0, 1))
    assert accuracy(model, test.x, test.t, test.value, test.costate)["value_rel_mae"] < 0.04


def test_other_order_points_fit_their_branch_but_do_not_ask_to_be_selected(tmp_path) -> None:
    """The branch hinge relu(S_own − S_other + margin)² (by hand from the heads' social penalties) applies to the
    game's selected equilibria only; a point solved for the other order keeps its value and co-state terms, and
    the training-point accuracy compares the network with the selected points alone."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueModel, ValueNetwork
    from training.value_nets.fit import selected_accuracy
    from training.value_nets.loss import BRANCH_MARGIN, branch_fit
    from training.value_nets.points import case_branches, subset_points

    _write_two_branch_dataset(tmp_path)
    data = load_split(tmp_path, "a_a", "train")
    data = replace(data, order=np.where(np.arange(len(data.case_ids)) % 2 == 1, 3 - (case_branches(data) + 1), 0))
    batch = subset_points(data, np.arange(len(data.case_ids)), 1, None, case_branches(data))
    sel = batch["selected"].numpy()
    np.testing.assert_array_equal(sel, (data.order == 0)[data.case])
    assert sel.any() and not sel.all()
    net = ValueNetwork((1.0, 1.0), DEFAULT_PARAMS, ARCH_PRESETS["branched"], Normalisation()).double()
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in batch.items()}
    _, _, hinge = branch_fit(net, batch, create_graph=False)
    with torch.no_grad():
        _, social = net.branch_values(batch["x"], batch["t"])
    rows, own = torch.arange(len(sel)), batch["branch"]
    by_hand = torch.relu(social[rows, own] - social[rows, 1 - own] + BRANCH_MARGIN * net.arch.branch_width) ** 2
    np.testing.assert_allclose(hinge.detach().numpy(), np.where(sel, by_hand.numpy(), 0.0), rtol=1e-12)
    assert by_hand[~batch["selected"]].max() > 0  # the mask, not the hinge, zeroes them
    model = ValueModel("a_a", net.float())
    only = {k: v[batch["selected"]] for k, v in batch.items()}
    got = selected_accuracy(model, {k: (v.float() if v.is_floating_point() else v) for k, v in batch.items()})
    assert got["n_points"] == int(sel.sum())
    want = accuracy(
        model, only["x"].float().numpy(), only["t"].float().numpy(), only["value"].numpy(), only["costate"].numpy()
    )
    assert got["value_rel_mae"] == pytest.approx(want["value_rel_mae"], rel=1e-6)


def test_visited_targets_verdict_at_its_edges() -> None:
    """value ≤ 5 %, Q ≥ 95 %, x0 ≤ 3 %: met at the edges, missed just past any one of them or on a NaN."""
    from training.value_nets.accuracy import meets_visited_targets

    edge = {"visited_value_rel_mae": 0.05, "visited_q_agreement": 0.95, "x0_value_rel_mae": 0.03}
    assert meets_visited_targets(edge)
    for key, bad in (("visited_value_rel_mae", 0.0501), ("visited_q_agreement", 0.9499), ("x0_value_rel_mae", 0.031)):
        assert not meets_visited_targets(edge | {key: bad}), key
        assert not meets_visited_targets(edge | {key: math.nan}), key
