"""Hypotheses, priors and the common-belief update against hand computations and sampling."""

import math

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from agents.belief import (
    Belief,
    action_log_likelihood,
    empathetic_estimate,
    log_prior,
    marginals,
    mix_with_prior,
    nearest_grid_index,
    nonempathetic_estimate,
    update_log_belief,
)
from agents.hypotheses import BETAS, beta_index, check_prior, prior
from agents.policies import planning_estimate
from agents.q_values import DEFAULT_GRID, action_values
from intersection_env.params import LAMBDA_VALUES, THETA_PAIRS

GRID = np.array(DEFAULT_GRID)


def test_beta_order_and_index():
    assert BETAS == (("a", "n"), ("a", "ln"), ("na", "n"), ("na", "ln"))
    assert [beta_index(th, lam) for th, lam in BETAS] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="theta"):
        beta_index("x", "n")
    with pytest.raises(ValueError, match="lambda"):
        beta_index("a", "noisy")


def test_named_priors_are_the_spec_outer_products():
    # per car, hand-computed: Pr(θ believed) = 0.8, Pr(ln) = 0.8
    per_na = [0.2 * 0.2, 0.2 * 0.8, 0.8 * 0.2, 0.8 * 0.8]
    per_a = [0.8 * 0.2, 0.8 * 0.8, 0.2 * 0.2, 0.2 * 0.8]
    for name, per in (("na", per_na), ("a", per_a)):
        p = prior(name)
        assert p.shape == (4, 4)
        for b1 in range(4):
            for b2 in range(4):
                assert p[b1, b2] == pytest.approx(per[b1] * per[b2], rel=1e-14)
        assert p.sum() == pytest.approx(1.0, abs=1e-14)
    assert np.unravel_index(np.argmax(prior("na")), (4, 4)) == (3, 3)
    assert np.unravel_index(np.argmax(prior("a")), (4, 4)) == (1, 1)


def test_custom_prior_is_accepted_and_copied():
    table = np.full((4, 4), 1 / 16)
    p = prior(table)
    table[0, 0] = 5.0
    assert p[0, 0] == 1 / 16
    assert prior([[1.0 if (i, j) == (2, 1) else 0.0 for j in range(4)] for i in range(4)])[2, 1] == 1.0


@pytest.mark.parametrize(
    "table, match",
    [
        (np.full((3, 4), 1 / 12), "shape"),
        (np.full(16, 1 / 16), "shape"),
        (np.full((4, 4, 1), 1 / 16), "shape"),
        (np.eye(4) * 0.5, r"sum to 1 \(got 2\)"),
        (np.array([[0.5, -0.1, 0, 0]] + [[0.2, 0, 0, 0]] * 3), "non-negative"),
        (np.array([[np.nan] * 4] + [[1 / 12] * 4] * 3), "finite"),
        (np.array([[np.inf] * 4] + [[0.0] * 4] * 3), "finite"),
        (np.full((4, 4), 0.93 / 16), r"sum to 1 \(got 0\.93\)"),
        ([["a"] * 4] * 4, "numeric"),
    ],
)
def test_invalid_priors_are_refused(table, match):
    with pytest.raises(ValueError, match=match):
        prior(table)
    with pytest.raises(ValueError, match=match):
        Belief(table)


def test_unknown_prior_name_is_refused():
    with pytest.raises(ValueError, match="'na', 'a'"):
        prior("aggressive")


def test_prior_sum_tolerance_is_tight():
    check_prior(np.full((4, 4), (1 + 5e-7) / 16))
    with pytest.raises(ValueError, match="sum to 1"):
        check_prior(np.full((4, 4), (1 + 1e-5) / 16))


def _random_table(rng):
    p = rng.random((4, 4))
    return p / p.sum()


def test_mixing_is_the_probability_space_formula():
    rng = np.random.default_rng(3)
    p, p0 = _random_table(rng), _random_table(rng)
    p0[1, 2] = 0.0
    p0 /= p0.sum()
    for eps in (0.0, 0.05, 0.5, 1.0):
        with np.errstate(divide="ignore"):
            got = np.exp(mix_with_prior(np.log(p), np.log(p0), eps))
        np.testing.assert_allclose(got, (1 - eps) * p + eps * p0, rtol=1e-13, atol=1e-300)
    with pytest.raises(ValueError, match="epsilon"), np.errstate(divide="ignore"):
        mix_with_prior(np.log(p), np.log(p0), 1.5)


def _hand_posterior(p, p0, q, u_idx, eps):
    """Probability-space Bayes update written out with loops (independent of the vectorised code)."""
    lam = [LAMBDA_VALUES["n"], LAMBDA_VALUES["ln"]]
    post = np.zeros((4, 4))
    for b1 in range(4):
        for b2 in range(4):
            pair = 2 * (b1 // 2) + (b2 // 2)
            lik = 1.0
            for i, b in ((0, b1), (1, b2)):
                w = [math.exp(lam[b % 2] * q[pair, i, a]) for a in range(q.shape[-1])]
                lik *= w[u_idx[i]] / sum(w)
            post[b1, b2] = ((1 - eps) * p[b1, b2] + eps * p0[b1, b2]) * lik
    return post / post.sum()


def test_bayes_update_matches_hand_computation():
    rng = np.random.default_rng(4)
    for _ in range(5):
        p, p0 = _random_table(rng), prior("na")
        q = rng.normal(scale=3.0, size=(4, 2, 5))
        u_idx = rng.integers(0, 5, size=2)
        got = np.exp(update_log_belief(np.log(p), np.log(p0), q, u_idx, 0.05))
        np.testing.assert_allclose(got, _hand_posterior(p, p0, q, u_idx, 0.05), rtol=1e-12)


def test_likelihood_is_batched_consistently():
    rng = np.random.default_rng(5)
    q = rng.normal(size=(3, 2, 4, 2, 5))
    u_idx = rng.integers(0, 5, size=(3, 2, 2))
    batched = action_log_likelihood(q, u_idx)
    assert batched.shape == (3, 2, 4, 4)
    for a in range(3):
        for b in range(2):
            np.testing.assert_array_equal(batched[a, b], action_log_likelihood(q[a, b], u_idx[a, b]))


def test_extreme_q_values_stay_finite_and_normalised():
    q = np.zeros((4, 2, 5))
    q[:, :, 0] = -1e9  # the observed action is absurd under every hypothesis, least so for noisy ones
    lp = update_log_belief(log_prior("a"), log_prior("a"), q, np.array([0, 0]))
    assert np.all(np.isfinite(lp))
    assert np.exp(lp).sum() == pytest.approx(1.0, abs=1e-12)
    assert np.exp(lp[0::2, 0::2]).sum() == pytest.approx(1.0, abs=1e-12)  # both cars noisy (λ = 0.1)


def test_mixing_keeps_every_hypothesis_alive():
    """Evidence that crushes all but one hypothesis: with ε the others keep at least ε·p0 before each update."""
    p0 = prior("na")
    log_p0 = np.log(p0)
    q = np.zeros((4, 2, 5))
    q[0, :, 0] = 200.0  # only pair a_a explains action 0: likelihood ratio <= e^-20 per step and car
    q[1:, :, 0] = -200.0
    eps = 0.05
    lp, lp_pure = log_p0.copy(), log_p0.copy()
    for _ in range(200):
        mixed = np.exp(mix_with_prior(lp, log_p0, eps))
        assert np.all(mixed >= eps * p0 * (1 - 1e-12))
        lp = update_log_belief(lp, log_p0, q, np.array([0, 0]), eps)
        lp_pure = update_log_belief(lp_pure, log_p0, q, np.array([0, 0]), 0.0)
    p, p_pure = np.exp(lp), np.exp(lp_pure)
    assert p_pure[3, 3] == 0.0  # underflows without mixing: that hypothesis is dead
    # with mixing every cell keeps at least ε·p0 · (its likelihood / the best likelihood) after the update
    lik = np.exp(action_log_likelihood(q, np.array([0, 0])))
    assert np.all(p >= eps * p0 * lik / lik.max() * (1 - 1e-9))
    assert np.all(p > 0)
    # and the belief recovers quickly once the evidence turns: a few steps bring (na,ln)^2 back on top
    q_back = np.zeros((4, 2, 5))
    q_back[3, :, 0] = 200.0
    for _ in range(3):
        lp = update_log_belief(lp, log_p0, q_back, np.array([0, 0]), eps)
    assert tuple(empathetic_estimate(lp)) == (3, 3)


def test_marginals_sum_rows_and_columns():
    rng = np.random.default_rng(6)
    p = _random_table(rng)
    m1, m2 = marginals(np.log(p))
    np.testing.assert_allclose(m1, p.sum(axis=1), rtol=1e-13)
    np.testing.assert_allclose(m2, p.sum(axis=0), rtol=1e-13)


# A hand-made table (unnormalised weights / 100). Joint argmax: (0, 3) = ((a,n), (na,ln)).
# Row 2 (car 1 truly (na,n)): max at column 1 (a,ln). Column 3 (car 2 truly (na,ln)): max at row 0 (a,n).
# Row 3 (car 1 truly (na,ln)): max at column 2 (na,n). Column 0 (car 2 truly (a,n)): max at row 3 (na,ln).
HAND = np.array(
    [
        [1.0, 2.0, 3.0, 30.0],
        [5.0, 4.0, 1.0, 2.0],
        [2.0, 10.0, 3.0, 5.0],
        [8.0, 6.0, 12.0, 6.0],
    ]
)
HAND = HAND / HAND.sum()


def test_nonempathetic_conditioning_hand_example():
    lp = np.log(HAND)
    assert tuple(empathetic_estimate(lp)) == (0, 3)
    assert nonempathetic_estimate(lp, 0, 2) == 1
    assert nonempathetic_estimate(lp, 0, 3) == 2
    assert nonempathetic_estimate(lp, 1, 3) == 0
    assert nonempathetic_estimate(lp, 1, 0) == 3
    # batched: several own-β at once
    np.testing.assert_array_equal(nonempathetic_estimate(np.stack([lp] * 4), 0, np.arange(4)), [3, 0, 1, 2])
    np.testing.assert_array_equal(nonempathetic_estimate(np.stack([lp] * 4), 1, np.arange(4)), [3, 2, 3, 0])
    # the θ pairs the cars plan with. Car 1 truly (na,n) = 2, car 2 truly (na,ln) = 3:
    lp1 = lp[None]
    est, pair = planning_estimate(lp1, 0, 1, 2, 0)  # NE car 1: other = (a,ln) -> plans (na, a)
    assert (int(est[0]), THETA_PAIRS[int(pair[0])]) == (0, "na_a")
    est, pair = planning_estimate(lp1, 0, 0, 2, 0)  # E car 1: β̂2 = (na,ln) -> plans (na, na)
    assert (int(est[0]), THETA_PAIRS[int(pair[0])]) == (1, "na_na")
    est, pair = planning_estimate(lp1, 1, 1, 3, 0)  # NE car 2: other = (a,n) -> plans (a, na)
    assert (int(est[0]), THETA_PAIRS[int(pair[0])]) == (0, "a_na")
    est, pair = planning_estimate(lp1, 1, 0, 3, 0)  # E car 2: β̂1 = (a,n) -> plans (a, na)
    assert (int(est[0]), THETA_PAIRS[int(pair[0])]) == (0, "a_na")
    est, pair = planning_estimate(lp1, 1, 2, 3, 1)  # complete: the other's true θ (na)
    assert (int(est[0]), THETA_PAIRS[int(pair[0])]) == (1, "na_na")


def test_ties_break_by_the_fixed_order():
    assert tuple(empathetic_estimate(np.log(np.full((4, 4), 1 / 16)))) == (0, 0)
    t = np.full((4, 4), 1.0)
    t[2, 1] = t[1, 2] = 5.0
    t /= t.sum()
    assert tuple(empathetic_estimate(np.log(t))) == (1, 2)  # row-major first of the two maxima
    t = np.full((4, 4), 1.0)
    t[3, 1] = t[3, 3] = 4.0
    t[1, 3] = t[0, 3] = 4.0
    t /= t.sum()
    assert nonempathetic_estimate(np.log(t), 0, 3) == 1
    assert nonempathetic_estimate(np.log(t), 1, 3) == 0


def test_nearest_grid_index():
    np.testing.assert_array_equal(nearest_grid_index([2.9, 1.5, -7.0, 10.0, 8.5], GRID), [2, 1, 0, 4, 3])


def test_belief_wrapper_equals_functions():
    rng = np.random.default_rng(7)
    b = Belief("a", 0.05)
    lp = log_prior("a")
    for _ in range(5):
        q = rng.normal(scale=5.0, size=(4, 2, 5))
        u = rng.integers(0, 5, size=2)
        b.update(q, u)
        lp = update_log_belief(lp, log_prior("a"), q, u, 0.05)
        np.testing.assert_array_equal(b.log_p, lp)
    assert b.empathetic_estimate() == tuple(int(v) for v in empathetic_estimate(lp))
    assert b.p.sum() == pytest.approx(1.0, abs=1e-12)
    b.reset()
    np.testing.assert_allclose(b.p, prior("a"), rtol=1e-14)


def _boltzmann_sample(q_row, lam, rng):
    z = lam * q_row
    w = np.exp(z - z.max())
    return rng.choice(q_row.size, p=w / w.sum())


def _sample_belief(beta_true, prior_name, eps, seed, n=150):
    """Actions of both cars drawn from their own Boltzmann model at random conflict states."""
    rng = np.random.default_rng(seed)
    vs = AnalyticValueSet()
    d = rng.uniform(24.0, 32.0, size=(n, 2))  # both cars short of the crossing: θ matters
    x = np.stack([d[:, 0], np.full(n, 18.0), d[:, 1], np.full(n, 18.0)], axis=1)
    prev = rng.choice(GRID, size=(n, 2))
    q = action_values(vs, x, np.full(n, 0.5), prev, GRID)
    pair = 2 * (beta_true[0] // 2) + beta_true[1] // 2
    lams = [LAMBDA_VALUES[BETAS[b][1]] for b in beta_true]
    lp0 = log_prior(prior_name)
    lp = lp0.copy()
    for k in range(n):
        u = np.array([_boltzmann_sample(q[k, pair, i], lams[i], rng) for i in (0, 1)])
        lp = update_log_belief(lp, lp0, q[k], u, eps)
    return lp


@pytest.mark.parametrize("beta_true", [(b1, b2) for b1 in range(4) for b2 in range(4)])
def test_pure_bayes_concentrates_on_the_true_beta(beta_true):
    for prior_name in ("na", "a"):
        p = np.exp(_sample_belief(beta_true, prior_name, 0.0, seed=11))
        assert p[beta_true] > 0.99, (prior_name, p.round(3))


@pytest.mark.parametrize("beta_true, prior_name", [((1, 1), "na"), ((3, 3), "a"), ((1, 3), "na"), ((3, 1), "a")])
def test_mixed_belief_concentrates_even_against_a_wrong_prior(beta_true, prior_name):
    lp = _sample_belief(beta_true, prior_name, 0.05, seed=0)
    assert tuple(empathetic_estimate(lp)) == beta_true
    m1, m2 = marginals(lp)
    assert m1[beta_true[0]] > 0.5 and m2[beta_true[1]] > 0.5
