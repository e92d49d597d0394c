"""The θ-conditioned value network: against the per-pair network, its set and files, its points, its training run."""

import json

import numpy as np
import pytest
import torch
from random_nets import random_biases, random_states

from agents.value_net import (
    ArchConfig,
    ConditionedValueSet,
    ValueNetwork,
    load_conditioned_value_model,
    save_conditioned_value_network,
)
from intersection_env.game import swap_state
from intersection_env.params import theta_pair
from training.dataset.format import default_data_dir, load_splits


@pytest.mark.parametrize("theta", [(2.0, 3.0), (1.0, 5.0), (4.5, 1.5)])
def test_with_its_theta_inputs_switched_off_the_conditioned_network_is_the_per_pair_network(theta):
    """Same weights on the 11 shared inputs and zero weight on θ: the per-point zone entries must be the per-pair
    network's buffers, so values and autograd co-states agree."""
    arch = ArchConfig(hidden=16)
    per = random_biases(ValueNetwork(theta, arch=arch, generator=torch.Generator().manual_seed(3)), 4)
    cond = ValueNetwork(None, arch=arch).double()
    with torch.no_grad():
        for wc, wp in zip(cond.weights, per.weights, strict=True):
            if wc.shape[1] == 13:
                wc.zero_()
                wc[:, :11] = wp
            else:
                wc.copy_(wp)
        for bc, bp in zip(cond.biases, per.biases, strict=True):
            bc.copy_(bp)
    x, t = random_states(40, 0)
    xt, tt = torch.as_tensor(x), torch.as_tensor(t)
    th = torch.tensor(theta, dtype=torch.float64).expand(40, 2)
    v_per, lam_per = per.value_and_costate(xt, tt)
    v_cond, lam_cond = cond.value_and_costate(xt, tt, theta=th)
    np.testing.assert_allclose(v_cond.detach().numpy(), v_per.detach().numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lam_cond.detach().numpy(), lam_per.detach().numpy(), rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        cond.weights[0][:, 11].fill_(0.3)
        assert not np.allclose(cond(xt, tt, th).numpy(), v_per.detach().numpy())


def test_the_set_is_the_network_per_pair_its_gradient_a_finite_difference_and_it_round_trips(tmp_path):
    net = random_biases(ValueNetwork(None, arch=ArchConfig(hidden=16), generator=torch.Generator().manual_seed(1)), 2)
    pairs = ["a_a", "2_3", "4.5_1.5"]
    vs = ConditionedValueSet(net, pairs)
    x, t = random_states(20, 1)
    out = vs.values(np.broadcast_to(x, (3, 20, 4)), np.broadcast_to(t, (3, 20)))
    for k, name in enumerate(pairs):
        th = torch.tensor(theta_pair(name), dtype=torch.float64).expand(20, 2)
        with torch.no_grad():
            ref = net(torch.as_tensor(x), torch.as_tensor(t), th).numpy()
        np.testing.assert_allclose(out[k], ref, rtol=1e-12, atol=1e-12)
        # the autograd co-state of the torch network is the central difference of the numpy set's values
        _, lam = net.value_and_costate(torch.as_tensor(x), torch.as_tensor(t), theta=th)
        h = 1e-5
        for j in range(4):
            e = np.zeros(4)
            e[j] = h
            up = vs.with_pairs([name]).values((x + e)[None], t[None])[0]
            down = vs.with_pairs([name]).values((x - e)[None], t[None])[0]
            np.testing.assert_allclose(lam.detach().numpy()[:, :, j], (up - down) / (2 * h), rtol=1e-5, atol=1e-6)
    save_conditioned_value_network(net.float(), tmp_path / "conditioned.pt", {"note": "test"})
    again = load_conditioned_value_model(tmp_path, ["2,3"])
    assert again.theta_pairs == ("2_3",) and again.metadata["note"] == "test"
    np.testing.assert_allclose(
        again.values(x[None], t[None])[0], ConditionedValueSet(net.float(), ["2_3"]).values(x[None], t[None])[0]
    )
    # the sidecar must agree; a per-pair network is not a conditioned one; a conditioned one needs θ per point
    side = tmp_path / "conditioned.json"
    meta = json.loads(side.read_text())
    side.write_text(json.dumps({**meta, "weights_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="contradicts value network"):
        load_conditioned_value_model(tmp_path)
    with pytest.raises(ValueError, match="not a θ-conditioned"):
        save_conditioned_value_network(ValueNetwork((1.0, 1.0)), tmp_path / "x.pt")
    with pytest.raises(ValueError, match="needs theta"):
        net(torch.zeros(1, 4, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    with pytest.raises(FileNotFoundError, match="train-conditioned-value"):
        load_conditioned_value_model(tmp_path / "none")


def test_points_hold_each_pair_and_its_mirror_image_and_keep_validation_cases_out():
    from training.value_nets.conditioned_value import ConditionedValueTrainConfig, conditioned_value_points

    config = ConditionedValueTrainConfig(
        data=str(default_data_dir()), splits=("train",), time_stride=50, seed=3, value_gradient=False
    )
    train, val, scales, counts = conditioned_value_points(config)
    assert counts["theta_pairs"] == ["a_a", "a_na", "na_a", "na_na"]
    direct = (train["theta"] == torch.tensor([1.0, 5.0])).all(-1)
    image = (train["theta"] == torch.tensor([5.0, 1.0])).all(-1)

    def keys(a):
        return {tuple(r) for r in np.round(np.asarray(a, dtype=np.float64), 3).tolist()}

    data = load_splits(default_data_dir(), "a_na", ["train"])
    xs = keys(train["x"][direct].numpy())
    assert xs & keys(swap_state(train["x"][image].numpy()))
    assert xs <= keys(data.x) | keys(swap_state(load_splits(default_data_dir(), "na_a", ["train"]).x))
    # a mirrored point's values are the cars' values swapped
    rows = {tuple(np.round(r, 3)): v for r, v in zip(data.x.astype(np.float64), data.value, strict=True)}
    for r, v in zip(
        swap_state(train["x"][image].numpy().astype(np.float64)), train["value"][image].numpy(), strict=True
    ):
        if tuple(np.round(r, 3)) in rows:
            np.testing.assert_allclose(v, rows[tuple(np.round(r, 3))][::-1], rtol=1e-6)
    vkeys = keys(torch.cat([val["x"], val["theta"]], -1).numpy())
    assert vkeys and not vkeys & keys(torch.cat([train["x"], train["theta"]], -1).numpy())
    w = train["w"].double()
    assert float(w.min()) > 0 and scales[0] > 0 and scales[1] > 0
    with pytest.raises(ValueError, match="not test"):
        ConditionedValueTrainConfig(splits=("train", "test"))


def test_train_conditioned_value_is_reproducible_and_its_report_runs(tmp_path, capsys):
    from training.__main__ import main

    args = ["train-conditioned-value", "--data", str(default_data_dir()), "--splits", "train", "--epochs", "12"]
    args += ["--hidden", "8", "--time-stride", "40", "--threads", "1", "--no-value-gradient", "--no-progress"]
    args += ["--val-every", "5"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = load_conditioned_value_model(tmp_path / "a"), load_conditioned_value_model(tmp_path / "b")
    for wa, wb in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert a.metadata["train_config"]["hidden"] == 8
    assert main([*args, "--out", str(tmp_path / "a")]) == 2 and "--force" in capsys.readouterr().err
    lattice = tmp_path / "lattice"
    assert main(["generate", "--out", str(lattice), "--theta", "1.5,3.5", "--split", "test", "--limit", "2"]) == 0
    capsys.readouterr()
    report_args = ["conditioned-report", "--kind", "value", "--model", str(tmp_path / "a"), "--lattice", str(lattice)]
    assert main([*report_args, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    row = report["held_out"]["1.5_3.5"]
    assert row["n_points"] > 0 and row["n_cases"] == 2 and "gradient_rel_err" not in row  # no gradient files there
    assert set(report["paper"]) == {"a_a", "a_na", "na_a", "na_na"}
    per = report["paper"]["a_na"]
    assert per["value_ratio"] == pytest.approx(per["conditioned"]["value_rel_mae"] / per["per_pair"]["value_rel_mae"])
    assert main(report_args) == 0 and "held out" in capsys.readouterr().out


def test_an_exactly_symmetric_state_of_a_symmetric_game_takes_branch_1_and_no_other_state_does():
    """The data set's convention for the two mirror-image equilibria of a symmetric tie (as the per-pair mirror
    networks have it): the value there is branch 1's head, whatever the soft switch says."""
    net = random_biases(ValueNetwork(None, arch=ArchConfig(hidden=8), generator=torch.Generator().manual_seed(5)), 6)
    x = torch.tensor(
        [[17.0, 18.0, 17.0, 18.0], [17.0, 18.0, 17.0, 18.0], [17.0, 18.0, 17.5, 18.0]], dtype=torch.float64
    )
    t = torch.zeros(3, dtype=torch.float64)
    theta = torch.tensor([[2.0, 2.0], [2.0, 3.0], [2.0, 2.0]], dtype=torch.float64)
    heads, social = net.branch_values(x, t, theta)
    v = net(x, t, theta).detach()
    np.testing.assert_allclose(v[0].numpy(), heads[0, 0].detach().numpy(), rtol=1e-12)
    w = torch.sigmoid((social[:, 1] - social[:, 0]) / net.arch.branch_width)[:, None]
    soft = (w * heads[:, 0] + (1 - w) * heads[:, 1]).detach()
    np.testing.assert_allclose(v[1:].numpy(), soft[1:].numpy(), rtol=1e-12)  # θ1 ≠ θ2, or d1 ≠ d2: the soft switch
    assert not np.allclose(heads[0, 0].detach().numpy(), soft[0].numpy())  # the rule changed something


def test_three_shipped_seeds_of_the_conditioned_value_network_load_and_differ():
    """Seeds 0, 1, 2 ship (agents/models[/seedK]/conditioned.pt); each is its own training run of one recipe."""
    x = np.array([[[17.0, 18.0, 18.0, 18.0]]])
    t = np.zeros((1, 1))
    outs = []
    for seed in (0, 1, 2):
        vs = load_conditioned_value_model(theta_pairs=["2_3"], seed=seed)
        assert vs.metadata["train_config"]["seed"] == seed
        outs.append(vs.values(x, t)[0, 0])
    for key in ("case_balance", "hidden", "epochs", "splits"):
        assert (
            len({json.dumps(load_conditioned_value_model(seed=s).metadata["train_config"][key]) for s in (0, 1, 2)})
            == 1
        )
    assert not np.allclose(outs[0], outs[1]) and not np.allclose(outs[1], outs[2])
    np.testing.assert_allclose(outs[0], outs[1], rtol=0.1)  # the same function, learned three times


def test_value_rule_cars_of_ten_types_plan_with_the_conditioned_network_and_equal_the_engine():
    """Beyond the paper's pairs the value rule's default set is the shipped θ-conditioned network; the env stepped
    with policy objects is the batched engine, decision for decision."""
    from agents.hypotheses import hypothesis_set
    from agents.policies import EmpatheticPolicy, NonEmpatheticPolicy, default_value_set
    from agents.rollout import Scenario, run_scenarios
    from intersection_env import environment as env_module
    from intersection_env.params import AGENTS

    lattice = hypothesis_set("lattice")
    vs = default_value_set(lattice.theta_pairs)
    assert isinstance(vs, ConditionedValueSet) and vs.theta_pairs == lattice.theta_pairs
    s = Scenario((17.0, 18.0, 18.0, 18.0), "2_4", ("a", "3"), empathy=("e", "ne"), hypotheses=lattice)
    batch = run_scenarios([s], decision_rule="value")
    kinds = (EmpatheticPolicy, NonEmpatheticPolicy)
    pol = {
        a: kinds[i](a, s.theta[i], prior=s.prior, decision_rule="value", hypotheses=lattice)
        for i, a in enumerate(AGENTS)
    }
    env = env_module.parallel_env()
    obs, _ = env.reset(seed=0, options={"initial_state": s.x0, "theta": (1.0, 3.0)})
    actions = []
    while env.agents:
        obs, _, _, _, info = env.step({a: pol[a].act(obs[a]) for a in env.agents})
        actions.append([info[a]["applied_action"] for a in AGENTS])
    np.testing.assert_array_equal(np.array(actions), batch.actions[0])
