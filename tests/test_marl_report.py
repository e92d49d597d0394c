"""The MARL yardstick (training/marl/yardstick.py) against independent expectations.

The equilibria come from the shipped data set (data/nash); the best-response gains are checked
against a closed form (no collision term) and against the certificate's claim that an equilibrium
has none; the row's numbers against a hand computation on a made-up reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from intersection_env import DEFAULT_PARAMS
from intersection_env.game import episode_return, free_value
from intersection_env.params import GameParams
from training.marl.yardstick import br_gains, equilibrium_reference, marl_report, row_metrics

N = DEFAULT_PARAMS.n_steps


@pytest.fixture(scope="module")
def ref_a_na():
    return equilibrium_reference("a_na")


def test_reference_is_the_test_split_replayed_close_to_the_bvp_values(ref_a_na):
    ref = ref_a_na
    # the test mesh d1, d2 in {15..20} at 18 m/s, no tie in an asymmetric θ pair
    assert ref["x0"].shape == (36, 4) and not ref["tie"].any()
    assert sorted({tuple(x) for x in ref["x0"][:, ::2]}) == [(a, b) for a in range(15, 21) for b in range(15, 21)]
    # the replay's returns are its states and controls scored by the game core (an independent path)
    again = episode_return(ref["x0"], ref["actions"], np.array([1.0, 5.0]))
    np.testing.assert_allclose(again.returns, ref["returns"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(again.states, ref["states"], rtol=0, atol=1e-9)
    # what the env pays the equilibrium is near the solver's values: the sampled collision term's floor (median 5.6 %)
    rel = np.abs(ref["returns"].sum(-1) - ref["bvp_values"].sum(-1)) / np.abs(ref["bvp_values"].sum(-1))
    assert np.median(rel) < 0.1


def test_ties_are_the_symmetric_x0_of_symmetric_theta_pairs():
    ref = equilibrium_reference("na_na")
    assert ref["tie"].sum() == 6
    np.testing.assert_array_equal(ref["tie"], ref["x0"][:, 0] == ref["x0"][:, 2])


def test_replayed_equilibrium_row_agrees_with_the_solver(ref_a_na):
    row = row_metrics("eq", ref_a_na, ref_a_na["returns"], ref_a_na["states"], None, (1.0, 5.0))
    assert row.n == 36 and row.collisions == 0.0
    # who goes first in the replayed states is the solver's recorded `first` at every x0
    assert row.same_first == 1.0
    assert row.social_gap == 0.0 and row.car_rel == (0.0, 0.0)


def test_row_numbers_by_hand():
    """Three x0 (one a tie, left out): gaps, shares and per-car values computed by hand."""
    x0 = np.array([[15.0, 18.0, 20.0, 18.0], [20.0, 18.0, 15.0, 18.0], [17.0, 18.0, 17.0, 18.0]])
    t = np.arange(N + 1) * DEFAULT_PARAMS.dt
    coast = x0[:, None, :] + np.stack([18 * t, 0 * t, 18 * t, 0 * t], -1)[None]  # both coast
    ref = {
        "x0": x0,
        "returns": np.array([[-4.0, -6.0], [-2.0, -8.0], [-1.0, -1.0]]),
        "states": coast,
        "first": np.array([2, 2, 1]),  # case 1: car 1 (at 20 m) is first when coasting, not car 2
        "tie": np.array([False, False, True]),
    }
    # coasting: car 2 first at x0 0 (d2 = 20), car 1 first at x0 1: one of the two non-tie x0 agree
    row = row_metrics("hand", ref, np.array([[-5.0, -7.0], [-3.0, -9.0], [0.0, 0.0]]), coast, None, (5.0, 5.0))
    assert row.n == 2
    assert row.same_first == 0.5
    assert row.collisions == 0.0  # 5 m apart at the same speed: never both inside the 4.5 m zone
    # equilibrium social values -10, -10 (mean -10); learned -12, -12: 20 % of it lost
    assert row.social_gap == pytest.approx(0.2)
    assert row.car_rel == pytest.approx(((-4.0 - -3.0) / 3.0, (-8.0 - -7.0) / 7.0))
    assert row.median_abs_rel_gap == pytest.approx(0.2)


def test_best_response_gain_of_braking_without_collision_term_is_the_closed_form():
    """b = 0: the best response is the free optimum, coasting at v_ref; braking throughout loses 300 by hand."""
    params = GameParams(collision_weight=0.0)
    x0 = np.array([[16.0, 18.0, 19.0, 18.0]])
    brake = np.full((1, N, 2), params.u_min)
    gains = br_gains(x0, brake, (5.0, 5.0), params)
    # J(brake) = -T·25 - (18 - 5·3 - 18)² + α·d(T); J(best) = V_free = α·(d0 + 18·3)
    d_brake = x0[0, ::2] + 18 * 3 - 0.5 * 5 * 9
    j_brake = -3 * 25.0 - (18 - 15 - 18) ** 2 + params.progress_weight * d_brake
    expected = free_value(x0[0], 0.0, params) - j_brake
    np.testing.assert_allclose(gains[0], expected, rtol=1e-6)
    # and coasting at v_ref is already the best response: no gain
    np.testing.assert_allclose(br_gains(x0, np.zeros((1, N, 2)), (5.0, 5.0), params), 0.0, atol=1e-6)


def test_best_response_gain_of_the_equilibrium_is_small_and_of_a_colliding_pair_large(ref_a_na):
    idx = [2, 14, 27]
    eq = br_gains(ref_a_na["x0"][idx], ref_a_na["actions"][idx], (1.0, 5.0))
    # the replayed equilibrium (controls averaged over each 0.05 s step) is a near-equilibrium: ≪ its values
    assert (eq >= 0).all() and eq.max() < 0.1
    # both cars coasting from close x0 drive through each other: either car gains hundreds by yielding
    bad = br_gains(ref_a_na["x0"][idx], np.zeros((3, N, 2)), (1.0, 5.0))
    assert (bad > 50).all()


def _saved_random_policy(path, theta="a_na"):
    import torch

    from agents.marl_policy import MARLPolicy, PolicyConfig, PolicyNet

    torch.manual_seed(3)
    config = PolicyConfig(theta=theta)
    net = PolicyNet(config)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)
    return MARLPolicy(net, config).save(path)


def test_learned_row_equals_the_pettingzoo_env_driven_by_the_policy_objects(tmp_path, ref_a_na):
    """The report's vector-env evaluation against a second implementation: the PettingZoo env, one x0 at a time."""
    import intersection_env
    from agents.marl_policy import MARLPolicy
    from training.marl.yardstick import marl_report

    path = _saved_random_policy(tmp_path / "p")
    report = marl_report([path], ["a_na"], best_response="none", baselines=False, cross_play=False)["a_na"]
    assert [r.name for r in report.rows] == ["equilibrium (replayed)", "p"]
    row = report.rows[1]
    cars = [MARLPolicy.load(path, agent=a) for a in ("car_1", "car_2")]
    env = intersection_env.parallel_env(theta=(1, 5))
    returns = np.zeros((36, 2))
    for k, x0 in enumerate(ref_a_na["x0"]):
        obs, _ = env.reset(options={"initial_state": tuple(x0)})
        while env.agents:
            obs, rew, *_ = env.step({c.agent: c.act(obs[c.agent]) for c in cars})
            returns[k] += [rew["car_1"], rew["car_2"]]
    # equal up to float32 rounding: a batched matmul of the network rounds differently from a single row's
    assert row.social_value == pytest.approx(returns.sum(-1).mean(), rel=1e-6)
    eq = ref_a_na["returns"]
    want = (eq.sum(-1).mean() - returns.sum(-1).mean()) / abs(eq.sum(-1).mean())
    assert row.social_gap == pytest.approx(want, rel=1e-6)


def test_marl_report_command_prints_json_and_refuses_bad_input(tmp_path, capsys):
    import json

    from training.__main__ import main

    path = _saved_random_policy(tmp_path / "p")
    args = ["marl-report", "--runs", str(path), "--theta", "a,na", "--best-response", "none", "--no-baselines"]
    assert main([*args, "--no-cross-play", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["a_na"] and out["a_na"]["n_cases"] == 36 and out["a_na"]["n_ties"] == 0
    assert [r["name"] for r in out["a_na"]["rows"]] == ["equilibrium (replayed)", "p"]
    assert main(["marl-report", "--runs", str(tmp_path / "nothing")]) == 2
    assert "not a saved MARL policy" in capsys.readouterr().err
    assert main(["marl-report", "--theta", "b_b"]) == 2
    assert "theta pair" in capsys.readouterr().err


def test_shipped_policies_are_small_named_after_their_run_and_drive_both_cars():
    from agents.marl_policy import MARLPolicy, shipped_policy_dirs

    dirs = shipped_policy_dirs()
    if not dirs:
        pytest.skip("no shipped MARL policies")
    names = {d.name for d in dirs}
    assert {f"ippo_{t}" for t in ("a_a", "a_na", "na_a", "na_na")} <= names
    obs = np.array([[18.0, 18.0, 17.0, 18.0, 0.0, 0.0, 0.0]] * 2, dtype=np.float32)
    for d in dirs:
        assert sum(f.stat().st_size for f in d.iterdir()) < 200_000
        policy = MARLPolicy.load(d)
        algo, theta = d.name.split("_", 1)
        assert (policy.config.algo, policy.config.theta) == (algo, theta)
        u = policy.accelerations(obs[None], [0, 1])[0]
        assert np.all((u >= -5) & (u <= 10))


# ------------------------------------------------------------------ policy directories from outside
def _edit_config(path, **changes):
    import json

    meta = json.loads((path / "policy.json").read_text())
    meta["config"].update(changes)
    (path / "policy.json").write_text(json.dumps(meta))


def _damage(path, how):
    """Damage the saved policy at ``path``; returns the file that is wrong."""
    import json

    meta, pt = path / "policy.json", path / "policy.pt"
    if how == "json is a list":
        meta.write_text("[1, 2]")
    elif how == "no config":
        meta.write_text(json.dumps({k: v for k, v in json.loads(meta.read_text()).items() if k != "config"}))
    elif how == "unknown key":
        _edit_config(path, colour="red")
    elif how == "garbage json":
        meta.write_bytes(bytes(range(256)))
    elif how == "truncated pt":
        pt.write_bytes(pt.read_bytes()[:5000])
        return pt
    elif how == "garbage pt":
        pt.write_bytes(np.random.default_rng(0).bytes(2000))
        return pt
    elif how == "mismatched pt":
        _edit_config(path, hidden=[32, 32])
        return pt
    return meta


DAMAGES = [
    "json is a list",
    "no config",
    "unknown key",
    "garbage json",
    "truncated pt",
    "garbage pt",
    "mismatched pt",
]


@pytest.mark.parametrize("how", DAMAGES)
def test_a_damaged_policy_directory_is_one_error_naming_the_file(tmp_path, capsys, how):
    from agents.marl_policy import MARLPolicy
    from training.__main__ import main

    path = _saved_random_policy(tmp_path / "p")
    wrong = _damage(path, how)
    with pytest.raises(ValueError) as info:
        MARLPolicy.load(path)
    assert str(wrong) in str(info.value) and "\n" not in str(info.value), info.value
    args = ["marl-report", "--runs", str(path), "--theta", "a_na", "--best-response", "none", "--no-baselines"]
    assert main([*args, "--no-cross-play"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(wrong) in err[0], err


@pytest.mark.parametrize("hidden", [[40000, 40000], [100000, 100000], [64] * 9, [0, 64], [64.5, 64], [], "64"])
def test_architecture_sizes_read_from_a_file_are_bounded_before_allocating(tmp_path, monkeypatch, hidden):
    """A 1 KB edit of policy.json must not make loading allocate gigabytes: widths <= 4096, <= 8 layers."""
    import torch

    from agents.marl_policy import MARLPolicy

    path = _saved_random_policy(tmp_path / "p")
    _edit_config(path, hidden=hidden)
    real_linear = torch.nn.Linear

    def guarded_linear(n_in, n_out, *args, **kwargs):
        assert max(n_in, n_out) <= 4096, f"allocating a {n_in} x {n_out} layer"
        return real_linear(n_in, n_out, *args, **kwargs)

    monkeypatch.setattr(torch.nn, "Linear", guarded_linear)
    bound = r"policy\.json: hidden must be 1 to 8 whole-number layer widths in \[1, 4096\]"
    with pytest.raises(ValueError, match=bound):
        MARLPolicy.load(path)
    # the documented bounds themselves are accepted
    from agents.marl_policy import MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH, PolicyConfig

    assert PolicyConfig(hidden=(MAX_HIDDEN_WIDTH,) * MAX_HIDDEN_LAYERS).hidden == (4096,) * 8


def test_marl_report_refuses_a_run_trained_for_another_theta(tmp_path, capsys):
    from training.__main__ import main

    path = _saved_random_policy(tmp_path / "p", theta="a_na")
    args = ["marl-report", "--runs", str(path), "--theta", "a_a", "--theta", "na_na", "--best-response", "none"]
    assert main([*args, "--no-baselines", "--no-cross-play"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert str(path) in err[0] and "trained for θ a_na" in err[0] and "a_a, na_na" in err[0], err


def test_marl_report_flags_reach_the_report_with_its_own_defaults(monkeypatch, capsys):
    """--theta takes several pairs per use and may be repeated (every spelling, each pair once, in order); the
    other flags are marl_report's keyword arguments, their defaults the function's own."""
    import inspect

    import training.marl.yardstick as yardstick
    from training.__main__ import main

    calls = []

    def record(**kwargs):
        calls.append(kwargs)
        return {}

    monkeypatch.setattr(yardstick, "marl_report", record)
    assert main(["marl-report"]) == 0
    signature = inspect.signature(marl_report)
    defaults = {k: p.default for k, p in signature.parameters.items() if k != "params"}
    assert calls[-1] == {**defaults, "thetas": ("a_a", "a_na", "na_a", "na_na")}
    argv = ["--theta", "a_a", "1,5", "--theta", "na,a", "a_a", "--runs", "r1", "r2", "--data", "d"]
    assert main(["marl-report", *argv, "--best-response", "all", "--no-baselines"]) == 0
    want = dict(runs=("r1", "r2"), thetas=("a_a", "a_na", "na_a"), data="d", best_response="all", baselines=False)
    rest = {k: defaults[k] for k in ("reference", "decision_rules")}
    assert calls[-1] == {**want, "cross_play": True, **rest}
    assert main(["marl-report", "--no-cross-play"]) == 0 and calls[-1]["cross_play"] is False
    assert main(["marl-report", "--theta", "a_a", "2,3"]) == 2 and len(calls) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --theta: theta pair '2_3' is not one of the paper's pairs"), err


def test_receding_nash_row_is_the_receding_rollout_on_the_sampled_x0(capsys):
    """reference=1: one more row, with the baselines, on the first x0 without ties; its numbers are those of
    receding_nash_rollout there (a second call) against the replayed equilibrium of that x0 alone. A coarse step
    (0.5 s) keeps it short; --reference below 0 is one error line naming the flag."""
    from intersection_env.nash import receding_nash_rollout
    from training.__main__ import main

    params = GameParams(dt=0.5)
    report = marl_report([], ["a_na"], params=params, best_response="none", cross_play=False, reference=1)["a_na"]
    names = [r.name for r in report.rows]
    agents_rows = ["complete-information", "empathetic (e-e)", "non-empathetic (ne-ne)"]
    assert names == [
        "equilibrium (replayed)",
        *[f"{a} [{rule}]" for rule in ("costate", "value") for a in agents_rows],
        "receding Nash (1 x0)",
    ]
    row = report.rows[-1]
    ref = equilibrium_reference("a_na", params=params)
    r = receding_nash_rollout(ref["x0"][0], (1.0, 5.0), params)
    eq = ref["returns"][0].sum()
    assert row.n == 1 and row.social_value == pytest.approx(r.returns.sum(), rel=1e-9)
    assert row.social_gap == pytest.approx((eq - r.returns.sum()) / abs(eq), rel=1e-9)
    assert row.same_first == float(r.first == ref["first"][0]) and row.br_gain is None
    assert main(["marl-report", "--reference", "-1"]) == 2
    assert capsys.readouterr().err.startswith("error: --reference: must be a whole number >= 0")
