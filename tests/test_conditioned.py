"""The θ-conditioned co-state network: its features against the per-pair network's, its set, its training points."""

import numpy as np
import pytest
import torch
from random_nets import random_biases, random_states

from agents.costate_net import (
    ConditionedCostateSet,
    CostateModelSet,
    CostateNetwork,
    load_conditioned_costate_model,
)
from intersection_env.game import swap_state
from intersection_env.params import DEFAULT_PARAMS as P
from intersection_env.params import theta_pair
from training.dataset.format import default_data_dir, load_splits


@pytest.mark.parametrize("theta", [(2.0, 3.0), (1.0, 5.0), (4.5, 1.5)])
def test_with_its_theta_inputs_switched_off_the_conditioned_network_is_the_per_pair_network(theta):
    """Same weights on the 11 shared inputs and zero weight on θ: the zone entries computed per point from θ must be
    the per-pair network's buffers, so both give the same co-states."""
    per = random_biases(CostateNetwork(theta, generator=torch.Generator().manual_seed(3)), 4)
    cond = CostateNetwork(None).double()
    with torch.no_grad():
        for wc, wp in zip(cond.weights, per.weights, strict=True):
            if wc.shape[0] == 13:
                wc.zero_()
                wc[:11] = wp
            else:
                wc.copy_(wp)
        for bc, bp in zip(cond.biases, per.biases, strict=True):
            bc.copy_(bp)
    x, t = random_states(50, 0)
    xt, tt = torch.as_tensor(x), torch.as_tensor(t)
    with torch.no_grad():
        want = per(xt, tt).numpy()
        got = cond(xt, tt, torch.tensor(theta, dtype=torch.float64).expand(50, 2)).numpy()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        # and θ does enter once its weights are not zero
        cond.weights[0][11].fill_(0.3)
        cond.weights[0][12].fill_(-0.7)
        assert not np.allclose(cond(xt, tt, torch.tensor(theta, dtype=torch.float64).expand(50, 2)).numpy(), want)


def test_the_set_is_the_torch_network_per_pair_in_the_order_given_and_round_trips(tmp_path):
    net = random_biases(CostateNetwork(None, generator=torch.Generator().manual_seed(1)), 2)
    pairs = ["a_a", "2_3", "4.5_1.5"]
    cs = ConditionedCostateSet(net, pairs)
    x, t = random_states(20, 1)
    out = cs.costates(np.broadcast_to(x, (3, 20, 4)), np.broadcast_to(t, (3, 20)))
    for k, name in enumerate(pairs):
        with torch.no_grad():
            th = torch.tensor(theta_pair(name), dtype=torch.float64).expand(20, 2)
            ref = net(torch.as_tensor(x), torch.as_tensor(t), th).numpy()
        np.testing.assert_allclose(out[k], ref, rtol=1e-5, atol=1e-5)  # the set evaluates in float32, as trained
    net.float().save(tmp_path / "conditioned.pt", {"note": "test"})
    again = load_conditioned_costate_model(tmp_path, ["2,3"])
    assert again.theta_pairs == ("2_3",) and again.metadata["note"] == "test"
    np.testing.assert_allclose(
        again.costates(x[None], t[None])[0], ConditionedCostateSet(net.float(), ["2_3"]).costates(x[None], t[None])[0]
    )
    # a per-pair file is not a conditioned network, and a conditioned one needs θ per point
    CostateNetwork((1.0, 1.0)).save(tmp_path / "a_a.pt")
    with pytest.raises(ValueError, match="not a θ-conditioned one"):
        load_conditioned_costate_model(tmp_path / "a_a.pt")
    with pytest.raises(ValueError, match="needs theta"):
        net(torch.zeros(1, 4), torch.zeros(1))
    with pytest.raises(ValueError, match="ConditionedCostateSet"):
        CostateModelSet([("a_a", net)])
    with pytest.raises(FileNotFoundError, match="train-conditioned"):
        load_conditioned_costate_model(tmp_path / "none")


def test_lattice_points_hold_each_pair_and_its_mirror_image_and_keep_validation_cases_out():
    from training.value_nets.conditioned import ConditionedTrainConfig, lattice_points

    config = ConditionedTrainConfig(data=str(default_data_dir()), splits=("train",), time_stride=50, seed=3)
    train, val, counts = lattice_points(config)
    assert counts["theta_pairs"] == ["a_a", "a_na", "na_a", "na_na"] and counts["pairs"] == 4
    data = load_splits(default_data_dir(), "a_na", ["train"])
    # the points of a_na (θ = (1, 5)) and, with θ = (5, 1), their mirror images
    direct = (train["theta"] == torch.tensor([1.0, 5.0])).all(-1)
    image = (train["theta"] == torch.tensor([5.0, 1.0])).all(-1)

    def keys(a):
        return {tuple(r) for r in np.round(np.asarray(a, dtype=np.float64), 3).tolist()}

    xs = keys(train["x"][direct].numpy())
    assert xs & keys(swap_state(train["x"][image].numpy()))  # a_na's points come back cars swapped, as na_a points
    assert xs <= keys(data.x) | keys(swap_state(load_splits(default_data_dir(), "na_a", ["train"]).x))
    # validation cases: no training point shares a validation point's state and θ
    vkeys = keys(torch.cat([val["x"], val["theta"]], -1).numpy())
    tkeys = keys(torch.cat([train["x"], train["theta"]], -1).numpy())
    assert vkeys and not vkeys & tkeys
    assert counts["val_cases"] > 0 and counts["mirror_cases"] == counts["train_cases"]
    with pytest.raises(ValueError, match="not test"):
        ConditionedTrainConfig(splits=("train", "test"))


def test_train_conditioned_is_reproducible_and_its_report_runs(tmp_path, capsys):
    from training.__main__ import main

    args = ["train-conditioned", "--data", str(default_data_dir()), "--splits", "train", "--steps", "20"]
    args += ["--hidden", "8", "--time-stride", "30", "--threads", "1", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = load_conditioned_costate_model(tmp_path / "a"), load_conditioned_costate_model(tmp_path / "b")
    for wa, wb in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert main([*args, "--out", str(tmp_path / "a")]) == 2 and "--force" in capsys.readouterr().err
    lattice = tmp_path / "lattice"
    assert main(["generate", "--out", str(lattice), "--theta", "1.5,3.5", "--split", "test", "--limit", "2"]) == 0
    capsys.readouterr()
    assert main(["conditioned-report", "--model", str(tmp_path / "a"), "--lattice", str(lattice), "--json"]) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    assert list(report["held_out"]) == ["1.5_3.5"] and report["held_out"]["1.5_3.5"]["test_n"] > 0
    assert set(report["paper"]) == {"a_a", "a_na", "na_a", "na_na"}


def test_costate_play_is_the_rollout_engine_with_complete_information():
    """A second implementation of complete-information "costate" play (a plain loop over the game's step) against
    the rollout engine's, on the shipped per-pair networks."""
    from agents.costate_net import load_costate_models
    from agents.rollout import Scenario, run_scenarios
    from training.value_nets.conditioned import costate_play

    cs = load_costate_models()
    x0 = load_splits(default_data_dir(), "a_na", ["test"]).x0[::7]
    states, returns = costate_play(cs, x0, "a_na")
    scenarios = [Scenario(tuple(x), theta=("a", "na"), empathy=("complete", "complete")) for x in x0]
    batch = run_scenarios(scenarios, params=P, observation_dtype=np.float64, decision_rule="costate", costate_set=cs)
    np.testing.assert_allclose(states, batch.states, rtol=0, atol=1e-6)
    np.testing.assert_allclose(returns["sampled"], batch.values, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(returns["integrated"], batch.values_integrated, rtol=1e-8, atol=1e-6)


def test_three_shipped_seeds_of_the_conditioned_network_load_and_differ():
    """Seeds 0, 1, 2 ship (agents/costate_models[/seedK]/conditioned.pt); each is its own training run."""
    x = np.array([[[17.0, 18.0, 18.0, 18.0]]])
    t = np.zeros((1, 1))
    outs = []
    for seed in (0, 1, 2):
        cs = load_conditioned_costate_model(theta_pairs=["2_3"], seed=seed)
        assert cs.metadata["train_config"]["seed"] == seed
        outs.append(cs.costates(x, t)[0, 0])
    assert not np.allclose(outs[0], outs[1]) and not np.allclose(outs[1], outs[2])
    np.testing.assert_allclose(outs[0], outs[1], rtol=0.5)  # the same function, learned three times


@pytest.mark.parametrize("kind", ["costate", "value"])
def test_the_shipped_conditioned_networks_are_the_default_recipe(kind):
    """Every shipped seed of both θ-conditioned networks is `train-conditioned[-value] --seed K` with the defaults:
    the recipe the docs give is the one that made the files (data and output paths aside)."""
    import json
    from dataclasses import asdict

    from agents.value_net import load_conditioned_value_model
    from training.value_nets.conditioned import ConditionedTrainConfig
    from training.value_nets.conditioned_value import ConditionedValueTrainConfig

    load, config = {
        "costate": (load_conditioned_costate_model, ConditionedTrainConfig),
        "value": (load_conditioned_value_model, ConditionedValueTrainConfig),
    }[kind]
    for seed in (0, 1, 2):
        shipped = dict(load(theta_pairs=["2_3"], seed=seed).metadata["train_config"])
        default = json.loads(json.dumps(asdict(config(seed=seed))))
        for key in ("data", "out"):
            shipped.pop(key), default.pop(key)
        assert shipped == default, f"{kind} seed {seed}"
