"""Tests of the certified Nash solver (intersection_env.nash) against independent expectations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from intersection_env.dynamics import D1, D2, V1, V2, car_trajectory, step
from intersection_env.nash import (
    NashBVP,
    SolverSettings,
    certify,
    first_to_zone,
    grid_objective,
    initial_guess,
    replay_return,
    solve_nash,
    swap_cars,
    value_gradient,
)
from intersection_env.params import DEFAULT_PARAMS, GameParams, theta_pair
from intersection_env.rewards import collision_term, running_reward, terminal_reward, terminal_reward_gradient

FAST = SolverSettings(guesses=("paper_1", "paper_2"))


# ----------------------------------------------------------------------------- BVP pieces
def _random_bvp_state(rng: np.random.Generator, m: int) -> np.ndarray:
    y = np.empty((8, m))
    y[D1] = rng.uniform(30.0, 40.0, m)  # inside/near the danger zones: non-trivial Hessian
    y[D2] = rng.uniform(30.0, 40.0, m)
    y[V1] = rng.uniform(10.0, 25.0, m)
    y[V2] = rng.uniform(10.0, 25.0, m)
    y[4:8] = rng.uniform(-8.0, 18.0, (4, m))  # λ_v/2 in (−4, 9): inside the bounds, away from the kinks
    return y


def test_fun_jac_and_bc_jac_match_finite_differences():
    rng = np.random.default_rng(0)
    prob = NashBVP(np.array([16.0, 18.0, 17.0, 18.0]), (1.0, 5.0))
    y = _random_bvp_state(rng, 7)
    t = np.linspace(0.0, 3.0, 7)
    jac = prob.fun_jac(t, y)
    eps = 1e-6
    fd = np.zeros_like(jac)
    for k in range(8):
        e = np.zeros((8, 1))
        e[k] = eps
        fd[:, k] = (prob.fun(t, y + e) - prob.fun(t, y - e)) / (2 * eps)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-3)
    ya, yb = y[:, 0], y[:, 1]
    dya, dyb = prob.bc_jac(ya, yb)
    for k in range(8):
        e = np.zeros(8)
        e[k] = eps
        np.testing.assert_allclose(dya[:, k], (prob.bc(ya + e, yb) - prob.bc(ya - e, yb)) / (2 * eps), atol=1e-7)
        np.testing.assert_allclose(dyb[:, k], (prob.bc(ya, yb + e) - prob.bc(ya, yb - e)) / (2 * eps), atol=1e-7)


def test_clip_derivative_is_zero_outside_the_bounds():
    prob = NashBVP(np.array([16.0, 18.0, 17.0, 18.0]), (1.0, 1.0))
    y = _random_bvp_state(np.random.default_rng(1), 3)
    y[5] = [-30.0, 4.0, 30.0]  # λ1[v1]/2 = −15 (clipped), 2 (free), 15 (clipped)
    np.testing.assert_array_equal(prob.fun_jac(None, y)[V1, 5], [0.0, 0.5, 0.0])
    np.testing.assert_array_equal(prob.fun(None, y)[V1], [-5.0, 2.0, 10.0])


# ----------------------------------------------------------------------------- certificate pieces
def test_grid_objective_matches_the_reward_functions_and_its_gradient():
    """Second implementation: roll out with dynamics.step and sum the game's rewards."""
    rng = np.random.default_rng(2)
    n = 300
    dt = DEFAULT_PARAMS.horizon / n
    x0 = np.array([16.0, 18.0, 15.5, 18.0])
    theta = (1.0, 5.0)
    u = np.column_stack([rng.uniform(-5, 10, n), np.full(n, -1.0)])
    xs = [x0]
    for k in range(n):
        xs.append(step(xs[-1], u[k], dt))
    xs = np.array(xs)
    c = collision_term(xs, np.array(theta))
    effort = running_reward(xs[:-1], u, np.array(theta))[:, 0] + DEFAULT_PARAMS.collision_weight * c[:-1]
    trap = dt * (c.sum() - 0.5 * (c[0] + c[-1]))
    expected = dt * effort.sum() - DEFAULT_PARAMS.collision_weight * trap + terminal_reward(xs[-1])[0]
    obj, grad = grid_objective(0, u[:, 0], x0, xs[:, D2], theta)
    assert obj == pytest.approx(expected, rel=1e-10)
    eps = 1e-6
    for j in (0, 77, 150, n - 1):
        e = np.zeros(n)
        e[j] = eps
        fd = (
            grid_objective(0, u[:, 0] + e, x0, xs[:, D2], theta)[0]
            - grid_objective(0, u[:, 0] - e, x0, xs[:, D2], theta)[0]
        ) / (2 * eps)
        assert grad[j] == pytest.approx(fd, rel=1e-4, abs=1e-6)


# ----------------------------------------------------------------------------- closed form
def test_decoupled_linear_quadratic_game_has_the_closed_form_answer():
    """Collision off: each car solves max −∫u² + α d(T) − (v(T) − v_ref)².

    PMP: λ_d ≡ α, λ_v(t) = λ_v(T) + α(T − t), λ_v(T) = −2e with e = v(T) − v_ref, u = λ_v/2.
    Then v(T) = v0 + ∫u gives e = (v0 − v_ref + αT²/4)/(1 + T) (= αT²/(4(1 + T)) when v0 = v_ref).
    A large α makes the progress term visible.
    """
    alpha = 1.0
    params = GameParams(collision_weight=0.0, progress_weight=alpha)
    T, vr = params.horizon, params.v_ref
    x0 = np.array([15.0, 18.0, 17.0, 16.5])
    res = solve_nash(x0, (1.0, 5.0), params, FAST)
    assert res.certified and res.status == 0
    t = np.linspace(0.0, T, 61)
    dense = res.sol(t)
    for car, (di, vi) in enumerate(((D1, V1), (D2, V2))):
        e = (x0[vi] - vr + alpha * T**2 / 4) / (1 + T)
        a = -e + alpha * T / 2  # u(s) = a − (α/2)s
        lam_v = -2 * e + alpha * (T - t)
        np.testing.assert_allclose(dense["costate"][:, car, di], alpha, atol=1e-6)
        np.testing.assert_allclose(dense["costate"][:, car, vi], lam_v, atol=1e-5)
        np.testing.assert_allclose(dense["control"][:, car], lam_v / 2, atol=1e-5)
        np.testing.assert_allclose(dense["x"][-1, vi] - vr, e, atol=1e-6)
        # cross co-states: nothing couples the cars
        others = [k for k in range(4) if k not in (di, vi)]
        np.testing.assert_allclose(dense["costate"][:, car, others], 0.0, atol=1e-9)
        effort = a * a * T - a * alpha * T**2 / 2 + alpha**2 * T**3 / 12
        d_T = x0[di] + x0[vi] * T + a * T**2 / 2 - alpha * T**3 / 12
        assert res.values[car] == pytest.approx(-effort + alpha * d_T - e * e, abs=1e-5)


# ----------------------------------------------------------------------------- the real game
def test_result_is_a_consistent_pontryagin_solution():
    res = solve_nash([19.1, 18.0, 16.0, 18.0], theta_pair("a_na"), settings=FAST)
    assert res.certified and res.success and res.status == 0 and res.method == "bvp"
    assert res.first == 1  # car 1 starts 3.1 m ahead
    end = res.sol([DEFAULT_PARAMS.horizon])
    np.testing.assert_allclose(end["costate"][0], terminal_reward_gradient(end["x"][0]), atol=1e-5)
    np.testing.assert_allclose(end["value"][0], terminal_reward(end["x"][0]), atol=1e-6)
    np.testing.assert_allclose(res.sol(res.t)["x"], res.x)
    np.testing.assert_allclose(res.x[0], [19.1, 18.0, 16.0, 18.0], atol=1e-9)
    # dV_i/dt = −f_i along the solution (values are reward-to-go)
    t = np.linspace(0.5, 2.5, 2001)
    dense = res.sol(t)
    f = running_reward(dense["x"], dense["control"], np.array(theta_pair("a_na")))
    dv = np.gradient(dense["value"], t, axis=0)
    np.testing.assert_allclose(dv, -f, atol=1e-2 * np.abs(f).max())  # np.gradient of a 0.25 ms interpolant


def test_cross_costate_is_the_sensitivity_to_the_other_cars_initial_state():
    """λ1[d2](0), λ1[v2](0) = ∂J1/∂(d2(0), v2(0)) with both control trajectories held (finite difference)."""
    theta = theta_pair("na_na")
    x0 = np.array([17.6, 18.0, 16.5, 18.0])
    res = solve_nash(x0, theta, settings=FAST)
    assert res.certified
    n = 6000
    dt = DEFAULT_PARAMS.horizon / n
    u = res.sol((np.arange(n) + 0.5) * dt)["control"]
    d2 = car_trajectory(x0[D2], x0[V2], u[:, 1], dt)[0]
    tk = dt * np.arange(n + 1)
    eps = 1e-4
    dj_dd = (
        grid_objective(0, u[:, 0], x0, d2 + eps, theta)[0] - grid_objective(0, u[:, 0], x0, d2 - eps, theta)[0]
    ) / (2 * eps)
    dj_dv = (
        grid_objective(0, u[:, 0], x0, d2 + eps * tk, theta)[0]
        - grid_objective(0, u[:, 0], x0, d2 - eps * tk, theta)[0]
    ) / (2 * eps)
    lam = res.costate[0, 0]
    scale = np.abs(res.costate[:, 0]).max()
    assert abs(lam[D2]) > 1.0  # the cars interact: the check is not 0 = 0
    assert lam[D2] == pytest.approx(dj_dd, abs=5e-3 * scale)
    assert lam[V2] == pytest.approx(dj_dv, abs=5e-3 * scale)


def test_swapping_the_cars_swaps_the_values():
    theta = theta_pair("a_na")
    res = solve_nash([19.1, 18.0, 16.0, 18.0], theta, settings=FAST)
    swapped = solve_nash([16.0, 18.0, 19.1, 18.0], theta[::-1], settings=FAST)
    assert res.certified and swapped.certified
    np.testing.assert_allclose(swapped.values, res.values[::-1], rtol=1e-4, atol=1e-3)
    assert {res.first, swapped.first} == {1, 2}
    # swap_cars turns one solve into the other, independent one (whole trajectories, co-states included)
    mirrored = swap_cars(res)
    assert mirrored.first == swapped.first and mirrored.theta == swapped.theta
    t = np.linspace(0.0, DEFAULT_PARAMS.horizon, 61)
    a, b = mirrored.sol(t), swapped.sol(t)
    np.testing.assert_allclose(a["x"], b["x"], atol=2e-3)
    np.testing.assert_allclose(a["value"], b["value"], atol=2e-2)
    np.testing.assert_allclose(a["costate"], b["costate"], atol=0.05 * np.abs(b["costate"]).max())
    np.testing.assert_allclose(mirrored.gains, res.gains[::-1])


def test_symmetric_tie_goes_to_car_1_first_and_stays_certified():
    """θ1 = θ2, d1 = d2: the mirror equilibria tie on V1 + V2; the rule picks car 1 first, an equilibrium."""
    x0 = np.array([16.0, 18.0, 16.0, 18.0])
    theta = theta_pair("a_a")
    settings = SolverSettings(guesses=("paper_2",))  # converges to car 2 first
    raw = solve_nash(x0, theta, settings=replace(settings, symmetric_tie="as_solved"))
    tied = solve_nash(x0, theta, settings=settings)
    assert raw.certified and raw.first == 2
    assert tied.certified and tied.first == 1 and "mirror image" in tied.message
    np.testing.assert_allclose(tied.values, raw.values[::-1])
    assert tied.values[0] > tied.values[1]  # the car that goes first does better
    # an independent certificate of the returned controls (not the swapped numbers of the original)
    cert = certify(lambda tt: tied.sol(tt)["control"], x0, theta, tied.values)
    assert cert.certified
    with pytest.raises(ValueError, match="symmetric_tie"):
        SolverSettings(symmetric_tie="car_2")


def test_both_go_false_equilibrium_converges_but_is_rejected():
    """From symmetric starts (docs/nash.md) the BVP converges to 'both go' (both ≈ −1705); yielding is better."""
    x0 = [15.0, 18.0, 15.0, 18.0]
    theta = theta_pair("a_a")
    bad = solve_nash(x0, theta, settings=SolverSettings(guesses=("const_10_10",)))
    assert bad.status == 1 and not bad.certified and not bad.success
    np.testing.assert_allclose(bad.values, -1705.0, atol=5.0)
    assert np.all(bad.gains > 1000.0)  # each car gains > 1000 by its best response (yielding)
    assert np.all(bad.gains > bad.tolerance)
    assert physical_overlap(bad)
    good = solve_nash(x0, theta, settings=FAST)
    assert good.certified
    assert good.values.sum() > -40.0
    assert not physical_overlap(good)


def physical_overlap(res) -> bool:
    """Both fronts in the physical zone at the same time somewhere on a fine grid."""
    from intersection_env.rewards import physical_collision

    return bool(physical_collision(res.sol(np.linspace(0.0, 3.0, 3001))["x"]).any())


def test_certificate_of_a_perturbed_equilibrium_reports_the_gain():
    """A candidate that is not optimal for car 2 (its control shifted by +1 m/s²) gains ≈ what it lost."""
    theta = theta_pair("a_na")
    x0 = np.array([19.1, 18.0, 16.0, 18.0])
    res = solve_nash(x0, theta, settings=FAST)

    def control(t):
        u = res.sol(t)["control"]
        u[:, 1] += 1.0
        return u

    cert = certify(control, x0, theta, res.values, DEFAULT_PARAMS)
    # the shift costs car 2 about ∫(2u + 1) dt of effort and (3 m/s)² of terminal speed error
    assert not cert.certified
    assert cert.gains[1] > 5.0
    assert np.all(cert.tolerance < 0.1)  # the tolerance does not trust the (now wrong) claimed values
    assert cert.value_mismatch[1] > 5.0
    assert cert.gains[1] == pytest.approx(cert.best_objective[1] - cert.candidate_objective[1])


# ----------------------------------------------------------------------------- small pieces
def test_first_to_zone():
    t = np.linspace(0, 3, 31)
    x = np.zeros((31, 4))
    x[:, D1] = 30 + 2 * t  # reaches 34.25 at 2.125 s
    x[:, D2] = 31 + 2 * t  # at 1.625 s
    assert first_to_zone(t, x) == 2
    x[:, D2] = 20.0  # never
    assert first_to_zone(t, x) == 1


def test_paper_guess_brakes_the_trailer_and_packs_nodes():
    mesh, y = initial_guess("paper_1", [18.0, 18.0, 15.0, 18.0], (1.0, 5.0))
    assert np.all(np.diff(mesh) > 0) and mesh[0] == 0.0 and mesh[-1] == DEFAULT_PARAMS.horizon
    assert np.diff(mesh).min() < 2e-3  # dense nodes around t1, t2
    np.testing.assert_allclose(y[5] / 2, 0.0)  # the leader keeps its speed
    assert y[7, 0] / 2 == DEFAULT_PARAMS.u_min  # the trailer brakes first


def test_bad_input_is_refused_with_a_clear_message():
    with pytest.raises(ValueError, match="x0 must be 4"):
        solve_nash([1.0, 2.0, 3.0], (1.0, 1.0))
    with pytest.raises(ValueError, match="theta"):
        solve_nash([15.0, 18.0, 15.0, 18.0], (1.0, -1.0))
    with pytest.raises(ValueError, match="tol"):
        SolverSettings(tol=1e-2)
    with pytest.raises(ValueError, match="guess"):
        SolverSettings(guesses=("nonsense",))


def _data_case(theta: str, index: int) -> dict[str, np.ndarray]:
    from pathlib import Path

    from training.dataset.format import load_split

    return load_split(Path(__file__).resolve().parents[1] / "data" / "nash", theta, "test").case_points(index)


def test_replay_return_is_what_the_env_pays_for_those_controls():
    """Second implementation: the PettingZoo env stepped with the replay's controls."""
    from intersection_env import parallel_env

    p = _data_case("a_na", 20)
    x = p["x"]
    returns, states = replay_return(p["t"], p["costate"], x[0], theta_pair("a_na"))
    controls = np.diff(states[:, [V1, V2]], axis=0) / DEFAULT_PARAMS.dt
    env = parallel_env(theta=theta_pair("a_na"))
    env.reset(seed=0, options={"initial_state": tuple(x[0])})
    total = np.zeros(2)
    for u in controls:
        _, rew, *_ = env.step({"car_1": np.array([u[0]], np.float32), "car_2": np.array([u[1]], np.float32)})
        total += [rew["car_1"], rew["car_2"]]
    np.testing.assert_allclose(total, returns, rtol=1e-4)


def test_replay_return_converges_to_the_bvp_value_as_the_step_shrinks():
    """Left-point quadrature of the collision term is the only difference: it vanishes with dt."""
    p = _data_case("na_na", 14)  # (17, 17): a close call, collision term matters
    theta = theta_pair("na_na")
    v0 = p["value"][0]
    coarse, _ = replay_return(p["t"], p["costate"], p["x"][0], theta)
    fine, _ = replay_return(p["t"], p["costate"], p["x"][0], theta, replace(DEFAULT_PARAMS, dt=0.001), substeps=4)
    assert np.abs(fine - v0).max() < 1e-3 * np.abs(v0).max()
    assert np.abs(coarse - v0).max() > 5 * np.abs(fine - v0).max()


def test_integrated_replay_pays_the_equilibrium_its_value_at_the_env_step():
    """Integrated rewards leave only the hold of the controls: within 1 % at dt = 0.05 where sampled is not."""
    p = _data_case("na_na", 14)  # (17, 17): a close call, collision term matters
    theta = theta_pair("na_na")
    v0 = p["value"][0].sum()
    sampled, s_states = replay_return(p["t"], p["costate"], p["x"][0], theta)
    integrated, i_states = replay_return(p["t"], p["costate"], p["x"][0], theta, reward_mode="integrated")
    np.testing.assert_array_equal(s_states, i_states)  # the same trajectory, paid two ways
    assert abs(integrated.sum() - v0) < 0.01 * abs(v0) < abs(sampled.sum() - v0)
    with pytest.raises(ValueError, match="reward_mode"):
        replay_return(p["t"], p["costate"], p["x"][0], theta, reward_mode="left_point")


def test_first_asks_for_the_equilibrium_of_one_order():
    """a_a with car 1 ahead by 0.1 m: the game selects car 1 first; `first=2` returns the other certified
    equilibrium (car 2 first on its own trajectory), whose V1 + V2 is smaller; `first=1` is the selection."""
    from intersection_env.game import first_to_zone

    x0, theta = np.array([15.1, 18.0, 15.0, 18.0]), theta_pair("a_a")
    best = solve_nash(x0, theta)
    other = solve_nash(x0, theta, first=2)
    same = solve_nash(x0, theta, first=1)
    assert best.certified and other.certified and same.certified
    assert best.first == 1 and other.first == 2
    assert int(first_to_zone(other.t, other.x)) == 2
    assert other.values.sum() < best.values.sum() - 1.0
    np.testing.assert_allclose(same.values, best.values)
    assert any(c.get("other_order") for c in other.candidates)
    with pytest.raises(ValueError, match="first must be 1, 2 or None"):
        solve_nash(x0, theta, first=3)


def test_value_gradient_is_the_slope_of_certified_values_and_not_the_costate_where_the_cars_interact():
    """∇ₓV_i from :func:`value_gradient` equals central differences of independently solved, certified
    equilibria at x0 ± h·e_v (both cars' speeds); the own-speed co-state λ_i[v_i] is far from it (the other car's
    plan reacts), and once the interaction is over (t = T) the gradient is the co-state, ∇c_i(x(T))."""
    theta, params = theta_pair("a_a"), DEFAULT_PARAMS.remaining(48)  # a state 0.6 s into an evaluation rollout
    x0 = np.array([26.91, 15.25, 29.45, 19.85])
    res = solve_nash(x0, theta, params, FAST)
    assert res.certified
    grad, value = value_gradient(x0, theta, res.t, res.x, res.costate, np.array([0.0, params.horizon]), params)
    np.testing.assert_allclose(value[0], res.values, rtol=1e-4)  # the same equilibrium, re-solved
    h = 0.05
    for k in (V1, V2):
        e = np.zeros(4)
        e[k] = h
        plus, minus = solve_nash(x0 + e, theta, params, FAST), solve_nash(x0 - e, theta, params, FAST)
        assert plus.certified and minus.certified and plus.first == minus.first == res.first
        slope = (plus.values - minus.values) / (2 * h)
        np.testing.assert_allclose(grad[0, :, k], slope, rtol=0.02, atol=0.02)
    for i, own in ((0, V1), (1, V2)):
        assert abs(grad[0, i, own] - res.costate[0, i, own]) > 0.2 * abs(res.costate[0, i, own])
    np.testing.assert_allclose(grad[1], terminal_reward_gradient(res.x[-1], params), atol=1e-3)
    with pytest.raises(ValueError, match="t must increase from 0 to the horizon"):
        value_gradient(x0, theta, res.t[::-1], res.x, res.costate, params=params)
    with pytest.raises(ValueError, match="delta"):
        value_gradient(x0, theta, res.t, res.x, res.costate, params=params, delta=0.0)
