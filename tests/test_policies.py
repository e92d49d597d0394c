"""Policy objects: the plain env loop, Alg. 1's order of belief update / estimate / action, bad input."""

import copy
import importlib.util
import pickle
import threading
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from agents.belief import log_prior, update_log_belief
from agents.hypotheses import prior
from agents.policies import CompleteInformationPolicy, EmpatheticPolicy, NonEmpatheticPolicy
from agents.q_values import DEFAULT_GRID, action_values, pair_order
from intersection_env.dynamics import step
from intersection_env.params import AGENTS, DEFAULT_PARAMS, THETA_PAIRS, GameParams

P = DEFAULT_PARAMS
GRID = np.array(DEFAULT_GRID)
VS = AnalyticValueSet()


def _obs(agent, x, k, prev_u):
    """The env's observation layout (ego first), float32 as the env emits it."""
    d1, v1, d2, v2 = x
    if agent == "car_1":
        row = [d1, v1, d2, v2, k * P.dt, prev_u[0], prev_u[1]]
    else:
        row = [d2, v2, d1, v1, k * P.dt, prev_u[1], prev_u[0]]
    return np.array(row, dtype=np.float32)


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_plain_env_loop(action_type):
    from intersection_env import environment as env_module

    kwargs = {"action_type": action_type}
    if action_type == "discrete":
        kwargs["action_grid"] = DEFAULT_GRID
    env = env_module.parallel_env(**kwargs)
    policies = {
        "car_1": EmpatheticPolicy(
            "car_1", "a", prior="na", value_set=VS, decision_rule="value", action_type=action_type
        ),
        "car_2": NonEmpatheticPolicy(
            "car_2", "a", prior="na", value_set=VS, decision_rule="value", action_type=action_type
        ),
    }
    for episode in range(2):  # the second episode starts at t = 0: detected as a new episode
        obs, _ = env.reset(seed=episode, options={"theta": (1.0, 1.0)})
        steps = 0
        while env.agents:
            actions = {a: policies[a].act(obs[a]) for a in env.agents}
            for a in AGENTS:
                if action_type == "discrete":
                    assert isinstance(actions[a], int) and 0 <= actions[a] < len(GRID)
                else:
                    assert actions[a].dtype == np.float32 and actions[a].shape == (1,)
                    assert env.action_space(a).contains(actions[a])
            # both cars see the same observations, so they hold the same common belief
            np.testing.assert_array_equal(policies["car_1"].belief, policies["car_2"].belief)
            obs, _, _, _, infos = env.step(actions)
            for a in AGENTS:
                assert infos[a]["applied_action"] == policies[a].log[-1].action
            steps += 1
        assert steps == P.n_steps
        for a in AGENTS:
            assert len(policies[a].log) == P.n_steps
            assert policies[a].estimate in THETA_PAIRS
            assert policies[a].belief.sum() == pytest.approx(1.0, abs=1e-12)


def _drive(policy_pairs, x0, n_steps):
    """Step both policies with observations built here (exact ZOH), returning states and actions."""
    x, prev = np.array(x0, dtype=np.float64), np.zeros(2)
    xs, us = [x], []
    for k in range(n_steps):
        for agent, pol in policy_pairs:
            pol.act(_obs(agent, x, k, prev))
        u = np.array([pol.log[-1].action for _, pol in policy_pairs])
        x = step(x, u, P.dt)
        prev = u
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


def test_alg1_order_by_hand():
    """At step k: Bayes-update with u_{k-1} at x_{k-1} (the kept Q), then estimate, then argmax of Q at x_k."""
    pol = EmpatheticPolicy("car_2", "na", prior="a", value_set=VS, decision_rule="value")
    other = NonEmpatheticPolicy("car_1", "a", prior="a", value_set=VS, decision_rule="value")
    xs, us = _drive([("car_1", other), ("car_2", pol)], (16.0, 18.0, 18.0, 18.0), 12)
    order = pair_order(VS)
    lp0 = log_prior("a")
    lp = lp0.copy()
    for k in range(12):
        x_seen = xs[k].astype(np.float32).astype(np.float64)
        prev = us[k - 1] if k else np.zeros(2)
        q = action_values(VS, x_seen[None], np.array([k * P.dt]), prev[None], GRID)[0][order]
        b1 = np.argmax(lp) // 4  # empathetic: row of the joint argmax = β̂1
        pair = THETA_PAIRS.index(("a" if b1 < 2 else "na") + "_na")  # car 2 plans with (θ̂1, own na)
        assert pol.log[k].planning == THETA_PAIRS[pair]
        assert pol.log[k].action == GRID[np.argmax(q[pair, 1])]
        lp = update_log_belief(lp, lp0, q, np.searchsorted(GRID, us[k]))
    # the policy has not yet seen the last actions: its belief is the one before the final update
    lp_before = lp0.copy()
    for k in range(11):
        x_seen = xs[k].astype(np.float32).astype(np.float64)
        prev = us[k - 1] if k else np.zeros(2)
        q = action_values(VS, x_seen[None], np.array([k * P.dt]), prev[None], GRID)[0][order]
        lp_before = update_log_belief(lp_before, lp0, q, np.searchsorted(GRID, us[k]))
    np.testing.assert_allclose(pol.belief, np.exp(lp_before), rtol=1e-12)


def test_nonempathetic_and_complete_planning_pairs():
    ne = NonEmpatheticPolicy("car_1", "na", lam="n", prior="a", value_set=VS, decision_rule="value")
    ci = CompleteInformationPolicy("car_1", "na", other_theta="a", prior="a", value_set=VS, decision_rule="value")
    _drive([("car_1", ne), ("car_2", ci)], (17.0, 18.0, 17.0, 18.0), 1)
    # NE car 1 conditions on its own row (na, n) = 2 of the prior "a": argmax column (a, ln) -> plans na_a
    p0 = prior("a")
    assert np.argmax(p0[2]) == 1
    assert ne.log[0].planning == "na_a" and ne.log[0].other_theta == "a"
    assert ci.log[0].planning == "na_a" and ci.log[0].other_theta == "a"
    ci2 = CompleteInformationPolicy("car_2", "a", other_theta="na", value_set=VS, decision_rule="value")
    ci2.act(_obs("car_2", (17.0, 18.0, 17.0, 18.0), 0, (0.0, 0.0)))
    assert ci2.estimate == "na_a"


def test_off_grid_observed_actions_use_the_nearest_grid_action():
    x0 = np.array([20.0, 18.0, 21.0, 18.0])
    a = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value")
    b = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value")
    for pol in (a, b):
        pol.act(_obs("car_1", x0, 0, (0.0, 0.0)))
    x1 = x0 + np.array([0.9, 0.0, 0.9, 0.0])
    own = a.log[-1].action
    a.act(_obs("car_1", x1, 1, (own, 7.0)))
    b.act(_obs("car_1", x1, 1, (own, 7.4)))  # the other car is e.g. a continuous learner
    np.testing.assert_array_equal(a.belief, b.belief)
    assert not np.array_equal(a.belief, prior("na"))


def test_new_episode_on_t0_and_reset():
    pol = EmpatheticPolicy("car_1", "na", prior="a", value_set=VS, decision_rule="value")
    _drive(
        [("car_1", pol), ("car_2", EmpatheticPolicy("car_2", "na", prior="a", value_set=VS, decision_rule="value"))],
        (17, 18, 17, 18),
        5,
    )
    assert len(pol.log) == 5 and not np.allclose(pol.belief, prior("a"))
    pol.act(_obs("car_1", (17, 18, 17, 18), 0, (0.0, 0.0)))
    assert len(pol.log) == 1
    np.testing.assert_allclose(pol.belief, prior("a"), rtol=1e-14)
    pol.reset()
    assert pol.log == [] and pol.estimate is None and pol.last_q is None


def test_skipped_or_repeated_steps_raise():
    pol = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value")
    x = (17.0, 18.0, 17.0, 18.0)
    with pytest.raises(RuntimeError, match="step 3"):
        pol.act(_obs("car_1", x, 3, (0.0, 0.0)))
    pol.act(_obs("car_1", x, 0, (0.0, 0.0)))
    with pytest.raises(RuntimeError, match="last step was step 0"):
        pol.act(_obs("car_1", x, 2, (0.0, 0.0)))
    assert len(pol.log) == 1  # the refused call changed nothing


@pytest.mark.parametrize(
    "obs, match",
    [
        (np.zeros(6), "7 finite floats"),
        (np.array([17, 18, 17, 18, 0, 0, np.nan]), "7 finite floats"),
        (np.array([17, 18, 17, 18, 0.02, 0, 0]), "decision time"),
        (np.array([17, 18, 17, 18, 3.0, 0, 0]), "decision time"),
    ],
)
def test_bad_observations_are_refused(obs, match):
    pol = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value")
    with pytest.raises(ValueError, match=match):
        pol.act(obs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"agent": "car_3"}, "agent"),
        ({"theta": "aggressive"}, "theta"),
        ({"lam": "x"}, "lambda"),
        ({"prior": np.ones((4, 4))}, "sum to 1"),
        ({"prior": "b"}, "prior"),
        ({"action_type": "box"}, "action_type"),
        ({"action_grid": (0.0, 20.0)}, "grid"),
        ({"value_set": AnalyticValueSet(theta_pairs=("a_a", "na_na"))}, "lacks theta pair"),
        ({"params": GameParams(collision_weight=1.0)}, "other game constants"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"decision_rule": "greedy"}, "decision rule 'greedy'; accepted: value, costate"),
    ],
)
def test_bad_constructor_arguments_are_refused(kwargs, match):
    args = {"agent": "car_1", "theta": "na", "value_set": VS, "decision_rule": "value", **kwargs}
    with pytest.raises(ValueError, match=match):
        EmpatheticPolicy(**args)


def test_complete_information_needs_the_other_theta():
    with pytest.raises(TypeError):
        CompleteInformationPolicy("car_1", "na", value_set=VS, decision_rule="value")
    with pytest.raises(ValueError, match="other_theta"):
        CompleteInformationPolicy("car_1", "na", other_theta="x", value_set=VS, decision_rule="value")


def test_custom_grid_discrete_index():
    grid = (-3.0, 0.5, 6.0)
    pol = EmpatheticPolicy("car_2", "a", value_set=VS, decision_rule="value", action_grid=grid, action_type="discrete")
    a = pol.act(_obs("car_2", (30.0, 18.0, 30.5, 18.0), 0, (0.0, 0.0)))
    assert isinstance(a, int) and grid[a] == pol.log[-1].action
    q = pol.last_q
    assert q.shape == (4, 2, 3) and a == int(np.argmax(q[THETA_PAIRS.index(pol.estimate), 1]))


MODELS = Path(__file__).resolve().parents[1] / "agents" / "models"
SHIPPED = importlib.util.find_spec("agents.value_net") is not None and all(
    (MODELS / f"{p}.pt").is_file() for p in THETA_PAIRS
)


@pytest.mark.skipif(not SHIPPED, reason="shipped value models not in agents/models yet")
def test_default_value_set_is_the_shipped_models():
    pol = EmpatheticPolicy("car_1", "na", decision_rule="value")
    assert tuple(sorted(pol.value_set.theta_pairs)) == tuple(sorted(THETA_PAIRS))
    a = pol.act(_obs("car_1", (17.0, 18.0, 17.0, 18.0), 0, (0.0, 0.0)))
    assert a.shape == (1,) and float(a[0]) in DEFAULT_GRID


class FlakyValueSet(AnalyticValueSet):
    """Fails on one chosen call, then works again."""

    def __init__(self, fail_at):
        super().__init__()
        self.fail_at = fail_at

    def values(self, x, t):
        if self.calls == self.fail_at:
            self.calls += 1
            raise RuntimeError("value model failed")
        return super().values(x, t)


def test_a_failed_step_leaves_the_policy_unchanged():
    flaky = EmpatheticPolicy("car_1", "a", prior="a", value_set=FlakyValueSet(fail_at=3), decision_rule="value")
    sound = EmpatheticPolicy("car_1", "a", prior="a", value_set=VS, decision_rule="value")
    x, prev = np.array([17.0, 18.0, 17.0, 18.0]), np.zeros(2)
    for k in range(6):
        o = _obs("car_1", x, k, prev)
        if k == 3:
            before = (flaky.log_belief, len(flaky.log))
            with pytest.raises(RuntimeError, match="value model failed"):
                flaky.act(o)
            np.testing.assert_array_equal(flaky.log_belief, before[0])
            assert len(flaky.log) == before[1]
        flaky.act(o)
        sound.act(o)
        assert flaky.log[-1] == sound.log[-1]
        np.testing.assert_array_equal(flaky.belief, sound.belief)
        u = np.array([sound.log[-1].action, 3.0])
        x, prev = step(x, u, P.dt), u


def test_a_mismatched_env_grid_is_reported():
    from intersection_env import environment as env_module

    env = env_module.parallel_env(action_type="discrete", action_grid=DEFAULT_GRID)
    own_grid = (-4.0, 0.0, 2.0, 6.0, 9.0)  # same length, other values: indices mean other accelerations
    policies = {
        a: EmpatheticPolicy(a, "na", value_set=VS, decision_rule="value", action_grid=own_grid, action_type="discrete")
        for a in AGENTS
    }
    obs, _ = env.reset(seed=0)
    with pytest.warns(UserWarning, match="action_grid must be the policy's"):
        for _ in range(5):
            obs, *_ = env.step({a: policies[a].act(obs[a]) for a in env.agents})


# ------------------------------------------------------------------ time from the step count
class RecordingValueSet:
    """Values 0 for every θ pair (so Q is the step reward alone); records the times it is asked about."""

    theta_pairs = THETA_PAIRS

    def __init__(self, params):
        self.params = params
        self.times = []

    def values(self, x, t):
        self.times.append(np.asarray(t, dtype=np.float64)[0, 0])
        return np.zeros((*np.shape(x)[:2], 2))


def test_time_is_the_step_count_not_the_float32_observation():
    """At dt = 1e-4 the float32 t of step 20001 is off k·dt by 2.4e-3·dt: the policy must still decide at k·dt."""
    params = GameParams(dt=1e-4, horizon=2.0002)  # 20002 steps: the old t-snapping failed at step 20001
    n = params.n_steps
    vs = RecordingValueSet(params)
    pol = EmpatheticPolicy("car_1", "na", value_set=vs, decision_rule="value", params=params)
    # the float32 t of the last step is off k·dt by more than the old 1e-3·dt snapping tolerance
    t_last = params.horizon * ((n - 1) / n)
    assert abs(float(np.float32(t_last)) - t_last) > 1e-3 * params.dt
    for k in range(n):
        t32 = params.horizon * (k / n)  # the env's t = T·k/n, emitted as float32 below
        u = pol.log[-1].action if pol.log else 0.0
        pol.act(np.array([17.0, 18.0, 17.0, 18.0, t32, u, 0.0], dtype=np.float32))  # only time matters here
    assert [r.k for r in pol.log] == list(range(n))
    # Q at step k asks the values at t + dt with t = k·dt (the last step uses the terminal reward, no values)
    expected = np.arange(n - 1) * params.dt + params.dt
    np.testing.assert_allclose(np.array(vs.times), expected, rtol=0, atol=1e-12)


def test_an_env_at_another_dt_is_named_in_the_error():
    from intersection_env import environment as env_module

    env = env_module.parallel_env(params=GameParams(dt=0.1))
    pol = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value")  # dt 0.05, the value set's
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step({"car_1": pol.act(obs["car_1"]), "car_2": np.zeros(1, np.float32)})
    with pytest.raises(RuntimeError, match=r"advanced by 0\.1 s.*dt is 0\.05 s.*params=env\.params"):
        pol.act(obs["car_1"])
    # the other way round (env dt 0.05, policy dt 0.1): t = 0.05 is no decision time of the policy
    slow = EmpatheticPolicy("car_1", "na", value_set=VS, decision_rule="value", params=GameParams(dt=0.1))
    env = env_module.parallel_env()
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step({"car_1": slow.act(obs["car_1"]), "car_2": np.zeros(1, np.float32)})
    with pytest.raises(ValueError, match=r"not a decision time.*dt = 0\.1 s.*advanced by 0\.05 s.*GameParams\(dt="):
        slow.act(obs["car_1"])
    assert len(slow.log) == 1  # refused calls change nothing


# ------------------------------------------------------------------ one policy, two threads
class HoldingValueSet(AnalyticValueSet):
    """Holds the ``hold_at``-th values() call until released, so a second thread reliably calls in meanwhile."""

    def __init__(self, hold_at):
        super().__init__()
        self.hold_at = hold_at
        self.inside, self.release = threading.Event(), threading.Event()

    def values(self, x, t):
        if self.calls == self.hold_at and not self.inside.is_set():  # the first caller only
            self.inside.set()
            assert self.release.wait(10), "the test never released the held call"
        return super().values(x, t)


def _episode_observations(n_steps):
    """Observations of car 1 along an episode driven by a serial twin (its own choices fed back), and the twin."""
    twin = EmpatheticPolicy("car_1", "a", prior="na", value_set=VS, decision_rule="value")
    x, prev, observations = np.array([17.0, 18.0, 16.0, 18.0]), np.zeros(2), []
    for k in range(n_steps):
        observations.append(_obs("car_1", x, k, prev))
        twin.act(observations[-1])
        prev = np.array([twin.log[-1].action, 3.0])
        x = step(x, prev, P.dt)
    return observations, twin


def test_a_policy_refuses_a_second_thread_and_the_owner_is_undisturbed():
    observations, twin = _episode_observations(6)
    held = HoldingValueSet(hold_at=2)
    pol = EmpatheticPolicy("car_1", "a", prior="na", value_set=held, decision_rule="value")
    errors = {}

    def owner():
        try:
            for o in observations:
                pol.act(o)
        except Exception as err:  # reported below
            errors["owner"] = err

    def intruder():
        held.inside.wait(10)  # the owner is inside act() at step 2
        try:
            pol.act(_obs("car_1", (20.0, 18.0, 15.0, 18.0), 0, (0.0, 0.0)))  # another episode's first step
        except RuntimeError as err:
            errors["intruder"] = err
        finally:
            held.release.set()

    threads = [threading.Thread(target=owner), threading.Thread(target=intruder)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(20)
    assert "owner" not in errors
    assert "intruder" in errors, "the second thread's call was not refused"
    msg = str(errors["intruder"])
    assert "EmpatheticPolicy(agent='car_1'" in msg and "two threads at once" in msg and "clone()" in msg
    # the owner's episode is exactly the serial one: the refused call left no trace
    assert pol.log == twin.log
    np.testing.assert_array_equal(pol.log_belief, twin.log_belief)
    np.testing.assert_array_equal(pol.last_q, twin.last_q)


def test_clone_is_an_independent_policy_in_the_same_state():
    observations, twin = _episode_observations(6)
    pol = EmpatheticPolicy("car_1", "a", prior="na", value_set=VS, decision_rule="value")
    for o in observations[:3]:
        pol.act(o)
    clone, copied = pol.clone(), copy.copy(pol)
    assert clone.value_set is pol.value_set  # cheap: the read-only value set is shared
    pol.act(_obs("car_1", (20.0, 18.0, 15.0, 18.0), 0, (0.0, 0.0)))  # the original starts another episode
    for other in (clone, copied):
        for o in observations[3:]:
            other.act(o)
        assert other.log == twin.log
        np.testing.assert_array_equal(other.log_belief, twin.log_belief)
    assert len(pol.log) == 1
    np.testing.assert_allclose(pol.belief, prior("na"), rtol=1e-14)
    restored = pickle.loads(pickle.dumps(clone))
    assert restored.log == twin.log and restored.clone().log == twin.log


def test_theta_by_name_or_value():
    """θ 1 and 5 are the names a and na (the one θ parser); a policy built either way decides the same."""
    x = (17.0, 18.0, 17.0, 18.0)
    for value, name in ((1, "a"), (5.0, "na")):
        by_value = CompleteInformationPolicy(
            "car_2", value, other_theta=6.0 - value, value_set=VS, decision_rule="value"
        )
        by_name = CompleteInformationPolicy(
            "car_2", name, other_theta="na" if name == "a" else "a", value_set=VS, decision_rule="value"
        )
        assert by_value.theta == name and by_value.own_beta == by_name.own_beta
        by_value.act(_obs("car_2", x, 0, (0.0, 0.0)))
        by_name.act(_obs("car_2", x, 0, (0.0, 0.0)))
        assert by_value.log == by_name.log
    with pytest.raises(ValueError, match=r"unknown theta 3.*1 \(a\), 5 \(na\)"):
        EmpatheticPolicy("car_1", 3, value_set=VS, decision_rule="value")
