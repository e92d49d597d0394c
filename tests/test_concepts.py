"""The concepts with one home: swapping the cars, symmetric ties, who goes first, θ and empathy parsing."""

import math

import numpy as np
import pytest

from agents.hypotheses import EMPATHY_PAIRS, empathy_pair
from intersection_env.game import first_to_zone, swap_state, symmetric_tie
from intersection_env.params import (
    DEFAULT_PARAMS,
    HELD_OUT_THETA_PAIRS,
    THETA_LATTICE,
    THETA_PAIRS,
    mirror_theta_pair,
    paper_theta_pair,
    parse_theta_pair,
    theta_pair,
    theta_pair_name,
)
from training.cli import THETA_SETS


def test_swap_state_is_the_named_permutation_and_its_own_inverse():
    x = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(swap_state(x), x[:, [2, 3, 0, 1]])
    np.testing.assert_array_equal(swap_state(swap_state(x)), x)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        swap_state(np.zeros(3))


def test_mirror_theta_pair_swaps_the_cars_thetas():
    assert [mirror_theta_pair(n) for n in THETA_PAIRS] == ["a_a", "na_a", "a_na", "na_na"]
    assert all(theta_pair(mirror_theta_pair(n)) == theta_pair(n)[::-1] for n in THETA_PAIRS)
    with pytest.raises(ValueError, match="unknown theta pair"):
        mirror_theta_pair("b_b")


def test_symmetric_tie_needs_equal_theta_positions_and_speeds():
    x = np.array([[17.0, 18.0, 17.0, 18.0], [17.0, 18.0, 17.0, 18.5], [16.0, 18.0, 17.0, 18.0]])
    np.testing.assert_array_equal(symmetric_tie(x, (5.0, 5.0)), [True, False, False])
    np.testing.assert_array_equal(symmetric_tie(x[0], [(1.0, 1.0), (1.0, 5.0)]), [True, False])


def _constant_speed(d1, d2, v=18.0, n=61):
    t = np.linspace(0.0, 3.0, n)
    return t, np.stack([d1 + v * t, np.full(n, v), d2 + v * t, np.full(n, v)], axis=-1)


def test_first_to_zone_by_hand():
    lo = DEFAULT_PARAMS.physical_zone[0]  # 34.25 m
    t, x = _constant_speed(16.0, 17.0)  # car 2 is 1 m ahead at the same speed: it crosses 1/18 s earlier
    assert first_to_zone(t, x) == 2
    assert first_to_zone(t, swap_state(x)) == 1
    # both cross between the same two grid times (1 s steps): the interpolated times decide
    t, x = _constant_speed(lo - 0.81, lo - 0.855, n=4)  # car 1 is 0.045 m closer: it crosses 2.5 ms earlier
    assert first_to_zone(t, x) == 1
    assert first_to_zone(t, swap_state(x)) == 2
    # equal crossing times go to car 1; a car starting inside counts as crossing at t[0]
    t, x = _constant_speed(16.0, 16.0)
    assert first_to_zone(t, x) == 1
    t, x = _constant_speed(40.0, 16.0)
    assert first_to_zone(t, x) == 1
    # nobody reaches the zone: the car further along at the end
    t = np.linspace(0.0, 1.0, 3)
    x = np.zeros((3, 4))
    x[:, 0], x[:, 2] = [0.0, 1.0, 2.0], [0.0, 2.0, 3.0]
    assert first_to_zone(t, x) == 2
    # batched: one answer per trajectory
    stacked = np.stack([_constant_speed(16.0, 17.0)[1], _constant_speed(17.0, 16.0)[1]])
    np.testing.assert_array_equal(first_to_zone(np.linspace(0, 3, 61), stacked), [2, 1])


@pytest.mark.parametrize(
    "spelling", ["a_na", ("a", "na"), ["a", "na"], "a,na", "a na", (1, 5), (1.0, 5.0), "1,5", np.array([1.0, 5.0])]
)
def test_parse_theta_pair_accepts_names_and_numbers(spelling):
    assert parse_theta_pair(spelling) == ("a_na", (1.0, 5.0))


@pytest.mark.parametrize(
    "bad", ["a_b", (0, 2), (1, 6), (1,), "x", 3, None, (1, 5, 5), (1.0004, 2), (True, 2), (math.nan, 2), "2_inf"]
)
def test_parse_theta_pair_refuses_with_what_is_accepted(bad):
    with pytest.raises(ValueError, match="pair name"):
        parse_theta_pair(bad)


def test_every_named_pair_round_trips():
    for name in THETA_PAIRS:
        assert parse_theta_pair(theta_pair(name)) == (name, theta_pair(name))


@pytest.mark.parametrize(
    "spelling, name, pair",
    [
        ((2, 3), "2_3", (2.0, 3.0)),
        ("2,3", "2_3", (2.0, 3.0)),
        ("2_3.0", "2_3", (2.0, 3.0)),
        ("a,3", "1_3", (1.0, 3.0)),  # one named value is not a named pair: the numbers
        ((1.5, 3.5), "1.5_3.5", (1.5, 3.5)),
        ((4.125, 1), "4.125_1", (4.125, 1.0)),
        ("1_5", "a_na", (1.0, 5.0)),  # both named: the name
        (np.array([5.0, 5.0]), "na_na", (5.0, 5.0)),
    ],
)
def test_any_theta_pair_in_the_range_has_one_name_that_gives_its_values_back(spelling, name, pair):
    assert parse_theta_pair(spelling) == (name, pair)
    assert theta_pair(name) == pair
    assert theta_pair_name(*pair) == name
    assert mirror_theta_pair(name) == theta_pair_name(pair[1], pair[0])


def test_only_the_canonical_name_is_a_name():
    with pytest.raises(ValueError, match="spelled '2_3'"):
        theta_pair("2.0_3")
    with pytest.raises(ValueError, match="spelled 'a_na'"):
        theta_pair("1_5")


def test_the_lattice_and_the_held_out_pairs():
    values = [theta_pair(n) for n in THETA_LATTICE]
    assert values == [(float(a), float(b)) for a in range(1, 6) for b in range(1, 6)]
    assert set(THETA_PAIRS) <= set(THETA_LATTICE)
    assert not set(HELD_OUT_THETA_PAIRS) & set(THETA_LATTICE)
    lattice = THETA_SETS["lattice"]
    assert len(lattice) == 15 and {*lattice, *(mirror_theta_pair(n) for n in lattice)} == set(THETA_LATTICE)


def test_the_paper_pairs_parser_names_the_four():
    assert paper_theta_pair((1, 5)) == ("a_na", (1.0, 5.0))
    with pytest.raises(ValueError, match="not one of the paper's pairs"):
        paper_theta_pair("2,3")


def test_empathy_pair_names_and_modes():
    for name, modes in EMPATHY_PAIRS.items():
        assert empathy_pair(name) == (name, modes)
        assert empathy_pair(modes) == (name, modes)
    assert empathy_pair(("complete", "e")) == ("complete_e", ("complete", "e"))
    with pytest.raises(ValueError, match="empathy must be one of"):
        empathy_pair("empathetic")


def test_the_solver_and_nash_package_use_the_game_s_concepts():
    """One home: intersection_env.nash re-exports game.first_to_zone; the solver swaps with game.swap_state."""
    import intersection_env.nash as nash
    from intersection_env import game
    from intersection_env.nash import solver

    assert nash.first_to_zone is game.first_to_zone
    assert not hasattr(solver, "_SWAP") and "first_to_zone" not in solver.__all__
