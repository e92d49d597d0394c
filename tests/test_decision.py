"""The "costate" decision rule, its likelihoods, and the co-state networks' two forward passes."""

import numpy as np
import pytest
import torch
from analytic_values import AnalyticCostateSet
from scipy.integrate import quad

from agents.belief import action_log_likelihood, costate_log_likelihood, log_ndtr_difference
from agents.costate_net import CostateModelSet, CostateNetwork, CostateNumpyOps, costate_forward, load_costate_models
from agents.decision import check_decision_rule, costate_control, hamiltonian_grid
from agents.hypotheses import LAMBDA_GRID
from agents.policies import CompleteInformationPolicy, EmpatheticPolicy, costate_table
from agents.q_values import DEFAULT_GRID
from agents.rollout import Scenario, run_scenarios
from intersection_env import environment as env_module
from intersection_env.game import free_costate_core, free_value
from intersection_env.params import AGENTS, DEFAULT_PARAMS, THETA_PAIRS, THETA_VALUES, GameParams, theta_pair

P = DEFAULT_PARAMS


def test_free_costate_is_the_speed_derivative_of_the_free_value():
    rng = np.random.default_rng(3)
    x = np.c_[rng.uniform(0, 40, 200), rng.uniform(0, 30, 200), rng.uniform(0, 40, 200), rng.uniform(0, 30, 200)]
    t = rng.uniform(0, 3, 200)
    h = 1e-5
    for car, col in ((0, 1), (1, 3)):
        e = np.zeros(4)
        e[col] = h
        fd = (free_value(x + e, t, P)[:, car] - free_value(x - e, t, P)[:, car]) / (2 * h)
        np.testing.assert_allclose(free_costate_core(x[:, col], P.horizon - t, P, np.clip), fd, atol=1e-5)


def test_costate_control_and_the_grid_maximiser_by_hand():
    lam = np.array([-30.0, -3.0, 0.9, 5.0, 13.0, 40.0])
    np.testing.assert_array_equal(costate_control(lam, P), [-5.0, -1.5, 0.45, 2.5, 6.5, 10.0])
    # the grid's maximiser of λu − u² is the grid value nearest λ/2: −5, 0, 3, 7, 10
    idx = np.argmax(hamiltonian_grid(lam, DEFAULT_GRID, P.dt), axis=-1)
    np.testing.assert_array_equal(np.asarray(DEFAULT_GRID)[idx], [-5.0, 0.0, 0.0, 3.0, 7.0, 10.0])
    assert hamiltonian_grid(4.0, [1.0], 0.05)[0] == pytest.approx(0.05 * (4.0 - 1.0))
    with pytest.raises(ValueError, match="accepted: value, costate"):
        check_decision_rule("greedy")


def test_continuous_likelihood_is_the_normalised_boltzmann_density_of_the_hamiltonian():
    """log p(u) = λ·H(u) − log ∫ exp(λ·H) over [u_min, u_max], by numerical integration, for every cell."""
    rng = np.random.default_rng(0)
    lam = rng.uniform(-40, 40, (4, 2))  # (θ pair, car)
    u = np.array([rng.uniform(-5, 10), 10.0])  # one action on the bound
    dt = 0.05
    ll = costate_log_likelihood(lam, u, dt, P.u_min, P.u_max)
    for b1 in range(4):
        for b2 in range(4):
            pair = 2 * (b1 // 2) + b2 // 2
            total = 0.0
            for car, b in ((0, b1), (1, b2)):
                r = LAMBDA_GRID[b % 2]

                def h(a, car=car, pair=pair):
                    return dt * (lam[pair, car] * a - a * a)

                peak = h(float(np.clip(lam[pair, car] / 2, P.u_min, P.u_max)))
                z, _ = quad(lambda a, r=r, peak=peak, h=h: np.exp(r * (h(a) - peak)), P.u_min, P.u_max, epsabs=0)
                total += r * (h(u[car]) - peak) - np.log(z)
            assert ll[b1, b2] == pytest.approx(total, rel=1e-7, abs=1e-9)


def test_normal_cdf_difference_holds_in_both_tails():
    lo, hi = np.array([-50.0, 8.0, -1.0]), np.array([-49.0, 9.0, 1.0])
    from scipy.stats import norm

    expect = [
        norm.logsf(49.0) + np.log1p(-np.exp(norm.logsf(50.0) - norm.logsf(49.0))),
        norm.logsf(8.0) + np.log1p(-np.exp(norm.logsf(9.0) - norm.logsf(8.0))),
        np.log(norm.cdf(1.0) - norm.cdf(-1.0)),
    ]
    np.testing.assert_allclose(log_ndtr_difference(lo, hi), expect, rtol=1e-10)


def test_discrete_likelihood_is_the_grid_softmax_of_the_hamiltonian():
    lam = np.array([[3.0, -8.0], [12.0, 1.0], [0.0, 25.0], [-4.0, 6.0]])
    idx = np.array([2, 0])
    ll = action_log_likelihood(hamiltonian_grid(lam, DEFAULT_GRID, 0.05)[None], idx[None])[0]
    grid = np.asarray(DEFAULT_GRID)
    for b1 in range(4):
        for b2 in range(4):
            pair = 2 * (b1 // 2) + b2 // 2
            want = 0.0
            for car, b in ((0, b1), (1, b2)):
                z = LAMBDA_GRID[b % 2] * 0.05 * (lam[pair, car] * grid - grid**2)
                want += z[idx[car]] - np.log(np.exp(z).sum())
            assert ll[b1, b2] == pytest.approx(want, rel=1e-12)


def _net(theta="a_na", seed=0):
    g = torch.Generator().manual_seed(seed)
    norm = {"x_mean": [20, 15, 22, 17], "x_scale": [8, 4, 9, 5], "t_mean": 1.2, "t_scale": 0.8, "lam_scale": [3, 5]}
    net = CostateNetwork(theta_pair(theta), P, hidden=16, depth=2, norm=norm, generator=g)
    with torch.no_grad():
        for b in net.biases:
            b.uniform_(-0.5, 0.5, generator=g)
    return net


def test_numpy_set_equals_the_torch_network_and_the_free_costate_once_a_car_has_passed(tmp_path):
    nets = [(name, _net(name, k)) for k, name in enumerate(THETA_PAIRS)]
    cs = CostateModelSet(nets)
    rng = np.random.default_rng(1)
    x = np.c_[rng.uniform(5, 45, 64), rng.uniform(5, 30, 64), rng.uniform(5, 45, 64), rng.uniform(5, 30, 64)]
    t = rng.uniform(0, 3, 64)
    out = cs.costates(np.broadcast_to(x, (4, 64, 4)), np.broadcast_to(t, (4, 64)))
    for k, (_, net) in enumerate(nets):
        with torch.no_grad():
            ref = net.double()(torch.as_tensor(x), torch.as_tensor(t)).numpy()
        np.testing.assert_allclose(out[k], ref, rtol=1e-6, atol=1e-6)
    passed = x.copy()
    passed[:, 0] = P.zone_exit + 30.0  # car 1 far past the zone: the learnt part is gated off
    got = cs.costates(np.broadcast_to(passed, (4, 64, 4)), np.broadcast_to(t, (4, 64)))
    free = free_costate_core(passed[:, [1, 3]], (P.horizon - t)[:, None], P, np.clip)
    np.testing.assert_allclose(got, np.broadcast_to(free, got.shape), atol=1e-6)
    # save / load round trip, refusal of other constants and of a file that would run code
    for name, net in nets:
        net.float().save(tmp_path / f"{name}.pt", {"theta_pair": name})
    again = load_costate_models(directory=tmp_path)
    np.testing.assert_allclose(
        again.costates(np.broadcast_to(x, (4, 64, 4)), np.broadcast_to(t, (4, 64))),
        CostateModelSet([(n, m.float()) for n, m in nets]).costates(
            np.broadcast_to(x, (4, 64, 4)), np.broadcast_to(t, (4, 64))
        ),
        rtol=0,
        atol=0,
    )
    with pytest.raises(ValueError, match="other game constants"):
        load_costate_models(["a_a"], tmp_path, params=GameParams(collision_weight=P.collision_weight * 2))

    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    torch.save({"format": "intersection-costate-net", "format_version": 1, "x": Evil()}, tmp_path / "na_na.pt")
    with pytest.raises(ValueError, match="not loaded"):
        load_costate_models(["na_na"], tmp_path)


def test_fused_numpy_forward_is_the_shared_forward_bit_for_bit_and_one_state_is_its_batch_row():
    cs = CostateModelSet([(name, _net(name, k)) for k, name in enumerate(THETA_PAIRS)])
    rng = np.random.default_rng(4)
    x = np.c_[rng.uniform(5, 60, 40), rng.uniform(0, 30, 40), rng.uniform(5, 60, 40), rng.uniform(0, 30, 40)]
    x[0, 1] = 0.2  # a stopped car: the time-gap feature's floor
    t = rng.uniform(0, 3, 40)
    xs, ts = np.broadcast_to(x, (4, 40, 4)), np.broadcast_to(t, (4, 40))
    ref = costate_forward(cs.weights, cs.biases, cs.buffers, xs, ts, CostateNumpyOps, cs.params)
    np.testing.assert_array_equal(cs.costates(xs, ts), ref)
    rows = np.stack([costate_table(cs, x[i : i + 1], t[i])[0] for i in range(40)])
    np.testing.assert_array_equal(rows, costate_table(cs, x, t))


SCEN = [
    Scenario((17.0, 18.0, 17.5, 18.0), "na", ("a", "a"), empathy=("e", "e")),
    Scenario((16.0, 18.0, 18.0, 18.0), "a", ("na", "na"), empathy=("ne", "ne")),
    Scenario((15.0, 18.0, 16.0, 18.0), "a", ("a", "na"), empathy=("e", "ne")),
    Scenario((18.0, 18.0, 17.0, 18.0), "a", ("na", "a"), empathy=("complete", "complete")),
]


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_engine_equals_env_with_costate_policies(action_type):
    cs = AnalyticCostateSet()
    batch = run_scenarios(SCEN, costate_set=cs, decision_rule="costate", action_type=action_type)
    moved = 0
    for s_i, s in enumerate(SCEN):
        env = env_module.parallel_env(action_type=action_type)
        pol = {}
        for i, agent in enumerate(AGENTS):
            kw = dict(lam=s.lam[i], prior=s.prior, costate_set=cs, action_type=action_type, decision_rule="costate")
            if s.empathy[i] == "complete":
                pol[agent] = CompleteInformationPolicy(agent, s.theta[i], other_theta=s.theta[1 - i], **kw)
            else:
                cls = EmpatheticPolicy if s.empathy[i] == "e" else __import__("agents").NonEmpatheticPolicy
                pol[agent] = cls(agent, s.theta[i], **kw)
        obs, _ = env.reset(seed=0, options={"initial_state": s.x0, "theta": tuple(THETA_VALUES[t] for t in s.theta)})
        states, beliefs = [env.state()[:4]], []
        while env.agents:
            act = {a: pol[a].act(obs[a]) for a in env.agents}
            beliefs.append(pol["car_1"].belief)
            obs, _, _, _, _ = env.step(act)
            states.append(env.state()[:4])
        np.testing.assert_array_equal(np.array(states), batch.states[s_i], err_msg=f"scenario {s_i}")
        np.testing.assert_array_equal(np.array(beliefs), batch.beliefs[s_i, :-1])
        moved += int(np.abs(batch.beliefs[s_i, -1] - batch.beliefs[s_i, 0]).max() > 0.05)
    assert moved >= 2  # the likelihood does move the beliefs
    if action_type == "continuous":
        assert len(np.unique(batch.actions)) > 20  # not grid actions


def test_complete_information_costate_play_is_each_cars_solo_optimum_when_they_do_not_meet():
    """With the free co-state everywhere (the network's gate closed) the rule drives u = clip(−(v − v_ref)/(1 + τ))."""

    class Free:
        theta_pairs = THETA_PAIRS
        params = P

        def costates(self, x, t):
            return free_costate_core(x[..., [1, 3]], (P.horizon - t)[..., None], P, np.clip)

    s = Scenario((5.0, 12.0, 0.0, 25.0), theta=("na", "a"), empathy=("complete", "complete"))
    batch = run_scenarios([s], costate_set=Free(), decision_rule="costate", observation_dtype=np.float64)
    v = batch.states[0, :-1, [1, 3]].T
    tau = P.horizon - np.arange(P.n_steps) * P.dt
    want = np.clip(-(v - P.v_ref) / (1 + tau[:, None]), P.u_min, P.u_max)
    np.testing.assert_allclose(batch.actions[0], want, atol=1e-5)  # (α τ / 2 ≈ 1e-6 apart)


def test_train_costate_writes_a_loadable_reproducible_network_and_refuses_to_overwrite(tmp_path, capsys):
    from training.__main__ import main

    args = [
        "train-costate",
        "--theta",
        "na_na",
        "--steps",
        "30",
        "--hidden",
        "8",
        "--no-progress",
        "--lbfgs-steps",
        "0",
    ]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a = load_costate_models(["na_na"], tmp_path / "a")
    b = load_costate_models(["na_na"], tmp_path / "b")
    for wa, wb in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)  # same seed, same network
    assert a.metadata[0]["metrics"]["steps"] == 30
    assert main([*args, "--out", str(tmp_path / "a")]) == 2
    assert "--force" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "a"), "--skip-existing"]) == 0


def test_train_costate_lbfgs_polish_lowers_the_error_of_the_adam_fit(tmp_path):
    """`--lbfgs-steps N` continues the same seeded Adam run with N full-batch L-BFGS iterations on the same loss:
    a 30-step Adam fit (far from converged) ends with a lower training error, and the metrics count the iterations."""
    from training.__main__ import main

    args = ["train-costate", "--theta", "na_na", "--steps", "30", "--hidden", "8", "--no-progress", "--val-every", "10"]
    assert main([*args, "--lbfgs-steps", "0", "--out", str(tmp_path / "adam")]) == 0
    assert main([*args, "--lbfgs-steps", "20", "--out", str(tmp_path / "polished")]) == 0
    adam = load_costate_models(["na_na"], tmp_path / "adam").metadata[0]["metrics"]
    polished = load_costate_models(["na_na"], tmp_path / "polished").metadata[0]["metrics"]
    assert adam["lbfgs_steps"] == 0 and polished["lbfgs_steps"] == 20 and polished["lbfgs_stop"] is None
    assert polished["train_rel_err"] < 0.95 * adam["train_rel_err"]


def test_polishing_an_adam_only_network_gives_the_fresh_run_with_lbfgs(tmp_path, capsys):
    """`--polish-existing` runs the L-BFGS rounds a saved file has not had: on the Adam-only file, or on one polished
    with fewer rounds, it is the same network, weight for weight, as the fresh run (the Adam stage is seeded and
    each round starts afresh from the kept state); it refuses a fully polished file and one trained otherwise."""
    from training.__main__ import main

    args = ["train-costate", "--theta", "na_na", "--steps", "30", "--hidden", "8", "--no-progress", "--val-every", "10"]
    lbfgs = ["--lbfgs-steps", "20", "--lbfgs-rounds"]
    assert main([*args, "--lbfgs-steps", "0", "--out", str(tmp_path / "two")]) == 0
    assert main([*args, *lbfgs, "2", "--out", str(tmp_path / "one")]) == 0
    assert main([*args, *lbfgs, "2", "--out", str(tmp_path / "two"), "--polish-existing"]) == 0
    assert main([*args, *lbfgs, "1", "--out", str(tmp_path / "four")]) == 0
    one_round = load_costate_models(["na_na"], tmp_path / "four")
    assert main([*args, *lbfgs, "2", "--out", str(tmp_path / "four"), "--polish-existing"]) == 0
    one = load_costate_models(["na_na"], tmp_path / "one")
    for other in ("two", "four"):
        two = load_costate_models(["na_na"], tmp_path / other)
        for wa, wb in zip(one.weights, two.weights, strict=True):
            np.testing.assert_array_equal(wa, wb)
        m1, m2 = one.metadata[0], two.metadata[0]
        assert m1["train_config"] == {**m2["train_config"], "out": m1["train_config"]["out"]}
        assert m2["metrics"]["lbfgs_steps"] == 40 and m2["metrics"]["lbfgs_rounds"] == 2
        assert m2["metrics"]["val_rel_err"] == m1["metrics"]["val_rel_err"]
    assert not all(np.array_equal(a, b) for a, b in zip(one.weights, one_round.weights, strict=True))  # round 2 moved
    capsys.readouterr()
    assert main([*args, *lbfgs, "2", "--out", str(tmp_path / "two"), "--polish-existing"]) == 2
    assert "polished already" in capsys.readouterr().err
    wider = ["--hidden", "9", *lbfgs, "2", "--polish-existing"]  # checked before what the file has had
    assert main([*args, *wider, "--out", str(tmp_path / "two")]) == 2
    assert "hidden" in capsys.readouterr().err
    shorter = ["--lbfgs-steps", "10", "--lbfgs-rounds", "2", "--polish-existing"]  # round 1 had 20 iterations
    assert main([*args, *shorter, "--out", str(tmp_path / "four")]) == 2
    assert "lbfgs_steps" in capsys.readouterr().err


def test_the_shipped_costate_networks_are_the_default_run_of_their_seed():
    """`train-costate --seed K` with no other flag is the run that made seed K's shipped files (its saved config,
    field by field), and the set loads as the policies' default."""
    from dataclasses import asdict

    from agents.costate_net import costate_model_dir
    from agents.policies import default_costate_set
    from training.value_nets.costate import CostateTrainConfig

    for seed in (0, 1, 2):
        try:
            cs = load_costate_models(seed=seed)
        except FileNotFoundError:
            pytest.skip(f"co-state networks of seed {seed} not shipped yet")
        for name, meta in zip(cs.theta_pairs, cs.metadata, strict=True):
            saved = {"lbfgs_rounds": 1, **meta["train_config"]}  # files from before the field had one round
            want = asdict(CostateTrainConfig(theta=name, seed=seed))
            for key in ("data", "out"):  # where it read and wrote, not how it trained
                saved.pop(key), want.pop(key)
            assert saved == want, (seed, name)
        assert costate_model_dir(seed).is_dir()
    assert default_costate_set().theta_pairs == THETA_PAIRS


def test_costate_accuracy_is_the_pooled_relative_error_and_the_share_of_close_actions():
    """Against a hand computation: Σ|λ̂ − λ| / Σ|λ| over both cars, and |clip(λ̂/2) − clip(λ/2)| ≤ 0.25 per car."""
    from training.value_nets.costate import costate_accuracy

    lam = np.array([[4.0, -2.0], [30.0, 1.0]])  # own-speed co-states of two states
    pred = np.array([[4.4, -2.0], [10.0, 2.0]])  # car 1 of state 2: both clip to u_max = 10 -> 20 vs 15 m/s²: off

    class Stub:
        theta_pairs = ("a_a", "na_na")

        def costates(self, x, t):
            return np.stack([pred, pred * 0])  # (P, N, 2)

    full = np.zeros((2, 2, 4))
    full[:, 0, 1], full[:, 1, 3] = lam[:, 0], lam[:, 1]
    acc = costate_accuracy(Stub(), "a_a", np.zeros((2, 4)), np.zeros(2), full, P)
    assert acc["rel_err"] == pytest.approx((0.4 + 0 + 20 + 1) / (4 + 2 + 30 + 1))
    # actions: (2, 2.2) ok, (-1, -1) ok, (10, 5) off by 5, (0.5, 1) off by 0.5
    assert acc["control_share"] == pytest.approx(2 / 4) and acc["n"] == 2
    assert acc["control_mae"] == pytest.approx((0.2 + 0 + 5 + 0.5) / 4)


def test_costate_report_leaves_the_states_of_two_alike_cars_out_of_its_no_ties_columns(tmp_path):
    """A visited set whose targets are the network's own outputs except at symmetric states (d1 = d2, v1 = v2 under
    a_a): the error with ties is that of the tie points alone, without them 0 and every action within tolerance."""
    from training.value_nets.costate import costate_report

    cs = load_costate_models(["a_a"])
    x = np.array([[17.0, 18.0, 17.0, 18.0], [17.0, 18.0, 16.0, 18.0], [25.0, 17.0, 22.0, 19.0]])
    t = np.array([0.1, 0.1, 0.5])
    own = cs.costates(x[None], t[None])[0]
    target = own.copy()
    target[0] += 7.0  # the tie state: the other car first, say
    full = np.zeros((3, 2, 4))
    full[:, 0, 1], full[:, 1, 3] = target[:, 0], target[:, 1]
    np.savez(tmp_path / "a_a.npz", x=x, t=t, costate=full, certified=np.ones(3, bool))
    row = costate_report(thetas=["a_a"], visited=[tmp_path])["a_a"]
    assert row["visited_n"] == 3 and row["visited_excl_ties_n"] == 2
    assert row["visited_rel_err"] == pytest.approx(14.0 / np.abs(target).sum(), rel=1e-9)
    assert row["visited_excl_ties_rel_err"] < 1e-12 and row["visited_excl_ties_control_share"] == 1.0
