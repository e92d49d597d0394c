"""The visited-state test set (training/dataset/visited.py): sampling, time shift, resume, free value, accuracy."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize

from agents.rollout import run_scenarios
from intersection_env.dynamics import car_trajectory
from intersection_env.game import free_value
from intersection_env.nash import SolverSettings
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, GameParams
from training.dataset.format import load_split
from training.dataset.starts import initial_states
from training.dataset.visited import (
    VisitedConfig,
    build_visited,
    query_states,
    visited_accuracy,
)
from training.dataset.visited_states import on_data_grid
from training.dataset.visited_store import solve_item
from training.evaluation.config import EvalConfig, build_scenarios
from training.io import atomic_savez

ROOT = Path(__file__).resolve().parents[1]
P = DEFAULT_PARAMS
TINY_EVAL = EvalConfig(
    d_values=(15.0, 19.0), priors=("na",), thetas=("a_na",), empathy=("e_e", "complete"), plots=False
)


def _tiny(**kw) -> VisitedConfig:
    base = {"n_states": 5, "n_x0": 4, "n_q": 1, "evaluation": TINY_EVAL}
    return VisitedConfig(**(base | kw))


# ------------------------------------------------------------------------------ sampling
def test_sampling_is_deterministic_per_seed_and_off_the_training_grid():
    config = _tiny()
    a, b = query_states(config), query_states(config)
    for name in ("x", "k", "prev_u", "source", "x0"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    other = query_states(_tiny(seed=config.seed + 1))
    assert not np.array_equal(a.x0, other.x0)
    # fresh x0: uniform box at v0, none within 1e-3 m of a train or test grid point of the Nash data set
    grid = np.concatenate([initial_states("train"), initial_states("test")])
    assert a.x0.shape == (4, 4)
    assert np.all((a.x0[:, [0, 2]] >= P.d0_low) & (a.x0[:, [0, 2]] <= P.d0_high))
    np.testing.assert_array_equal(a.x0[:, [1, 3]], P.v0)
    gap = np.abs(a.x0[:, None, [0, 2]] - grid[None, :, [0, 2]]).max(axis=-1).min()
    assert gap > 1e-3
    assert on_data_grid(grid[[0, 130]], P).all()  # the grid check itself recognises grid points
    # rollout states: t in (0, 1.5], both fronts not past the zone exit, and really reached with those previous
    # actions by an independent rollout of the same scenarios
    assert np.all((a.k >= 1) & (a.k * P.dt <= 1.5 + 1e-9))
    assert np.all(a.x[:, [0, 2]] <= P.zone_exit)
    scenarios, _ = build_scenarios(TINY_EVAL)
    batch = run_scenarios(scenarios, decision_rule="value")
    for x, k, u in zip(a.x, a.k, a.prev_u, strict=True):
        hit = np.all(batch.states[:, k] == x, axis=1) & np.all(batch.actions[:, k - 1] == u, axis=1)
        assert hit.any()
    # distinct query rows
    rows = np.column_stack([a.k, a.x, a.prev_u])
    assert np.unique(rows, axis=0).shape[0] == rows.shape[0]


# ----------------------------------------------------------------------------- time shift
def test_time_shifted_solve_matches_the_full_horizon_equilibrium():
    """V(x, t; T) = V(x, 0; T − t): a solve from x(t_k) with horizon T − t_k continues the stored equilibrium.

    Tolerance 1e-3 on values and 1e-3·max|λ| on co-states: the stored case is float32 (x rounded by ~1e-6 m,
    |λ| ≤ 40, so ~4e-5 in V), and both solves meet a 1e-3 relative collocation tolerance; the observed
    differences are ~2e-5. A wrong shift (horizon T, or T − t_k ± dt) changes V by ≳ 0.1.
    """
    data = load_split(ROOT / "data" / "nash", "a_na", "test")
    case = int(np.flatnonzero((data.x0[:, 0] == 18.0) & (data.x0[:, 2] == 17.0))[0])
    pts = data.case_points(case)
    k = 10
    i = int(np.argmin(np.abs(pts["t"] - k * P.dt)))
    assert abs(pts["t"][i] - k * P.dt) < 1e-6
    _, rec = solve_item(("key", pts["x"][i].tolist(), P.n_steps - k, "a_na", P.to_dict(), {}, None))
    assert rec["certified"]
    np.testing.assert_allclose(rec["values"], pts["value"][i], atol=1e-3)
    lam = pts["costate"][i]
    np.testing.assert_allclose(rec["costate"], lam, atol=1e-3 * np.abs(lam).max())


# --------------------------------------------------------------------------------- resume
def _fake_solve(x0, theta, params, settings):
    """Cheap deterministic stand-in for solve_nash: depends on x0, θ and the horizon; one kind never certifies."""
    x0 = np.asarray(x0)
    values = free_value(x0, 0.0, params) - theta[0] * x0[0] / 10 - params.horizon
    costate = np.broadcast_to(np.arange(8.0).reshape(2, 4) * params.horizon, (1, 2, 4))
    certified = bool(x0[0] < 30.0)
    return SimpleNamespace(
        values=values,
        costate=costate,
        certified=certified,
        status=0 if certified else 1,
        message="fake",
        guess="f",
        seconds=0.0,
    )


class _Interrupt:
    """Solver that is killed (KeyboardInterrupt) at its n-th call."""

    def __init__(self, n: int) -> None:
        self.n, self.calls = n, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == self.n:
            raise KeyboardInterrupt
        return _fake_solve(*args, **kwargs)


def _outputs(directory: Path) -> dict[str, bytes]:
    files = {p.name: p.read_bytes() for p in sorted(directory.glob("*.npz"))}
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest.pop("times")
    files["manifest"] = json.dumps(manifest, sort_keys=True).encode()
    return files


def test_resume_after_interruption_gives_identical_files(tmp_path):
    config = _tiny(n_states=3, n_x0=2, n_q=1, theta_pairs=("a_na", "na_na"))
    killed = _Interrupt(4)
    with pytest.raises(KeyboardInterrupt):
        build_visited(tmp_path / "a", config, workers=1, progress=False, solver=killed)
    assert len(list((tmp_path / "a" / "cache").glob("*.json"))) == 3 + 1  # three solves + settings stamp
    assert not list((tmp_path / "a").glob("*.npz"))
    counting = _Interrupt(0)
    manifest = build_visited(tmp_path / "a", config, workers=1, progress=False, solver=counting)
    assert counting.calls == manifest["counts"]["n_solves"] - 3  # what was done is not solved again
    fresh = build_visited(tmp_path / "b", config, workers=1, progress=False, solver=_fake_solve)
    assert fresh["counts"] == manifest["counts"]
    assert _outputs(tmp_path / "a") == _outputs(tmp_path / "b")
    # Q uses each car's own value at x⁺ plus dt·f_i: check one entry against the fake solver by hand
    with np.load(tmp_path / "a" / "a_na.npz") as d:
        x, k, u_prev, q = d["x"][0], int(d["k"][0]), d["prev_u"][0], d["q"][0]
    from intersection_env.dynamics import step
    from intersection_env.rewards import running_reward

    u = np.array([DEFAULT_ACTION_GRID[2], u_prev[1]])
    horizon = round((P.n_steps - k - 1) * P.dt, 12)
    shifted = GameParams(horizon=horizon)
    v_next = _fake_solve(step(x, u, P.dt), (1.0, 5.0), shifted, None).values[0]
    expected = P.dt * running_reward(x, u, (1.0, 5.0))[0] + v_next
    assert q[0, 2] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # a directory made with other solver settings is refused
    with pytest.raises(ValueError, match="other game constants or solver settings"):
        build_visited(tmp_path / "a", config, workers=1, progress=False, settings=SolverSettings(tol=5e-4))


# ----------------------------------------------------------------------------- free value
def _solo_optimum(d: float, v: float, t: float, params: GameParams, n: int = 40) -> float:
    """Numerical solo optimum: n piecewise-constant accelerations in [u_min, u_max], exact ZOH dynamics."""
    tau = params.horizon - t
    h = tau / n

    def neg(u: np.ndarray) -> float:
        dd, vv = car_trajectory(d, v, u, h)
        return float(h * (u @ u) - params.progress_weight * dd[-1] + (vv[-1] - params.v_ref) ** 2)

    res = minimize(neg, np.zeros(n), method="L-BFGS-B", bounds=[(params.u_min, params.u_max)] * n, tol=1e-14)
    return -res.fun


@pytest.mark.parametrize(
    ("d", "v", "t"),
    [(20.0, 21.0, 0.0), (30.0, 15.0, 1.0), (25.0, 0.0, 2.5), (25.0, 30.0, 2.5), (40.0, 18.0, 3.0)],
    ids=["unclipped-fast", "unclipped-slow", "clipped-at-u_max", "clipped-at-u_min", "at-T"],
)
def test_free_value_equals_the_numerical_solo_optimum(d, v, t):
    expected = _solo_optimum(d, v, t, P) if t < P.horizon else P.progress_weight * d - (v - P.v_ref) ** 2
    x = np.array([d, v, 17.0, 18.0])
    got = free_value(x, t, P)
    assert got.shape == (2,)
    assert got[0] == pytest.approx(expected, abs=1e-6)
    tau = P.horizon - t
    if abs(v - P.v_ref) / (1 + tau) <= 5.0:  # unclipped: the closed form −e²/(1+τ) + α·d(T)
        u = -(v - P.v_ref) / (1 + tau)
        assert got[0] == pytest.approx(-((v - P.v_ref) ** 2) / (1 + tau) + 1e-6 * (d + v * tau + u * tau**2 / 2))


# ------------------------------------------------------------------------------- accuracy
class _LinearModel:
    """V̂1 = 20·(v1 − 18) − 10, V̂2 = −0.5·(d2 − 30): constant co-states."""

    grad = np.array([[0.0, 20.0, 0.0, 0.0], [0.0, 0.0, -0.5, 0.0]])

    def __call__(self, x, t):
        x = np.asarray(x)
        return np.stack([20.0 * (x[..., 1] - 18.0) - 10.0, -0.5 * (x[..., 2] - 30.0)], axis=-1)

    def costate(self, x, t):
        return np.broadcast_to(self.grad, (len(x), 2, 4)).copy()


class _LinearSet:
    theta_pairs = ("a_na",)
    params = DEFAULT_PARAMS

    def __init__(self) -> None:
        self.model = _LinearModel()

    def __getitem__(self, name):
        return self.model

    def values(self, x, t):
        return self.model(x, t)


def _hand_set() -> dict[str, np.ndarray]:
    """Three rollout states (one uncertified), two with exact Q, two fresh x0 (one uncertified)."""
    nan = math.nan
    x = np.array([[20.0, 18.0, 25.0, 18.0], [22.0, 18.5, 27.0, 18.0], [21.0, 18.0, 40.0, 18.0]])
    value = np.array([[-9.0, 2.0], [-1.0, 1.0], [100.0, 100.0]])  # row 2 not certified: not ground truth
    lam = np.zeros((3, 2, 4))
    lam[0, 0] = [0, 16, 0, 3]  # off by (0, 4, 0, −3): norm 5
    lam[0, 1] = [0, 0, -0.5, 0]
    lam[1, 0] = [0, 20, 0, 0]  # car 2's λ is 0 here: off by 0.5
    q = np.array(
        [
            [[0, 1, 2, 3, 5], [0, 1, 5, 2, 3]],  # car 1: exact best u = 10 (network agrees); car 2: exact 3 vs net 0
            [[0, 0, 0, 0, 0.05], [0, 0, 9, 0, 0]],  # car 1: gap 0.05 ≤ 0.1; car 2: an uncertified x⁺ solve
        ],
        dtype=float,
    )
    q_cert = np.ones((2, 2, 5), dtype=bool)
    q_cert[1, 1, 3] = False
    return {
        "theta": np.array([1.0, 5.0]),
        "grid": np.array(DEFAULT_ACTION_GRID),
        "x": x,
        "t": np.full(3, 0.5),
        "k": np.full(3, 10),
        "prev_u": np.zeros((3, 2)),
        "source": np.array(["s"] * 3),
        "value": value,
        "costate": lam,
        "certified": np.array([True, True, False]),
        "x0": np.array([[16.0, 18.0, 17.0, 18.0], [15.5, 18.0, 19.5, 18.0]]),
        "x0_value": np.array([[-8.0, 6.5], [nan, nan]]),
        "x0_costate": np.zeros((2, 2, 4)),
        "x0_certified": np.array([True, False]),
        "q_rows": np.array([0, 1]),
        "q": q,
        "q_certified": q_cert,
    }


def test_visited_accuracy_against_a_hand_computation(tmp_path):
    atomic_savez(tmp_path / "a_na.npz", _hand_set())
    acc = visited_accuracy(_LinearSet(), tmp_path)
    assert set(acc) == {"a_na"}
    a = acc["a_na"]
    # V̂ = (−10, 2.5), (0, 1.5) against (−9, 2), (−1, 1): errors 1 + 0.5 + 1 + 0.5 over 9 + 2 + 1 + 1
    assert a["visited_value_rel_mae"] == pytest.approx(3.0 / 13.0)
    assert a["visited_costate_rel_err"] == pytest.approx((5.0 + 0.5) / (math.sqrt(16**2 + 3**2) + 0.5 + 20.0))
    # V_free ≈ 1e-4 at v = 18 and −0.25/3.5 at v1 = 18.5: violations are V̂2 = 2.5, V̂1 = 0, V̂2 = 1.5 of 6
    assert a["visited_free_value_violations"] == pytest.approx(3.0 / 6.0)
    # usable triples: row 0 both cars; network argmax is u = 10 for car 1 (−u² + 20u) and u = 0 for car 2
    assert a["n_q_triples"] == 2
    assert a["visited_q_agreement"] == pytest.approx(0.5)
    # car 2 of row 0 plays u = 0 (exact Q 1) where u = 3 is worth 5: it loses 4; car 1 loses nothing
    assert (a["visited_q_regret_mean"], a["visited_q_regret_max"]) == pytest.approx((2.0, 4.0))
    # x0: V̂ = (−10, 6.5) against (−8, 6.5)
    assert a["x0_value_rel_mae"] == pytest.approx(2.0 / 14.5)
    assert (a["n_states"], a["n_x0"]) == (2, 1)


def test_pooled_visited_sets_count_every_state_and_triple_once(tmp_path):
    """Two sets pooled: the errors are sums over both sets' states (by hand), the Q triples of both count, and the
    second set's exact-Q rows are re-indexed into the pooled states."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    atomic_savez(tmp_path / "a" / "a_na.npz", _hand_set())
    # set b: the first state only, its car 2 now best at u = 0 (the network's choice), x0 as in a
    b = _hand_set()
    for key in ("x", "t", "k", "prev_u", "source", "value", "costate", "certified"):
        b[key] = b[key][:1]
    b["q_rows"], b["q"], b["q_certified"] = np.array([0]), b["q"][:1].copy(), b["q_certified"][:1]
    b["q"][0, 1] = [1, 5, 0, 2, 3]  # grid (−5, 0, 3, 7, 10): u = 0 best
    atomic_savez(tmp_path / "b" / "a_na.npz", b)
    pooled = visited_accuracy(_LinearSet(), [tmp_path / "a", tmp_path / "b"])["a_na"]
    # values: a's errors 3 over 13 (the hand computation above), b's state 0 again: 1 + 0.5 over 9 + 2
    assert pooled["visited_value_rel_mae"] == pytest.approx(4.5 / 24.0)
    # triples: a's two (one agrees, car 2 loses 4), b's two (both agree)
    assert pooled["n_q_triples"] == 4
    assert pooled["visited_q_agreement"] == pytest.approx(0.75)
    assert (pooled["visited_q_regret_mean"], pooled["visited_q_regret_max"]) == pytest.approx((1.0, 4.0))
    assert (pooled["n_states"], pooled["n_x0"]) == (3, 2)
    assert pooled["x0_value_rel_mae"] == pytest.approx(4.0 / 29.0)
    # each set's Q agreement beside, as each set alone gives it: a 1 of 2, b 2 of 2
    assert pooled["n_q_triples_by_set"] == {"a": 2, "b": 2}
    assert pooled["visited_q_agreement_by_set"] == {"a": 0.5, "b": 1.0}
    for name in ("a", "b"):
        alone = visited_accuracy(_LinearSet(), tmp_path / name)["a_na"]
        assert "n_q_triples_by_set" not in alone
        assert pooled["visited_q_agreement_by_set"][name] == alone["visited_q_agreement"]
    # sets of different action grids are not pooled
    b["grid"] = b["grid"] + 1.0
    atomic_savez(tmp_path / "b" / "a_na.npz", b)
    with pytest.raises(ValueError, match="differ in grid"):
        visited_accuracy(_LinearSet(), [tmp_path / "a", tmp_path / "b"])


# ------------------------------------------------------------------------------------ CLI
@pytest.mark.parametrize(
    ("flags", "line"),
    [
        (["--n-states", "2", "--n-q", "5"], "--n-q must be <= --n-states = 2 (got 5)"),
        (["--n-x0", "-1"], "--n-x0 must be an integer >= 0 (got -1)"),
        (["--seed", "-3"], "--seed must be a non-negative integer (got -3)"),
        (["--n-states", "0"], "--n-states: invalid whole number >= 1 value: '0'"),
        (["--t-max", "nan"], "--t-max: invalid number > 0 value: 'nan'"),
        (["--workers", "0"], "--workers: invalid whole number >= 1 value: '0'"),
    ],
)
def test_cli_refuses_bad_sizes_with_a_clear_message(tmp_path, capsys, flags, line):
    """Every size is checked before anything runs, in one line naming the flag (the config's own check or the
    flag's parser), and nothing is written."""
    from training.__main__ import main

    assert main(["visited", "--out", str(tmp_path / "v"), "--no-progress", *flags]) == 2
    assert _error_line(capsys).startswith(f"error: {line}")
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------- output directory
def _tree(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _nash_data_set(directory: Path) -> Path:
    """A Nash data set of one case (what `generate` writes: manifest.json and cases/)."""
    from training.dataset.format import new_manifest, write_case, write_manifest

    t = np.linspace(0.0, 3.0, 4)
    rel = write_case(directory, "a_a/test_000", t, np.ones((4, 4)), np.zeros((4, 2, 4)), np.zeros((4, 2)))
    entry = {"theta": "a_a", "split": "test", "x0": [15.0, 18.0, 15.0, 18.0], "certified": True, "file": rel}
    write_manifest(directory, new_manifest(P, {}, "test") | {"cases": {"a_a/test_000": entry}})
    return directory


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_visited_never_writes_into_a_nash_data_set_even_with_force(tmp_path, capsys):
    """`visited --out <a Nash data set>` is refused without --force (the directory holds another kind of data), and
    with --force too: the data set's manifest.json would be replaced. Nothing is written either way."""
    from training.__main__ import main

    nash = _nash_data_set(tmp_path / "nash")
    before = _tree(nash)
    args = ["visited", "--out", str(nash), "--n-states", "2", "--n-x0", "0", "--n-q", "0", "--workers", "1"]
    assert main([*args, "--no-progress"]) == 2
    line = _error_line(capsys)
    assert f"--out {nash}" in line and "visited-state set" in line and "--force" in line
    assert main([*args, "--no-progress", "--force"]) == 2
    line = _error_line(capsys)
    assert f"--out {nash}" in line and "manifest.json" in line and "never replaces" in line
    assert _tree(nash) == before and sorted(p.name for p in nash.iterdir()) == ["cases", "manifest.json"]


def test_visited_default_out_is_not_the_shipped_set():
    """Run from the repository, the default --out must not be the shipped data/visited (rebuilding with other sizes
    would replace it): it is a directory under the current one."""
    from training.__main__ import command_parser

    out = Path(command_parser("visited").parse_args(["visited"]).out)
    assert not out.is_absolute()
    assert (ROOT / out).resolve() != (ROOT / "data" / "visited").resolve()
    assert not (ROOT / out).resolve().is_relative_to((ROOT / "data").resolve())


def test_visited_refuses_a_foreign_directory_and_other_settings_without_force(tmp_path, capsys):
    from training.__main__ import main

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert (
        main(["visited", "--out", str(foreign), "--n-states", "2", "--n-x0", "0", "--n-q", "0", "--no-progress"]) == 2
    )
    assert f"--out {foreign}" in _error_line(capsys)
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]

    config = _tiny(n_states=3, n_x0=1, n_q=1, theta_pairs=("a_na",))
    out = tmp_path / "set"
    build_visited(out, config, workers=1, progress=False, solver=_fake_solve)
    again = build_visited(out, config, workers=1, progress=False, solver=_fake_solve)  # same settings: a resume
    assert again["times"]["solved_this_run"] == 0
    before = _tree(out)
    other = _tiny(n_states=4, n_x0=1, n_q=1, theta_pairs=("a_na",))
    with pytest.raises(ValueError, match=r"other settings \(n_states 3 -> 4\).*--force"):
        build_visited(out, other, workers=1, progress=False, solver=_fake_solve)
    assert _tree(out) == before
    manifest = build_visited(out, other, workers=1, progress=False, solver=_fake_solve, force=True)
    assert manifest["counts"]["n_states"] == 4
    assert json.loads((out / "manifest.json").read_text())["config"]["n_states"] == 4
    # --force writes into a foreign directory, next to what is there
    build_visited(foreign, config, workers=1, progress=False, solver=_fake_solve, force=True)
    assert (foreign / "notes.txt").read_text() == "mine" and (foreign / "a_na.npz").is_file()


def test_a_second_visited_writer_is_refused(tmp_path, capsys):
    from lock_holder import held_by_another_process

    from training.__main__ import main
    from training.io import DirectoryBusy

    out = tmp_path / "set"
    with held_by_another_process(out) as pid:
        with pytest.raises(DirectoryBusy, match=f"PID {pid}"):
            build_visited(out, _tiny(theta_pairs=("a_na",)), workers=1, progress=False, solver=_fake_solve)
        args = ["visited", "--out", str(out), "--n-states", "2", "--n-x0", "0", "--n-q", "0", "--no-progress"]
        assert main(args) == 2
        assert f"PID {pid}" in _error_line(capsys)
    assert [p.name for p in out.iterdir()] == []
