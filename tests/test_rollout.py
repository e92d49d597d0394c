"""The batched engine equals the env stepped with the policy objects, episode by episode."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from agents.hypotheses import prior
from agents.policies import CompleteInformationPolicy, EmpatheticPolicy, NonEmpatheticPolicy
from agents.q_values import DEFAULT_GRID
from agents.rollout import Scenario, run_scenarios
from intersection_env import environment as env_module
from intersection_env.params import AGENTS, DEFAULT_PARAMS, THETA_PAIRS, THETA_VALUES
from intersection_env.rewards import car_distance, physical_collision

P = DEFAULT_PARAMS
POLICY = {"e": EmpatheticPolicy, "ne": NonEmpatheticPolicy, "complete": CompleteInformationPolicy}

SCENARIOS = [
    Scenario((17.0, 18.0, 17.0, 18.0), "na", ("a", "a"), empathy=("e", "e")),
    Scenario((17.0, 18.0, 17.0, 18.0), "na", ("a", "a"), empathy=("ne", "ne")),
    Scenario((16.0, 18.0, 18.0, 18.0), "a", ("na", "na"), empathy=("e", "e")),
    Scenario((16.0, 18.0, 18.0, 18.0), "a", ("na", "na"), empathy=("ne", "ne")),
    Scenario((15.0, 18.0, 16.0, 18.0), "a", ("a", "a"), empathy=("e", "ne")),
    Scenario((20.0, 18.0, 19.0, 18.0), "na", ("na", "na"), empathy=("ne", "e")),
    Scenario((18.0, 18.0, 17.0, 18.0), "a", ("na", "na"), empathy=("complete", "complete")),
    Scenario((19.0, 18.0, 19.0, 18.0), "na", ("a", "na"), empathy=("e", "complete")),
    Scenario((15.0, 18.0, 20.0, 18.0), "a", ("na", "a"), lam=("n", "ln"), empathy=("ne", "ne")),
    Scenario((18.0, 18.0, 18.0, 18.0), prior(np.full((4, 4), 1 / 16)), ("a", "na"), lam=("ln", "n")),
]


def _policies(s, vs, action_type, grid):
    out = {}
    for i, agent in enumerate(AGENTS):
        kwargs = dict(
            lam=s.lam[i], prior=s.prior, value_set=vs, action_grid=grid, action_type=action_type, decision_rule="value"
        )
        if s.empathy[i] == "complete":
            kwargs["other_theta"] = s.theta[1 - i]
        out[agent] = POLICY[s.empathy[i]](agent, s.theta[i], **kwargs)
    return out


def _env_episode(s, vs, action_type, grid=DEFAULT_GRID):
    """One episode of the real env driven by policy objects in the plain PettingZoo loop."""
    kwargs = {"action_type": action_type}
    if action_type == "discrete":
        kwargs["action_grid"] = grid
    env = env_module.parallel_env(**kwargs)
    policies = _policies(s, vs, action_type, grid)
    obs, _ = env.reset(seed=0, options={"initial_state": s.x0, "theta": tuple(THETA_VALUES[t] for t in s.theta)})
    states, actions, rewards, beliefs = [env.state()[:4]], [], [], []
    while env.agents:
        act = {a: policies[a].act(obs[a]) for a in env.agents}
        beliefs.append([policies[a].belief for a in AGENTS])
        obs, rew, _, _, info = env.step(act)
        states.append(env.state()[:4])
        actions.append([info[a]["applied_action"] for a in AGENTS])
        rewards.append([rew[a] for a in AGENTS])
    env.close()
    return {
        "states": np.array(states),
        "actions": np.array(actions),
        "rewards": np.array(rewards),
        "beliefs": np.array(beliefs),
        "planning": np.array([[THETA_PAIRS.index(r.planning) for r in policies[a].log] for a in AGENTS]).T,
        "other_theta": np.array([[r.other_theta for r in policies[a].log] for a in AGENTS]).T,
    }


@pytest.fixture(scope="module")
def batch():
    return run_scenarios(SCENARIOS, AnalyticValueSet(), decision_rule="value")


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_engine_equals_env_with_policy_objects(batch, action_type):
    vs = AnalyticValueSet()
    for s_i, s in enumerate(SCENARIOS):
        ep = _env_episode(s, vs, action_type)
        np.testing.assert_array_equal(ep["states"], batch.states[s_i], err_msg=f"scenario {s_i}")
        np.testing.assert_array_equal(ep["actions"], batch.actions[s_i], err_msg=f"scenario {s_i}")
        np.testing.assert_allclose(ep["rewards"], batch.rewards[s_i], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(ep["rewards"].sum(axis=0), batch.values[s_i], rtol=1e-12, atol=1e-9)
        # the belief each policy held when deciding at step k is the engine's p_k (bit for bit)
        for i in (0, 1):
            np.testing.assert_array_equal(ep["beliefs"][:, i], batch.beliefs[s_i, :-1])
        np.testing.assert_array_equal(ep["planning"], batch.planning[s_i])
        other_true = np.array([s.theta[1], s.theta[0]])
        np.testing.assert_allclose((ep["other_theta"] == other_true).mean(axis=0), batch.correct[s_i], rtol=1e-15)


def test_the_equivalence_scenarios_exercise_the_estimates(batch):
    """Guard on the test above: estimates change within episodes, E and NE differ, outcomes vary."""
    changes = (np.diff(batch.planning, axis=1) != 0).any(axis=(1, 2))
    assert changes.sum() >= 3
    e_vs_ne = [(0, 1), (2, 3)]
    assert any((batch.planning[a] != batch.planning[b]).any() for a, b in e_vs_ne)
    assert len(np.unique(batch.actions)) == len(DEFAULT_GRID)
    assert 0 < batch.correct.mean() < 1


def test_outcomes_are_recomputed_from_the_trajectories(batch):
    for s_i, s in enumerate(SCENARIOS):
        states = batch.states[s_i]
        assert batch.collision[s_i] == any(bool(physical_collision(x)) for x in states)
        assert batch.min_distance[s_i] == min(float(car_distance(x)) for x in states)
        np.testing.assert_allclose(batch.values[s_i], batch.rewards[s_i].sum(axis=0), rtol=1e-14)
        np.testing.assert_allclose(batch.beliefs[s_i, 0], prior(s.prior), rtol=1e-14)
        np.testing.assert_allclose(batch.beliefs[s_i].sum(axis=(1, 2)), 1.0, rtol=1e-12)
    complete = [i for i, s in enumerate(SCENARIOS) if s.empathy == ("complete", "complete")]
    np.testing.assert_array_equal(batch.correct[complete], 1.0)
    assert batch.social_value.shape == (len(SCENARIOS),)


def test_integrated_values_are_the_trajectories_paid_with_integrated_rewards(batch):
    """values_integrated: the integrated env replaying the batch's actions, and a fine trapezoid by hand."""
    p = DEFAULT_PARAMS
    for s_i, s in enumerate(SCENARIOS):
        env = env_module.parallel_env(theta=tuple(THETA_VALUES[t] for t in s.theta), reward_mode="integrated")
        env.reset(options={"initial_state": s.x0})
        total = np.zeros(2)
        for u in batch.actions[s_i]:
            _, r, *_ = env.step({AGENTS[0]: np.array([u[0]]), AGENTS[1]: np.array([u[1]])})
            total += [r[a] for a in AGENTS]
        np.testing.assert_allclose(batch.values_integrated[s_i], total, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(batch.social_value_integrated, batch.values_integrated.sum(axis=-1))
    # the scenario the modes disagree on most, by hand: 4001-point trapezoid of −b·C along each step's quadratic
    s_i = int(np.argmax(np.abs(batch.social_value - batch.social_value_integrated)))
    assert abs(batch.social_value[s_i] - batch.social_value_integrated[s_i]) > 1.0  # the modes really differ
    theta = np.array([THETA_VALUES[t] for t in SCENARIOS[s_i].theta])
    sub = np.linspace(0.0, p.dt, 4001)
    by_hand = np.zeros(2)
    for x, u in zip(batch.states[s_i, :-1], batch.actions[s_i], strict=True):
        d1 = x[0] + x[1] * sub + 0.5 * u[0] * sub**2
        d2 = x[2] + x[3] * sub + 0.5 * u[1] * sub**2
        g = [
            (1 / (1 + np.exp(-p.sigmoid_sharpness * (d - p.crossing + th * p.car_width / 2))))
            * (1 / (1 + np.exp(p.sigmoid_sharpness * (d - p.zone_exit))))
            for d, th in ((d1, theta[0]), (d2, theta[1]))
        ]
        by_hand += -p.dt * u**2 - p.collision_weight * np.trapezoid(g[0] * g[1], sub)
    x_end = batch.states[s_i, -1]
    by_hand += p.progress_weight * x_end[[0, 2]] - (x_end[[1, 3]] - p.v_ref) ** 2
    np.testing.assert_allclose(batch.values_integrated[s_i], by_hand, rtol=0, atol=1e-2)


def test_one_value_call_per_step():
    vs = AnalyticValueSet()
    run_scenarios(SCENARIOS[:3], vs, decision_rule="value")
    assert vs.calls == P.n_steps - 1  # the last step uses the terminal reward, no value call


def test_the_engine_runs_numpy_blas_on_one_thread_whatever_the_process_allows():
    """OpenBLAS rounds some batched products differently on more threads (a knife-edge episode of the paper's
    evaluation changed with the core count), so a run computes on one BLAS thread and restores the setting."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> list[int]:
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    seen: list[list[int]] = []

    class Recording(AnalyticValueSet):
        def values(self, x, t):
            seen.append(blas_threads())
            return super().values(x, t)

    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        vs = Recording()
        run_scenarios(SCENARIOS[:2], vs, decision_rule="value")
        assert blas_threads() == before
    assert seen and all(all(n == 1 for n in threads) for threads in seen)


def test_sharing_q_between_scenarios_in_the_same_state_changes_nothing(batch):
    plain = run_scenarios(SCENARIOS, AnalyticValueSet(), dedupe=False, decision_rule="value")
    for name in ("states", "actions", "beliefs", "rewards", "planning", "other_theta", "values", "correct"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(batch, name), err_msg=name)


def test_exact_observations_option_and_progress_bar():
    vs = AnalyticValueSet()
    exact = run_scenarios(SCENARIOS[:2], vs, observation_dtype=np.float64, progress=True, decision_rule="value")
    assert exact.states.shape == (2, P.n_steps + 1, 4)
    with pytest.raises(ValueError, match="observation_dtype"):
        run_scenarios(SCENARIOS[:1], vs, observation_dtype=np.int32, decision_rule="value")


def test_a_custom_grid_runs_in_engine_and_env_alike():
    grid = (-5.0, -2.0, 1.0, 4.0, 8.5)
    vs = AnalyticValueSet()
    s = SCENARIOS[0]
    b = run_scenarios([s], vs, grid=grid, decision_rule="value")
    ep = _env_episode(s, vs, "discrete", grid)
    np.testing.assert_array_equal(ep["actions"], b.actions[0])
    assert set(np.unique(b.actions)) <= set(grid)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"x0": (1.0, 2.0, 3.0)}, "x0"),
        ({"x0": (np.nan, 18, 17, 18)}, "x0"),
        ({"theta": ("a", "x")}, "theta"),
        ({"theta": "a"}, "theta"),
        ({"lam": ("ln",)}, "lam"),
        ({"empathy": ("e", "empathetic")}, "empathy"),
        ({"prior": "b"}, "prior"),
        ({"prior": np.full((4, 4), 0.06)}, "sum to 1"),
    ],
)
def test_bad_scenarios_are_refused(kwargs, match):
    args = {"x0": (17.0, 18.0, 17.0, 18.0), **kwargs}
    with pytest.raises(ValueError, match=match):
        Scenario(**args)


def test_bad_engine_arguments_are_refused():
    with pytest.raises(ValueError, match="non-empty list"):
        run_scenarios([], AnalyticValueSet(), decision_rule="value")
    with pytest.raises(ValueError, match="grid"):
        run_scenarios(SCENARIOS[:1], AnalyticValueSet(), grid=(0.0, 12.0), decision_rule="value")
    with pytest.raises(ValueError, match="lacks theta pair"):
        run_scenarios(SCENARIOS[:1], AnalyticValueSet(theta_pairs=("a_a",)), decision_rule="value")


MODELS = Path(__file__).resolve().parents[1] / "agents" / "models"
SHIPPED = importlib.util.find_spec("agents.value_net") is not None and all(
    (MODELS / f"{p}.pt").is_file() for p in THETA_PAIRS
)


@pytest.mark.skipif(not SHIPPED, reason="shipped value models not in agents/models yet")
def test_engine_equals_env_with_the_shipped_models():
    """The default path of the evaluation: shipped networks, engine vs env + policy objects.

    Decisions, trajectories and values must agree exactly; beliefs to float32 precision, because the
    networks evaluate in float32 and a policy's batch of one and the engine's large batch may take
    different (numpy / torch) kernels.
    """
    from agents.policies import default_value_set

    vs = default_value_set()
    batch = run_scenarios(SCENARIOS, vs, decision_rule="value")
    for s_i, s in enumerate(SCENARIOS):
        ep = _env_episode(s, vs, "discrete")
        np.testing.assert_array_equal(ep["actions"], batch.actions[s_i], err_msg=f"scenario {s_i}")
        np.testing.assert_allclose(ep["rewards"].sum(axis=0), batch.values[s_i], rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(ep["states"], batch.states[s_i], err_msg=f"scenario {s_i}")
        np.testing.assert_allclose(ep["beliefs"][:, 0], batch.beliefs[s_i, :-1], rtol=0, atol=1e-5)


def _integrated_by_hand(states, actions, theta, dt, n_sub=20001):
    """∫ f over each held step of length dt by a fine trapezoid along the quadratic paths, plus c(x_K)."""
    p = DEFAULT_PARAMS
    sub = np.linspace(0.0, dt, n_sub)
    total = np.zeros(2)
    for x, u in zip(states[:-1], actions, strict=True):
        d1 = x[0] + x[1] * sub + 0.5 * u[0] * sub**2
        d2 = x[2] + x[3] * sub + 0.5 * u[1] * sub**2
        g = [
            (1 / (1 + np.exp(-p.sigmoid_sharpness * (d - p.crossing + th * p.car_width / 2))))
            * (1 / (1 + np.exp(p.sigmoid_sharpness * (d - p.zone_exit))))
            for d, th in ((d1, theta[0]), (d2, theta[1]))
        ]
        total += -dt * u**2 - p.collision_weight * np.trapezoid(g[0] * g[1], sub)
    x_end = states[-1]
    return total + p.progress_weight * x_end[[0, 2]] - (x_end[[1, 3]] - p.v_ref) ** 2


def test_long_decision_steps_integrate_the_reward_in_pieces():
    """At ΔT = 1 s the integrated value is ∫ f along the held accelerations (a fine trapezoid by hand), which
    one Gauss–Legendre piece per 1 s step misses; the sampled value pays ΔT·f at the decision instants."""
    from dataclasses import replace

    params = replace(DEFAULT_PARAMS, dt=1.0)
    scen = SCENARIOS[:4]
    pieces = run_scenarios(scen, AnalyticValueSet(), params=params, decision_rule="value")
    whole = run_scenarios(scen, AnalyticValueSet(), params=params, max_integration_step=1.0, decision_rule="value")
    assert pieces.states.shape == (4, 4, 4)
    assert np.all(pieces.states[..., [1, 3]] > 0)  # no car stops: the by-hand quadratic paths hold
    np.testing.assert_array_equal(pieces.states, whole.states)  # the decisions never see the integrated reward
    errors_pieces, errors_whole = [], []
    for s_i, s in enumerate(scen):
        theta = np.array([THETA_VALUES[t] for t in s.theta])
        by_hand = _integrated_by_hand(pieces.states[s_i], pieces.actions[s_i], theta, 1.0, 80001)
        np.testing.assert_allclose(pieces.values_integrated[s_i], by_hand, rtol=0, atol=0.05)
        errors_pieces.append(np.abs(pieces.values_integrated[s_i] - by_hand).max())
        errors_whole.append(np.abs(whole.values_integrated[s_i] - by_hand).max())
        # sampled: ΔT·f(x_k, u_k) at the decision instants (the env's rule at this step)
        np.testing.assert_allclose(pieces.values[s_i], pieces.rewards[s_i].sum(axis=0), rtol=1e-14)
    assert max(errors_whole) > 10 * max(max(errors_pieces), 1e-3)  # one piece per 1 s is really too coarse


def test_the_default_step_is_one_piece_bit_for_bit(batch):
    one_piece = run_scenarios(SCENARIOS, AnalyticValueSet(), max_integration_step=10.0, decision_rule="value")
    np.testing.assert_array_equal(one_piece.values_integrated, batch.values_integrated)
    np.testing.assert_array_equal(one_piece.values, batch.values)
    with pytest.raises(ValueError, match="max_integration_step"):
        run_scenarios(SCENARIOS[:1], AnalyticValueSet(), max_integration_step=0.0, decision_rule="value")
