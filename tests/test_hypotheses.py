"""Hypothesis sets beyond the paper's four types: the paper's set gives the paper's numbers, a larger set that
rules the extra types out a priori plays exactly as the paper's, and policies equal the batched engine."""

import numpy as np
import pytest
from analytic_values import AnalyticCostateSet

from agents.belief import empathetic_estimate, log_prior, nonempathetic_estimate
from agents.hypotheses import PAPER_HYPOTHESES, HypothesisSet, hypothesis_set, prior
from agents.policies import CompleteInformationPolicy, EmpatheticPolicy, NonEmpatheticPolicy, planning_estimate
from agents.rollout import Scenario, run_scenarios
from intersection_env import environment as env_module
from intersection_env.params import AGENTS, THETA_LATTICE, THETA_PAIRS, theta_pair

THREE = HypothesisSet(thetas=(1, 3, 5))
POLICY = {"e": EmpatheticPolicy, "ne": NonEmpatheticPolicy, "complete": CompleteInformationPolicy}


def test_the_default_set_is_the_papers():
    assert HypothesisSet((5, 1), (0.5, 0.1)) == PAPER_HYPOTHESES == hypothesis_set(None) == hypothesis_set("paper")
    assert PAPER_HYPOTHESES.theta_pairs == THETA_PAIRS
    assert PAPER_HYPOTHESES.beta_names == ("a,n", "a,ln", "na,n", "na,ln")
    for name in ("na", "a"):
        np.testing.assert_array_equal(PAPER_HYPOTHESES.prior(name), prior(name))
    lattice = hypothesis_set("lattice")
    assert lattice.theta_pairs == THETA_LATTICE and lattice.n_beta == 10
    assert lattice.theta_names == ("a", "2", "3", "4", "na")
    assert hypothesis_set("1,3,5/0.1,0.5") == THREE and hypothesis_set("a,3,na") == THREE


def test_peaked_and_uniform_priors_by_hand():
    # θ ∈ {1, 3, 5}, λ ∈ {n, ln}: per car 0.8 on the believed θ, 0.1 on each other; 0.8 on ln
    p = THREE.prior("1_3")
    per_1 = np.outer([0.8, 0.1, 0.1], [0.2, 0.8]).ravel()
    per_2 = np.outer([0.1, 0.8, 0.1], [0.2, 0.8]).ravel()
    np.testing.assert_allclose(p, np.outer(per_1, per_2), rtol=1e-14)
    assert p.shape == (6, 6) and p.sum() == pytest.approx(1.0)
    assert np.unravel_index(p.argmax(), p.shape) == (THREE.beta_index(1, "ln"), THREE.beta_index(3, "ln"))
    np.testing.assert_array_equal(THREE.prior("na"), THREE.prior("na_na"))
    np.testing.assert_allclose(THREE.prior("uniform"), np.full((6, 6), 1 / 36))
    assert "3_1" in THREE.prior_names() and "a" in THREE.prior_names()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: THREE.theta_index(2), "unknown theta 2; accepted: a, 3, na"),
        (lambda: THREE.lambda_index("loud"), "unknown lambda"),
        (lambda: THREE.prior("2_2"), "unknown prior '2_2'"),
        (lambda: THREE.prior(np.full((4, 4), 1 / 16)), r"shape \(6, 6\)"),
        (lambda: HypothesisSet(thetas=(1, 1)), "distinct"),
        (lambda: HypothesisSet(thetas=(0.5,)), "θ must be in"),
        (lambda: HypothesisSet(lambdas=(0.0,)), "positive"),
        (lambda: hypothesis_set("1,x"), "accepted: 'paper', 'lattice'"),
        (lambda: Scenario((17.0, 18.0, 17.0, 18.0), theta=("2", "na"), hypotheses=THREE), "Scenario.theta"),
    ],
)
def test_bad_hypotheses_are_refused(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_estimates_of_a_larger_set_by_hand():
    # a 6x6 belief (θ ∈ {1, 3, 5}) with its maximum at car 1 = (3, ln), car 2 = (na, n)
    logp = np.log(np.full((6, 6), 0.5 / 35))
    logp[3, 4] = np.log(0.5)
    logp[5, 0] = np.log(0.4 / 35 + 0.5 / 35)  # car 1's own row (na, ln): its best column is (a, n)
    np.testing.assert_array_equal(empathetic_estimate(logp), [3, 4])
    assert nonempathetic_estimate(logp, 0, 5) == 0
    est, pair = planning_estimate(logp[None], 0, 0, 5, 0, THREE)  # E car 1 (na): β̂2 = (na, n) -> plans na_na
    assert (int(est[0]), THREE.theta_pairs[int(pair[0])]) == (2, "na_na")
    est, pair = planning_estimate(logp[None], 0, 1, 5, 0, THREE)  # NE car 1: the other is a -> plans na_a
    assert (int(est[0]), THREE.theta_pairs[int(pair[0])]) == (0, "na_a")
    est, pair = planning_estimate(logp[None], 1, 0, 1, 1, THREE)  # E car 2 (a): the other is 3 -> plans 3_1
    assert (int(est[0]), THREE.theta_pairs[int(pair[0])]) == (1, "3_1")


def _embedded(spec):
    """The paper's prior ``spec`` as a 6x6 table of the set {1, 3, 5} with zero mass on θ = 3."""
    table = np.zeros((6, 6))
    keep = [THREE.beta_index(th, lam) for th in ("a", "na") for lam in ("n", "ln")]
    table[np.ix_(keep, keep)] = prior(spec)
    return table, keep


SETTINGS = [
    (x0, p, th, emp)
    for x0 in ((17.0, 18.0, 17.0, 18.0), (16.0, 18.0, 19.0, 18.0))
    for p, th in (("na", ("a", "a")), ("a", ("na", "na")), ("na", ("a", "na")))
    for emp in (("e", "e"), ("ne", "ne"), ("e", "ne"))
]


@pytest.mark.parametrize("rule", ["costate", "value"])
def test_a_set_that_rules_the_extra_type_out_plays_as_the_papers(rule):
    """Zero prior mass on θ = 3 stays zero (ε-mixing mixes in the prior), so every estimate, action and value of the
    set {1, 3, 5} must be the paper's set's, and its belief the paper's on the paper's cells."""
    paper = [Scenario(x0, p, th, empathy=emp) for x0, p, th, emp in SETTINGS]
    larger = [Scenario(x0, _embedded(p)[0], th, empathy=emp, hypotheses=THREE) for x0, p, th, emp in SETTINGS]
    kw = {"decision_rule": rule, "action_type": "discrete"}
    if rule == "costate":
        a = run_scenarios(paper, costate_set=AnalyticCostateSet(), **kw)
        b = run_scenarios(larger, costate_set=AnalyticCostateSet(THREE.theta_pairs), **kw)
    else:
        from analytic_values import AnalyticValueSet

        a = run_scenarios(paper, AnalyticValueSet(), **kw)
        b = run_scenarios(larger, AnalyticValueSet(THREE.theta_pairs), **kw)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.values, b.values)
    names_a = np.array(THETA_PAIRS)[a.planning]
    names_b = np.array(THREE.theta_pairs)[b.planning]
    np.testing.assert_array_equal(names_a, names_b)
    _, keep = _embedded("na")
    np.testing.assert_allclose(b.beliefs[..., keep, :][..., keep], a.beliefs, rtol=1e-12, atol=1e-300)
    assert b.beliefs[..., 2:4, :].max() == 0.0 and b.beliefs[..., 2:4].max() == 0.0
    assert (np.diff(a.planning, axis=1) != 0).any()  # the estimates do change: the comparison is not vacuous


def test_policy_objects_with_five_types_equal_the_engine():
    """The lattice set (θ ∈ {1, …, 5}): the env stepped with policy objects is the engine, decision for decision."""
    lattice = hypothesis_set("lattice")
    cs = AnalyticCostateSet(lattice.theta_pairs)
    cases = [
        Scenario((17.0, 18.0, 18.0, 18.0), "2_2", ("na", "a"), empathy=("e", "ne"), hypotheses=lattice),
        Scenario((16.0, 18.0, 17.0, 18.0), "uniform", ("a", "4"), empathy=("ne", "complete"), hypotheses=lattice),
    ]
    batch = run_scenarios(cases, costate_set=cs)
    for s_i, s in enumerate(cases):
        env = env_module.parallel_env()
        pol = {}
        for i, agent in enumerate(AGENTS):
            kwargs = {"prior": s.prior, "costate_set": cs, "hypotheses": lattice}
            if s.empathy[i] == "complete":
                kwargs["other_theta"] = s.theta[1 - i]
            pol[agent] = POLICY[s.empathy[i]](agent, s.theta[i], **kwargs)
        theta = theta_pair(lattice.theta_pairs[int(lattice.pair_index(*(lattice.theta_index(t) for t in s.theta)))])
        obs, _ = env.reset(seed=0, options={"initial_state": s.x0, "theta": theta})
        actions, beliefs = [], []
        while env.agents:
            act = {a: pol[a].act(obs[a]) for a in env.agents}
            beliefs.append(pol["car_1"].belief)
            obs, _, _, _, info = env.step(act)
            actions.append([info[a]["applied_action"] for a in AGENTS])
        np.testing.assert_array_equal(np.array(actions), batch.actions[s_i])
        np.testing.assert_array_equal(np.array(beliefs), batch.beliefs[s_i, :-1])
        planned = [lattice.theta_pairs.index(r.planning) for r in pol["car_1"].log]
        np.testing.assert_array_equal(planned, batch.planning[s_i, :, 0])
    assert batch.beliefs.shape[-2:] == (10, 10)
    assert len(set(batch.planning[0, :, 0].tolist())) >= 3  # car 1's estimate of the other moves across types


def test_log_prior_of_a_set_is_the_log_of_its_prior():
    with np.errstate(divide="ignore"):
        np.testing.assert_array_equal(log_prior("3_1", THREE), np.log(THREE.prior("3_1")))


def test_the_evaluation_takes_a_hypothesis_set_and_plans_with_the_conditioned_network_beyond_the_paper_pairs():
    from agents.costate_net import ConditionedCostateSet, CostateModelSet
    from training.evaluation import engine
    from training.evaluation.config import EvalConfig, build_scenarios

    lattice = hypothesis_set("lattice")
    config = EvalConfig.preset("paper_small", hypotheses="lattice", decision_rule="costate")
    scenarios, _ = build_scenarios(config)
    assert {s.hypotheses for s in scenarios} == {lattice} and scenarios[0].theta == ("a", "a")
    nets = engine.rule_networks(config, 0)
    assert isinstance(nets, ConditionedCostateSet) and nets.theta_pairs == lattice.theta_pairs
    paper = EvalConfig.preset("paper_small", decision_rule="costate")
    assert isinstance(engine.rule_networks(paper, 0), CostateModelSet)
    assert {s.hypotheses for s in build_scenarios(paper)[0]} == {PAPER_HYPOTHESES}
    with pytest.raises(ValueError, match="not types of the hypothesis set"):
        EvalConfig.preset("paper_small", hypotheses="2,3")
    with pytest.raises(ValueError, match="hypotheses"):
        EvalConfig.preset("paper_small", hypotheses="1,1")
