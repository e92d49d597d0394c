"""Drivers of any type for learners: per-episode θ draws, seeded and reproducible, in every env."""

import numpy as np
import pytest
from analytic_values import AnalyticCostateSet

from agents.hypotheses import hypothesis_set
from agents.opponents import make_single_car_env
from intersection_env.params import THETA_LATTICE, THETA_RESOLUTION, theta_pair
from intersection_env.theta_draw import THETA_DISTRIBUTIONS, ThetaDistribution, theta_distribution
from intersection_env.vector import VectorIntersectionEnv


def test_finite_draws_follow_their_weights():
    dist = ThetaDistribution(("a_na", "2_3", (4, 4)), weights=(1, 2, 1))
    assert dist.pairs == ("a_na", "2_3", "4_4") and dist.weights == (0.25, 0.5, 0.25)
    draws = dist.sample(np.random.default_rng(0), 20000)
    counts = [int((draws == theta_pair(p)).all(axis=1).sum()) for p in dist.pairs]
    np.testing.assert_allclose(np.array(counts) / 20000, dist.weights, atol=0.015)  # ~5 standard errors
    assert dist.types == (1.0, 2.0, 3.0, 4.0, 5.0)
    np.testing.assert_array_equal(dist.sample(np.random.default_rng(7), 5), dist.sample(np.random.default_rng(7), 5))


def test_continuous_draws_are_on_the_resolution_grid_inside_the_interval():
    dist = ThetaDistribution(low=1.5, high=2.5)
    draws = dist.sample(np.random.default_rng(1), 5000)
    assert draws.min() >= 1.5 and draws.max() <= 2.5
    steps = draws / THETA_RESOLUTION
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert abs(draws.mean() - 2.0) < 0.02 and draws.std() > 0.25  # uniform on [1.5, 2.5]: sd 0.289


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: ThetaDistribution(()), "at least one"),
        (lambda: ThetaDistribution(("a_a",), weights=(-1,)), "non-negative"),
        (lambda: ThetaDistribution(weights=(1.0,)), "need pairs"),
        (lambda: ThetaDistribution(low=0.5), "low, high"),
        (lambda: theta_distribution("everything"), "accepted: paper, lattice, uniform"),
        (lambda: ThetaDistribution(("7_1",)), "theta pair"),
    ],
)
def test_bad_distributions_are_refused(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_vector_env_draws_per_game_and_episode_and_plays_each_games_theta():
    """Each game's rewards equal those of a one-game env with that game's drawn θ fixed (an independent run)."""
    n = 6
    env = VectorIntersectionEnv(n, theta_distribution="lattice")
    env.reset(seed=11)
    first = env.episode_theta
    assert {f"{a:g}_{b:g}" for a, b in first} <= {n.replace("na", "5").replace("a", "1") for n in THETA_LATTICE}
    plain = VectorIntersectionEnv(n)
    plain.reset(seed=11)
    np.testing.assert_array_equal(env.state, plain.state)  # the θ draw leaves the initial-state streams alone
    rng = np.random.default_rng(0)
    actions = rng.uniform(-5.0, 10.0, (60, n, 2))
    total = np.zeros((n, 2))
    for a in actions:
        _, r, done, _, _ = env.step(a)
        total += r
    assert done.all()
    for i in range(n):
        one = VectorIntersectionEnv(1, theta=tuple(first[i]), x0=plain.state[i])
        one.reset()
        ref = sum(one.step(a[i : i + 1])[1][0] for a in actions)
        np.testing.assert_array_equal(ref, total[i])
    second = env.episode_theta  # the auto-reset drew the next episode's types
    assert not np.array_equal(first, second)
    again = VectorIntersectionEnv(n, theta_distribution="lattice")
    again.reset(seed=11)
    np.testing.assert_array_equal(again.episode_theta, first)  # same seed, same types
    env.theta = "a_na"  # a fixed θ replaces the draws
    assert env.theta_distribution is None and (env.episode_theta == [1.0, 5.0]).all()


def test_single_car_env_retypes_the_opponent_each_episode():
    lattice = hypothesis_set("lattice")
    env = make_single_car_env(
        "empathetic", theta_distribution="lattice", costate_set=AnalyticCostateSet(lattice.theta_pairs)
    )
    assert env.opponent.hypotheses == lattice
    seen = []
    for seed in (0, 1, 2, 0):
        _, info = env.reset(seed=seed)
        theta = info["theta"]
        assert env.base_env.theta == theta  # the env rewards both cars with the drawn types
        assert lattice.thetas[lattice.theta_index(env.opponent.theta)] == theta[1]  # the opponent drives car 2
        seen.append(theta)
    assert seen[0] == seen[3] and len(set(seen)) > 1
    _, info = env.reset(seed=5, options={"theta": (2.0, 3.0)})  # an explicit θ is not redrawn
    assert env.base_env.theta == (2.0, 3.0) and "theta" not in info


def test_a_continuous_distribution_needs_hypotheses_for_a_game_opponent():
    with pytest.raises(ValueError, match="finite theta_distribution"):
        make_single_car_env("empathetic", theta_distribution="uniform")
    assert THETA_DISTRIBUTIONS["paper"].types == (1.0, 5.0)
    # any opponent object takes any distribution: its first pair need not have the paper's names
    env = make_single_car_env(lambda obs: np.array([0.0], np.float32), theta_distribution=["2_3", "4_1"])
    _, info = env.reset(seed=3)
    assert info["theta"] in ((2.0, 3.0), (4.0, 1.0)) and env.base_env.theta == info["theta"]
    env = make_single_car_env(lambda obs: np.array([0.0], np.float32), theta_distribution="uniform")
    assert 1.0 <= env.reset(seed=0)[1]["theta"][0] <= 5.0
