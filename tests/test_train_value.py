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
from training.value_nets.report import accuracy, closed_loop_report, value_report
from training.value_nets.train import DEFAULT_OUT, TrainConfig, mirror, split_cases, train_value_model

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
    # t ≤ 0.5 s keeps every car short of the zone exit (d ≤ 30 m < 38.75 m), where the default
    # architecture's learnt part is switched off by construction (there V̂ is the free value)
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


def _config(data: Path, **kw) -> TrainConfig:
    base = {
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
    with pytest.raises(ValueError, match=r"accepted: paper, default, bounded, branched, branched_mirror$"):
        TrainConfig(arch="big")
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
    ]
    assert main([*argv, "--arch", "paper", "--seed", "2", "--no-progress"]) == 0
    side = json.loads((out / "a_a.json").read_text())
    assert side["train_config"]["arch"] == "paper" and side["train_config"]["seed"] == 2
    assert side["arch"]["gating"] == "any" and side["arch"]["hidden"] == 8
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
    assert set(report["a_a"]) == test_keys | visited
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
# 96.5–100 % (the target is 95 %); fresh x0 0.1–0.9 %; docs/value_networks.md).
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
        # 30 % on a_a's test split (docs/nash.md), and the gradient files of the test split are committed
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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shipped_models_were_trained_with_the_documented_settings(seed) -> None:
    """Every shipped file's saved TrainConfig is the default one with SHIPPED_SETTINGS (what the docs say)."""
    from dataclasses import asdict

    from agents.value_net import seed_model_dir
    from training.value_nets.train import SHIPPED_OVERRIDES, SHIPPED_SETTINGS, SHIPPED_TWINS

    for theta in THETA_PAIRS:
        model = load_value_model(theta, directory=seed_model_dir(seed))
        saved = model.metadata["train_config"]
        trained = SHIPPED_TWINS.get(theta, theta)  # a twin carries the config of the run that made it
        assert model.metadata.get("swap_of") == (trained if theta in SHIPPED_TWINS else None), theta
        assert model.arch.swapped == (theta in SHIPPED_TWINS), theta
        settings = {**SHIPPED_SETTINGS, **SHIPPED_OVERRIDES.get(trained, {}), "seed": seed}
        expected = asdict(TrainConfig(theta=trained, **settings))
        default = asdict(TrainConfig(theta=theta))  # fields added after a model was made had their default then
        saved = {**default, **saved}
        saved = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}  # JSON lists
        differ = {k: (saved[k], v) for k, v in expected.items() if k not in ("data", "out") and saved[k] != v}
        assert not differ, (theta, differ)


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
    batch = run_scenarios(scenarios, ZeroValues(), observation_dtype=np.float64)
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
        run_scenarios([Scenario(tuple(x0[0]), theta=("a", "na"), empathy=("e", "complete"))], ZeroValues())
    with pytest.raises(ValueError, match=r"lacks theta pair.*'a_a'"):
        run_scenarios([Scenario(tuple(x0[0]), theta=("a", "a"), empathy=("complete", "complete"))], ZeroValues())


def test_closed_loop_report_on_tiny_data(tiny_data, trained, tmp_path, capsys) -> None:
    trained.model.save(tmp_path / "a_a.pt")
    report = closed_loop_report(tiny_data, tmp_path, ("a_a",))["a_a"]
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
    assert main(["closed-loop", "--data", str(tiny_data), "--models", str(tmp_path), "--theta", "a,a", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)["a_a"]  # strict JSON: NaN is null
    assert printed["n_cases"] == 2 and printed["replay_within_tolerance"] is None
    assert set(printed) == set(report.to_dict()) and set(printed["cases"][0]) == set(report.to_dict()["cases"][0])
    args = ["closed-loop", "--data", str(tiny_data), "--models", str(tmp_path), "--theta", "a_a", "--dt", "0.1"]
    assert main(args) == 0
    assert "every 0.1 s" in capsys.readouterr().out
    assert main([*args[:-1], "0.07"]) == 2
    assert "whole multiple of dt" in capsys.readouterr().err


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
    """Where the learnt part is gated off the loss does not depend on the weights: same gradient without them."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.train import _drop_resolved, _loss

    rng = np.random.default_rng(0)
    n = 400
    x = rng.uniform([15.0, 10.0, 15.0, 10.0], [70.0, 25.0, 70.0, 25.0], size=(n, 4))
    batch = {
        "x": torch.tensor(x, dtype=torch.float64),
        "t": torch.tensor(rng.uniform(0.0, 3.0, n)),
        "value": torch.tensor(rng.normal(-20.0, 5.0, (n, 2))),
        "costate": torch.tensor(rng.normal(0.0, 3.0, (n, 2, 4))),
    }
    kept = _drop_resolved(batch, DEFAULT_PARAMS, ARCH_PRESETS["default"])
    assert 0 < kept["t"].shape[0] < n
    # by hand: kept iff both cars are short of the exit by more than ln(1e6)/γ ≈ 1.4 m (or both nearly so)
    d = x[:, 0::2]
    gate = np.prod(1.0 / (1.0 + np.exp(10.0 * (d - DEFAULT_PARAMS.zone_exit))), axis=1)
    assert kept["t"].shape[0] == int((gate >= 1e-6).sum())
    net = ValueNetwork((1.0, 1.0), DEFAULT_PARAMS, ARCH_PRESETS["default"], Normalisation()).double()

    def grad(b: dict, scale: float) -> torch.Tensor:
        net.zero_grad()
        (scale * _loss(net, b, 400.0, 5000.0, 1.0, create_graph=True)[0]).backward()
        return torch.cat([p.grad.flatten() for p in net.parameters()])

    g_all = grad(batch, 1.0)
    g_kept = grad(kept, kept["t"].shape[0] / n)
    torch.testing.assert_close(g_kept, g_all, rtol=1e-5, atol=1e-8 * float(g_all.abs().max()))


def test_time_stride_keeps_every_nth_point_of_each_case(tiny_data) -> None:
    from training.value_nets.train import _subset

    data = load_split(tiny_data, "a_a", "train")
    cases = np.array([0, 3, 5])
    sub = _subset(data, cases, stride=4)
    want = np.concatenate([data.x[data.case == k][::4] for k in cases])
    np.testing.assert_array_equal(sub["x"].numpy(), want)
    with pytest.raises(ValueError, match="time_stride"):
        TrainConfig(time_stride=0)


def test_own_costate_weight_scales_only_the_control_components() -> None:
    """Loss with own weight W = the plain loss + (W − 1)·C·mean Σᵢ (∂V̂ᵢ/∂vᵢ − λᵢ[vᵢ])² / s_λ², by hand in numpy."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.train import _loss

    rng = np.random.default_rng(3)
    n = 50
    x = rng.uniform([15.0, 15.0, 15.0, 15.0], [30.0, 21.0, 30.0, 21.0], size=(n, 4))
    batch = {
        "x": torch.tensor(x),
        "t": torch.tensor(rng.uniform(0.0, 3.0, n)),
        "value": torch.tensor(rng.normal(-20.0, 5.0, (n, 2))),
        "costate": torch.tensor(rng.normal(0.0, 3.0, (n, 2, 4))),
    }
    net = ValueNetwork((1.0, 5.0), DEFAULT_PARAMS, ARCH_PRESETS["default"], Normalisation()).double()
    plain, lv, ll = (float(a.detach()) for a in _loss(net, batch, 400.0, 5000.0, 0.1, create_graph=False))
    weighted, lv5, _ = (float(a.detach()) for a in _loss(net, batch, 400.0, 5000.0, 0.1, False, own_weight=5.0))
    _, lam = net.value_and_costate(batch["x"], batch["t"])
    err = (lam.detach().numpy() - batch["costate"].numpy()) ** 2
    own = (err[:, 0, 1] + err[:, 1, 3]).mean() / 5000.0
    assert lv5 == pytest.approx(lv) and plain == pytest.approx(lv + 0.1 * ll)
    assert weighted == pytest.approx(plain + 4.0 * 0.1 * own, rel=1e-10)
    with pytest.raises(ValueError, match="own_costate_weight"):
        TrainConfig(own_costate_weight=0.0)


def test_point_weights_scale_each_point_s_errors_by_hand() -> None:
    """With per-point weights w the loss is mean(w·‖V̂ − V‖²)/s_V² + C·mean(w·‖∇V̂ − λ‖²)/s_λ², by hand in numpy."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueNetwork
    from training.value_nets.train import _loss

    rng = np.random.default_rng(4)
    n = 40
    batch = {
        "x": torch.tensor(rng.uniform([15.0, 15.0, 15.0, 15.0], [30.0, 21.0, 30.0, 21.0], size=(n, 4))),
        "t": torch.tensor(rng.uniform(0.0, 3.0, n)),
        "value": torch.tensor(rng.normal(-20.0, 5.0, (n, 2))),
        "costate": torch.tensor(rng.normal(0.0, 3.0, (n, 2, 4))),
    }
    w = rng.uniform(0.1, 3.0, n)
    net = ValueNetwork((1.0, 5.0), DEFAULT_PARAMS, ARCH_PRESETS["bounded"], Normalisation()).double()
    total, lv, ll = (float(a.detach()) for a in _loss(net, {**batch, "w": torch.tensor(w)}, 400.0, 5000.0, 0.1, False))
    v, lam = (a.detach().numpy() for a in net.value_and_costate(batch["x"], batch["t"]))
    ev = ((v - batch["value"].numpy()) ** 2).sum(-1)
    el = ((lam - batch["costate"].numpy()) ** 2).sum((-1, -2))
    assert lv == pytest.approx((w * ev).mean() / 400.0, rel=1e-12)
    assert ll == pytest.approx((w * el).mean() / 5000.0, rel=1e-12)
    assert total == pytest.approx(lv + 0.1 * ll, rel=1e-12)


@pytest.mark.parametrize("power", [0.5, 1.0])
def test_case_balance_weights_each_case_by_its_value_scale(tmp_path, power) -> None:
    """case_balance p: the recorded scale s_V² is the w-weighted mean of ΣV², w ∝ (m_c + median m)^-p by case."""
    from training.dataset.format import load_split

    data = load_split(REPO_DATA, "na_na", "train")
    cfg = TrainConfig(theta="na_na", out=str(tmp_path), epochs=1, lbfgs_steps=0, val_fraction=0.0, mirror=False,
                      case_balance=power, drop_resolved=False)  # fmt: skip
    metrics = train_value_model(cfg, data=data, progress=False).metrics
    v2 = (data.value.astype(np.float32).astype(np.float64) ** 2).sum(-1)
    m_case = np.array([v2[data.case == c].mean() for c in range(len(data.case_ids))])
    w = (m_case[data.case] + np.median(m_case[data.case])) ** -power
    w /= w.mean()
    assert metrics["loss_scales"]["s_v2"] == pytest.approx((v2 * w).mean(), rel=1e-4)
    plain = train_value_model(TrainConfig(**{**cfg.__dict__, "case_balance": 0.0}), data=data, progress=False)
    assert plain.metrics["loss_scales"]["s_v2"] == pytest.approx(v2.mean(), rel=1e-4)


def test_split_balance_weighs_each_split_by_its_mean_square_value(tmp_path) -> None:
    """split_balance q: every point of split s weighs w_s·(m_s)^-q, m_s the split's mean ΣV² (by hand, two splits
    of the shipped data set), normalised to mean 1; s_V² is the weighted mean of ΣV²."""
    from training.dataset.format import load_splits
    from training.value_nets.train import balanced_split_weights

    data = load_splits(REPO_DATA, "a_na", ["train", "test"])
    names = np.array([c.rsplit("/", 1)[-1].rsplit("_", 1)[0] for c in data.case_ids])[data.case]
    v2 = (data.value.astype(np.float32).astype(np.float64) ** 2).sum(-1)
    m = {s: v2[names == s].mean() for s in ("train", "test")}
    assert m["test"] != pytest.approx(m["train"], rel=0.05)  # two different scales
    every = np.arange(len(data.case_ids))
    got = balanced_split_weights(data, every, {"train": 3.0}, 1.0)
    low = min(m.values())
    assert got == pytest.approx({"train": 3.0 * low / m["train"], "test": low / m["test"]}, rel=1e-9)
    assert balanced_split_weights(data, every, {"train": 3.0}, 0.0) == {"train": 3.0}
    cfg = TrainConfig(theta="a_na", out=str(tmp_path), epochs=1, lbfgs_steps=0, val_fraction=0.0, mirror=False,
                      split_balance=1.0, split_weights={"train": 3.0}, drop_resolved=False)  # fmt: skip
    metrics = train_value_model(cfg, data=data, progress=False).metrics
    w = np.where(names == "train", 3.0 / m["train"], 1.0 / m["test"])
    assert metrics["loss_scales"]["s_v2"] == pytest.approx((v2 * w).mean() / w.mean(), rel=1e-4)
    with pytest.raises(ValueError, match="split_balance must be a finite number >= 0"):
        TrainConfig(split_balance=-1.0)


def _train_parser_defaults(argv: list[str]):
    import argparse

    from training.value_nets.train import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_default_output_is_outside_the_package(tmp_path, monkeypatch) -> None:
    """`train` without --out writes under the current directory, never into the shipped agents/models."""
    monkeypatch.chdir(tmp_path)
    out = Path(_train_parser_defaults(["train"]).out).resolve()
    assert out == (tmp_path / DEFAULT_OUT).resolve() and TrainConfig().out == DEFAULT_OUT
    assert MODEL_DIR.resolve() not in (out, *out.parents) and MODEL_DIR.parent.resolve() not in (out, *out.parents)


def test_train_refuses_to_replace_an_existing_model_before_training(tiny_data, trained, tmp_path, capsys) -> None:
    """A model already in --out is kept unless --force; the refusal comes before any θ pair is trained."""
    out = tmp_path / "models"
    trained.model.save(out / "na_na.pt")
    before = (out / "na_na.pt").read_bytes()
    quick = ["--data", str(tiny_data), "--out", str(out), "--epochs", "3", "--lbfgs-steps", "0", "--hidden", "8"]
    argv = ["train", "--theta", "a_a", "--theta", "na_na", *quick, "--no-mirror", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(out / "na_na.pt") in err and "--force" in err
    assert (out / "na_na.pt").read_bytes() == before and not (out / "a_a.pt").exists()  # nothing trained
    with pytest.raises(FileExistsError, match=r"na_na\.pt"):
        from training.value_nets.train import run_train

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
    from training.value_nets.train import run_train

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
    assert "swap_twin needs a θ pair with θ1 ≠ θ2" in capsys.readouterr().err


def test_train_cli_theta_spellings_and_bad_theta(tmp_path, capsys) -> None:
    assert main(["train", "--theta", "aggressive", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --theta") and "a_a, a_na, na_a, na_na" in err and "\n" not in err
    assert main(["value-report", "--theta", "7,7", "--models", str(tmp_path)]) == 2
    assert "--theta" in capsys.readouterr().err
    from training.value_nets.report import theta_names

    assert theta_names(["a,na", (5, 5), "a_na"]) == ("a_na", "na_na")


# ------------------------------------------------------------------ bounded default, HJI, splits
def _torch_free_value(params):
    """intersection_env.game's free value on torch tensors (the formula the bounded architecture evaluates)."""
    from intersection_env.game import free_value_core

    return lambda x, t: free_value_core(x[:, 0::2], x[:, 1::2], (params.horizon - t)[:, None], params, torch.clamp)


def test_new_training_defaults_to_the_bounded_arch_within_ten_minutes() -> None:
    config = TrainConfig()
    assert config.arch == "bounded" and config.arch_config().bounded
    assert config.max_minutes <= 10 and config.splits == ("train",) and config.hji_weight == 0.0


def test_trained_bounded_net_never_exceeds_the_free_value(trained) -> None:
    from intersection_env.game import free_value as free_value_bound

    assert trained.model.arch.bounded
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


def test_hji_residual_of_the_exact_free_value_is_zero_without_collision_term() -> None:
    """With b = 0 the solo optimum is the value of the game, so it solves HJI; a perturbed value does not."""
    from training.value_nets.train import collocation_points, hji_residual

    solo = replace(DEFAULT_PARAMS, collision_weight=0.0)
    x, t = collocation_points(2000, torch.Generator().manual_seed(0), solo)
    x, t = x.double(), t.double()
    tau = solo.horizon - t
    clipped = ((x[:, 1::2] - solo.v_ref).abs() / (1.0 + tau[:, None]) > solo.u_max).any(-1)  # u < u_min = −5
    fv = _torch_free_value(solo)
    r = hji_residual(fv, x, t, (1.0, 5.0), solo)
    assert r.shape == (2000, 2) and (~clipped).sum() > 1000
    assert r[~clipped].abs().max() < 1e-8
    assert r.abs().max() < 1e-8  # the clipped constant control is optimal too (λ[v] is constant along the path)
    bumped = hji_residual(lambda a, b: fv(a, b) + 0.5 * torch.sin(a[:, 0::2] / 5.0), x, t, (1.0, 5.0), solo)
    assert bumped.abs().max() > 0.5


def test_hji_residual_carries_minus_b_times_the_collision_term() -> None:
    """With the collision term on, the free value's residual is exactly −b·C(x; θ) (rewards.collision_term)."""
    from intersection_env.rewards import collision_term
    from training.value_nets.train import collocation_points, hji_residual

    x, t = collocation_points(500, torch.Generator().manual_seed(1))
    x, t = x.double(), t.double()
    r = hji_residual(_torch_free_value(DEFAULT_PARAMS), x, t, (1.0, 5.0), DEFAULT_PARAMS)
    bc = DEFAULT_PARAMS.collision_weight * collision_term(x.numpy(), np.array([1.0, 5.0]))
    assert bc.max() > 1000.0  # the points reach into both danger zones
    np.testing.assert_allclose(r.detach().numpy(), -np.stack([bc, bc], -1), rtol=0, atol=1e-8)


def test_collocation_points_are_seeded_and_span_the_domain() -> None:
    from training.value_nets.train import collocation_points

    a = collocation_points(4000, torch.Generator().manual_seed(7))
    b = collocation_points(4000, torch.Generator().manual_seed(7))
    c = collocation_points(4000, torch.Generator().manual_seed(8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], c[0])
    x, t = a
    for k, (lo, hi) in enumerate([(15.0, 43.75), (15.0, 25.0)] * 2):
        assert lo <= float(x[:, k].min()) < lo + 0.1 and hi - 0.1 < float(x[:, k].max()) <= hi
    assert float(t.min()) < 0.01 and float(t.max()) > DEFAULT_PARAMS.horizon - 0.01


def test_hji_term_lowers_the_residual_and_is_seeded(tiny_data) -> None:
    """Training with W > 0 reaches a smaller collocation residual than without; the same seed gives the same net."""
    from training.value_nets.train import _HJITerm

    cfg = _config(tiny_data, epochs=60, lbfgs_steps=0, collocation=256)
    plain = train_value_model(cfg, progress=False).model.network
    hji_cfg = replace(cfg, hji_weight=10.0)
    with_hji = train_value_model(hji_cfg, progress=False)
    term = _HJITerm(hji_cfg, DEFAULT_PARAMS, 1.0)
    assert float(term(with_hji.model.network, False).detach()) < float(term(plain, False).detach())
    assert "hji_loss" in with_hji.metrics["history"][-1]
    again = train_value_model(hji_cfg, progress=False).model.network
    for wa, wb in zip(with_hji.model.network.parameters(), again.parameters(), strict=True):
        assert torch.equal(wa, wb)


def test_multi_split_training_concatenates_splits(tiny_data) -> None:
    from training.value_nets.train import load_training_data

    both = load_training_data(str(tiny_data), "a_a", ("train", "test"), DEFAULT_PARAMS)
    train, test = load_split(tiny_data, "a_a", "train"), load_split(tiny_data, "a_a", "test")
    assert len(both.case_ids) == len(train.case_ids) + len(test.case_ids)
    assert len(both.t) == len(train.t) + len(test.t)
    result = train_value_model(_config(tiny_data, splits=("train", "test"), epochs=5, lbfgs_steps=0), progress=False)
    assert result.metrics["n_train_cases"] + result.metrics["n_val_cases"] == 38
    with pytest.raises(ValueError, match="no certified cases for theta=a_a, split=nope"):
        train_value_model(_config(tiny_data, splits=("train", "nope"), epochs=5), progress=False)


def test_cli_passes_splits_hji_and_seed_and_refuses_a_bad_split(tiny_data, tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    argv = ["train", "--theta", "a_a", "--data", str(tiny_data), "--out", str(out), "--epochs", "3"]
    argv += ["--lbfgs-steps", "0", "--hidden", "8", "--no-progress", "--no-mirror"]
    assert main([*argv, "--splits", "train", "test", "--hji-weight", "0.5", "--collocation", "64", "--seed", "3"]) == 0
    saved = json.loads((out / "a_a.json").read_text())
    cfg = saved["train_config"]
    assert cfg["splits"] == ["train", "test"] and cfg["hji_weight"] == 0.5 and cfg["collocation"] == 64
    assert cfg["seed"] == 3 and cfg["arch"] == "bounded" and saved["arch"]["bounded"] is True
    assert saved["metrics"]["n_train_cases"] + saved["metrics"]["n_val_cases"] == 38
    assert "hji_loss" in saved["metrics"]["history"][0]
    capsys.readouterr()
    assert main([*argv, "--force", "--splits", "train", "bogus"]) == 2
    assert "split=bogus" in capsys.readouterr().err


def test_lbfgs_line_search_steps_over_a_non_finite_loss(tiny_data, monkeypatch) -> None:
    """Trial points whose loss is not finite are reported to the line search as a huge loss without slope: the
    run goes on with finite weights, and L-BFGS still improves on Adam's state."""
    import training.value_nets.train as tv

    real, calls = tv._loss, {"n": 0}

    def poisoned(net, batch, s_v2, s_l2, c, create_graph, *rest):
        out = real(net, batch, s_v2, s_l2, c, create_graph, *rest)
        if create_graph:  # training calls (Adam's and L-BFGS's closure); validation passes False
            calls["n"] += 1
            if calls["n"] in (3, 4, 7):  # call 1 is the one Adam step; 2 is L-BFGS's first evaluation
                return (out[0] * math.nan, *out[1:])
        return out

    monkeypatch.setattr(tv, "_loss", poisoned)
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
    from training.value_nets.train import case_split

    data = load_splits(REPO_DATA, "na_na", ("train", "wide"))
    cfg = TrainConfig(theta="na_na", out=str(tmp_path), epochs=1, lbfgs_steps=0, val_fraction=0.0, mirror=False,
                      splits=("train", "wide"), split_weights={"train": 4.0}, drop_resolved=False)  # fmt: skip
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
    from training.value_nets.train import case_branches

    _write_two_branch_dataset(tmp_path)
    data = load_split(tmp_path, "a_a", "train")
    ahead = np.array([data.x0[k, 0] > data.x0[k, 2] for k in range(len(data.case_ids))])
    np.testing.assert_array_equal(case_branches(data), np.where(ahead, 0, 1))  # equal speeds: the car ahead
    np.testing.assert_array_equal(case_branches(mirror(data)), np.where(ahead, 1, 0))


@pytest.mark.skipif(not (REPO_DATA / "manifest.json").is_file(), reason="no data set in data/nash")
def test_case_branches_agree_with_the_solver_s_first_car_on_the_data_set() -> None:
    from training.value_nets.train import case_branches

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
        tmp_path, arch=arch, costate_weight=0.0, epochs=300, lbfgs_steps=200, val_fraction=0.0, mirror=mirror_net
    )
    result = train_value_model(cfg, progress=False)
    model = result.model
    assert result.metrics["n_mirror_cases"] == 0
    with torch.no_grad():
        _, social = model.network.branch_values(torch.tensor(test.x), torch.tensor(test.t))
    chosen = np.where(social[:, 0].numpy() < social[:, 1].numpy(), 0, 1)
    np.testing.assert_array_equal(chosen, np.where(test.x[:, 0] > test.x[:, 2], 0, 1))
    assert accuracy(model, test.x, test.t, test.value, test.costate)["value_rel_mae"] < 0.04


def test_weight_decay_adds_lambda_times_the_squared_weight_matrices_and_refuses_bad_values() -> None:
    from training.value_nets.train import weight_penalty

    net = load_value_model("a_na").network
    by_hand = sum(float(np.sum(v.numpy().astype(np.float64) ** 2)) for k, v in net.state_dict().items()
                  if k.startswith("weights."))  # fmt: skip
    assert by_hand > 0 and any(k.startswith("biases.") for k in net.state_dict())  # biases are left out
    np.testing.assert_allclose(float(weight_penalty(net, 3e-8)), 3e-8 * by_hand, rtol=1e-5)
    assert weight_penalty(net, 0.0) == 0.0
    penalty = weight_penalty(net, 1.0)
    penalty.backward()  # its gradient is 2 λ w on every weight matrix
    for w in net.weights:
        np.testing.assert_allclose(w.grad.numpy(), 2.0 * w.detach().numpy(), rtol=1e-6)
    for bad in (-1e-6, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="weight_decay"):
            TrainConfig(theta="a_na", weight_decay=bad)


def test_other_order_points_fit_their_branch_but_do_not_ask_to_be_selected(tmp_path) -> None:
    """The branch hinge relu(S_own − S_other + margin)² (by hand from the heads' social penalties) applies to the
    game's selected equilibria only; a point solved for the other order keeps its value and co-state terms, and
    the training-point accuracy compares the network with the selected points alone."""
    from agents.value_net import ARCH_PRESETS, Normalisation, ValueModel, ValueNetwork
    from training.value_nets.train import BRANCH_MARGIN, _accuracy_tensors, _branch_fit, _subset, case_branches

    _write_two_branch_dataset(tmp_path)
    data = load_split(tmp_path, "a_a", "train")
    data = replace(data, order=np.where(np.arange(len(data.case_ids)) % 2 == 1, 3 - (case_branches(data) + 1), 0))
    batch = _subset(data, np.arange(len(data.case_ids)), 1, None, case_branches(data))
    sel = batch["selected"].numpy()
    np.testing.assert_array_equal(sel, (data.order == 0)[data.case])
    assert sel.any() and not sel.all()
    net = ValueNetwork((1.0, 1.0), DEFAULT_PARAMS, ARCH_PRESETS["branched"], Normalisation()).double()
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in batch.items()}
    _, _, hinge = _branch_fit(net, batch, create_graph=False)
    with torch.no_grad():
        _, social = net.branch_values(batch["x"], batch["t"])
    rows, own = torch.arange(len(sel)), batch["branch"]
    by_hand = torch.relu(social[rows, own] - social[rows, 1 - own] + BRANCH_MARGIN * net.arch.branch_width) ** 2
    np.testing.assert_allclose(hinge.detach().numpy(), np.where(sel, by_hand.numpy(), 0.0), rtol=1e-12)
    assert by_hand[~batch["selected"]].max() > 0  # the mask, not the hinge, zeroes them
    model = ValueModel("a_a", net.float())
    only = {k: v[batch["selected"]] for k, v in batch.items()}
    got = _accuracy_tensors(model, {k: (v.float() if v.is_floating_point() else v) for k, v in batch.items()})
    assert got["n_points"] == int(sel.sum())
    want = accuracy(
        model, only["x"].float().numpy(), only["t"].float().numpy(), only["value"].numpy(), only["costate"].numpy()
    )
    assert got["value_rel_mae"] == pytest.approx(want["value_rel_mae"], rel=1e-6)


def test_visited_targets_verdict_at_its_edges() -> None:
    """value ≤ 5 %, Q ≥ 95 %, x0 ≤ 3 %: met at the edges, missed just past any one of them or on a NaN."""
    from training.value_nets.report import meets_visited_targets

    edge = {"visited_value_rel_mae": 0.05, "visited_q_agreement": 0.95, "x0_value_rel_mae": 0.03}
    assert meets_visited_targets(edge)
    for key, bad in (("visited_value_rel_mae", 0.0501), ("visited_q_agreement", 0.9499), ("x0_value_rel_mae", 0.031)):
        assert not meets_visited_targets(edge | {key: bad}), key
        assert not meets_visited_targets(edge | {key: math.nan}), key
