"""Value-network module: gradients, gates on physical positions, persistence, batched sets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from agents.protocols import ValueSet
from agents.value_net import (
    ARCH_PRESETS,
    MODEL_DIR,
    Normalisation,
    ValueModel,
    ValueModelSet,
    ValueNetwork,
    free_value,
    load_value_model,
    load_value_models,
)
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from intersection_env.rewards import terminal_reward

NORM = Normalisation(
    x_mean=(25.0, 18.0, 25.0, 18.0),
    x_scale=(8.0, 4.0, 8.0, 4.0),
    t_mean=1.5,
    t_scale=0.9,
    v_shift=(-200.0, -150.0),
    v_scale=(120.0, 80.0),
)


def _model(
    theta: str = "a_na", arch: str = "default", seed: int = 0, params: GameParams = DEFAULT_PARAMS
) -> ValueModel:
    net = ValueNetwork(theta_pair(theta), params, ARCH_PRESETS[arch], NORM, torch.Generator().manual_seed(seed))
    with torch.no_grad():  # non-zero biases so that every parameter matters
        for b in net.biases:
            b.uniform_(-0.3, 0.3, generator=torch.Generator().manual_seed(seed + 7))
    return ValueModel(theta, net, {"note": "test"})


def _states(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # positions straddle both zones (31-39 m) where gates and features change fastest
    x = rng.uniform([15.0, 8.0, 15.0, 8.0], [45.0, 28.0, 45.0, 28.0], size=(n, 4))
    return x, rng.uniform(0.0, 3.0, size=n)


@pytest.mark.parametrize("arch", ["paper", "default", "per_car", "branches_conflict"])
def test_gradcheck_float64(arch: str) -> None:
    net = _model(arch=arch).network.double()
    x, t = _states(4, seed=1)
    xt = torch.tensor(x, requires_grad=True)
    tt = torch.tensor(t)
    assert torch.autograd.gradcheck(lambda a: net(a, tt), (xt,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


@pytest.mark.parametrize("arch", ["paper", "default", "per_car", "branches_conflict"])
def test_costate_matches_central_differences(arch: str) -> None:
    model = _model(arch=arch)
    model.network.double()
    x, t = _states(40, seed=2)
    lam = model.costate(x, t)
    assert lam.shape == (40, 2, 4)
    h = 1e-5
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        fd = (model(x + e, t) - model(x - e, t)) / (2 * h)
        np.testing.assert_allclose(lam[:, :, k], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_paper_gate_switches_on_physical_position() -> None:
    """With constant experts f1 = A, f2 = B the paper network is η·A + (1 − η)·B, η from metres."""
    model = _model(arch="paper")
    net = model.network
    a, b = np.array([0.5, -0.25]), np.array([-0.4, 0.3])
    with torch.no_grad():
        for w in net.weights:
            w.zero_()
        net.biases[-1][0, 0] = torch.tensor(np.arctanh(a))  # expert 0 = f1 (η), tanh output
        net.biases[-1][1, 0] = torch.tensor(np.arctanh(b))
    exit_, gam = DEFAULT_PARAMS.zone_exit, DEFAULT_PARAMS.sigmoid_sharpness
    d = np.array([20.0, exit_ - 0.1, exit_, exit_ + 0.2, 60.0])
    x = np.column_stack([d, np.full(5, 18.0), np.full(5, 18.0), np.full(5, 18.0)])  # car 2 far behind
    eta = 1.0 / (1.0 + np.exp(-gam * (d - exit_)))
    expected = np.array(NORM.v_shift) + np.array(NORM.v_scale) * (eta[:, None] * a + (1 - eta[:, None]) * b)
    np.testing.assert_allclose(model(x, np.zeros(5)), expected, rtol=1e-5)


def test_per_car_gates_separate_which_car_passed() -> None:
    model = _model(arch="per_car")
    net = model.network
    consts = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]])  # none, car 1, car 2, both passed
    with torch.no_grad():
        for w in net.weights:
            w.zero_()
        for e in range(4):
            net.biases[-1][e, 0] = torch.tensor(consts[e])
    far_before, far_after = 20.0, 60.0
    cases = [((far_before, far_before), 1.0), ((far_after, far_before), 2.0), ((far_before, far_after), 3.0)]
    cases.append(((far_after, far_after), 4.0))
    for (d1, d2), want in cases:
        x, t = np.array([[d1, 17.0, d2, 18.0]]), np.array([1.0])
        v = model(x, t)
        base = free_value(x, t)[0, 0]  # -(17 - 18)^2 / (1 + 2) + α d1
        assert v[0, 0] == pytest.approx(base + NORM.v_shift[0] + NORM.v_scale[0] * want, rel=1e-5)


@pytest.mark.parametrize("theta", ["a_a", "a_na"])
def test_branches_use_the_selected_expert_and_ties_go_to_car_1(theta: str) -> None:
    """Constant experts A (car 1 first), B (car 2 first) and selector logit s₀ − s₁: V̂ = free + gate·(A or B)."""
    model = _model(theta, arch="branches")
    net = model.network
    a, b = np.array([1.0, -2.0]), np.array([-3.0, 0.5])
    x = np.array([[20.0, 18.0, 20.0, 18.0], [20.0, 18.0, 21.0, 17.0], [36.0, 19.0, 33.0, 15.0]])  # 1 symmetric
    t = np.array([0.0, 0.5, 1.0])
    gate = np.prod(1.0 / (1.0 + np.exp(10.0 * (x[:, 0::2] - DEFAULT_PARAMS.zone_exit))), axis=1)[:, None]
    for logit, pick_a in ((2.0, [True] * 3), (-2.0, [theta == "a_a", False, False])):
        with torch.no_grad():
            for w in net.weights:
                w.zero_()
            net.biases[-1][0, 0] = torch.tensor(a)
            net.biases[-1][1, 0] = torch.tensor(b)
            net.biases[-1][2, 0] = torch.tensor([logit, 0.0])
        y = np.where(np.array(pick_a)[:, None], a, b)
        expected = free_value(x, t) + gate * (np.array(NORM.v_shift) + np.array(NORM.v_scale) * y)
        np.testing.assert_allclose(model(x, t), expected, rtol=1e-5)
        np.testing.assert_allclose(ValueModelSet([model]).values(x[None], t[None])[0], expected, rtol=1e-6)


def test_conflict_feature_times_match_a_simulated_car() -> None:
    """Time to cover a distance at full throttle / full braking against stepping the dynamics (dt = 1e-4 s)."""
    from agents.value_net import TIME_CAP, _time_to_cover
    from intersection_env.dynamics import step

    for dist, v, a in [(10.0, 18.0, 10.0), (16.0, 18.0, -5.0), (3.0, 4.0, -5.0), (0.0, 18.0, 10.0)]:
        x, t = np.array([0.0, v, 0.0, 0.0]), 0.0
        while x[0] < dist and x[1] > 0 and t < TIME_CAP:
            x = step(x, np.array([a, 0.0]), 1e-4)
            t += 1e-4
        expected = t if x[0] >= dist else TIME_CAP
        for lib, arr in ((np, np.asarray), (torch, lambda z: torch.tensor(z, dtype=torch.float64))):
            got = float(_time_to_cover(arr([dist]), arr([v]), a, lib)[0])
            assert got == pytest.approx(expected, abs=2e-4), (dist, v, a, lib.__name__)


def test_default_is_free_value_once_a_car_has_passed() -> None:
    """Default gating: after either car is through the zone, V̂ is the closed-form free value."""
    model = _model(arch="default")
    x, t = _states(200, seed=8)
    x[:100, 0] = 60.0  # car 1 well past 38.75 m
    x[100:, 2] = 60.0  # car 2 well past
    np.testing.assert_allclose(model(x, t), free_value(x, t), rtol=1e-5, atol=1e-4)
    inside = x.copy()
    inside[:, [0, 2]] = 36.0  # both in the crossing: the learnt part matters
    assert np.abs(model(inside, t) - free_value(inside, t)).max() > 1.0


def test_free_value_is_the_optimal_solo_value() -> None:
    """Brute force: the best constant acceleration of one car without collision term gives free_value."""
    p = DEFAULT_PARAMS
    v, t = 14.0, 1.2
    tau = p.horizon - t
    u = np.linspace(-5, 10, 300001)
    best = np.max(-(u**2) * tau - (v + u * tau - p.v_ref) ** 2)
    x = np.array([[20.0, v, 20.0, p.v_ref]])
    assert free_value(x, np.array([t]))[0, 0] - p.progress_weight * 20.0 == pytest.approx(best, abs=1e-8)
    assert free_value(x, np.array([p.horizon]))[0] == pytest.approx(terminal_reward(x)[0])


def test_save_load_round_trip(tmp_path) -> None:
    model = _model("na_a", seed=3)
    path = model.save(tmp_path / "na_a.pt")
    assert path.with_suffix(".json").is_file()
    loaded = load_value_model("na_a", tmp_path)
    x, t = _states(50, seed=4)
    np.testing.assert_array_equal(loaded(x, t), model(x, t))
    np.testing.assert_array_equal(loaded.costate(x, t), model.costate(x, t))
    assert loaded.theta_pair == "na_a"
    assert loaded.params == DEFAULT_PARAMS
    assert loaded.arch == model.arch
    assert loaded.metadata["note"] == "test"


def test_refuses_other_game_constants(tmp_path) -> None:
    other = dataclasses.replace(DEFAULT_PARAMS, collision_weight=1e3)
    _model("a_a", params=other).save(tmp_path / "a_a.pt")
    with pytest.raises(ValueError, match=r"other game constants.*collision_weight"):
        load_value_model("a_a", tmp_path)
    assert load_value_model("a_a", tmp_path, params=other).params == other
    # another decision step is the same continuous-time game: the model loads
    finer = dataclasses.replace(other, dt=0.01)
    assert load_value_model("a_a", tmp_path, params=finer).params == other


def test_refuses_corrupted_files(tmp_path) -> None:
    path = _model("a_a").save(tmp_path / "a_a.pt")
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(ValueError, match="corrupted"):
        load_value_model("a_a", tmp_path)
    # a flipped weight byte in an otherwise valid archive is caught by the checksum
    model = _model("a_a")
    model.save(path)
    blob = torch.load(path, weights_only=True)
    blob["state"]["weights.0"][0, 0, 0] += 1e-3
    torch.save(blob, path)
    with pytest.raises(ValueError, match="checksum"):
        load_value_model("a_a", tmp_path)
    path.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match="corrupted"):
        load_value_model("a_a", tmp_path)


def test_missing_and_unknown_theta_pair(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"a_na.*a_na\.pt"):
        load_value_model("a_na", tmp_path)
    with pytest.raises(ValueError, match="accepted: a_a, a_na, na_a, na_na"):
        load_value_model("aggressive", tmp_path)
    _model("a_a").save(tmp_path / "a_na.pt")  # a file under the wrong name
    with pytest.raises(ValueError, match="holds the model of theta pair 'a_a'"):
        load_value_model("a_na", tmp_path)


def test_bad_input_shapes() -> None:
    model = _model()
    with pytest.raises(ValueError, match=r"x must have shape \(N, 4\)"):
        model(np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"t must have shape"):
        model(np.zeros((3, 4)), np.zeros(2))
    models = ValueModelSet([_model("a_a"), _model("na_na", seed=1)])
    with pytest.raises(ValueError, match=r"P=2"):
        models.values(np.zeros((3, 5, 4)), np.zeros((3, 5)))


@pytest.mark.parametrize(("n", "arch"), [(7, "default"), (2000, "default"), (300, "branches_conflict")])
def test_model_set_equals_single_models(tmp_path, n: int, arch: str) -> None:
    for k, name in enumerate(THETA_PAIRS):
        _model(name, arch=arch, seed=10 + k).save(tmp_path / f"{name}.pt")
    models = load_value_models(directory=tmp_path)
    assert isinstance(models, ValueSet)
    assert models.theta_pairs == THETA_PAIRS
    rng = np.random.default_rng(5)
    x = rng.uniform([15.0, 8.0, 15.0, 8.0], [45.0, 28.0, 45.0, 28.0], size=(4, n, 4))
    t = rng.uniform(0.0, 3.0, size=(4, n))
    out = models.values(x, t)
    assert out.shape == (4, n, 2)
    for p, name in enumerate(THETA_PAIRS):
        np.testing.assert_allclose(out[p], models[name](x[p], t[p]), rtol=2e-5, atol=2e-5 * 200)
    with pytest.raises(KeyError, match="holds a_a, a_na, na_a, na_na"):
        models["b_b"]


def test_model_set_refuses_mixed_architectures() -> None:
    with pytest.raises(ValueError, match="share an architecture"):
        ValueModelSet([_model("a_a", arch="paper"), _model("a_na", arch="default")])


@pytest.mark.skipif(not (MODEL_DIR / "a_a.pt").is_file(), reason="no shipped models in agents/models yet")
def test_shipped_models_load_and_agree_with_terminal_reward() -> None:
    """The shipped networks load by default; at t = T they approximate the terminal reward cᵢ(x)."""
    from intersection_env.rewards import terminal_reward

    models = load_value_models()
    assert isinstance(models, ValueSet) and models.theta_pairs == THETA_PAIRS
    for name in THETA_PAIRS:
        meta = models[name].metadata
        assert meta["theta_pair"] == name and meta["game_params"] == DEFAULT_PARAMS.to_dict()
    # states the equilibria end in: both cars beyond the crossing, near the reference speed
    x = np.array([[80.0, 18.0, 75.0, 16.0], [85.0, 20.0, 70.0, 15.0]])
    c = terminal_reward(x)
    v = models["na_na"](x, np.full(2, DEFAULT_PARAMS.horizon))
    np.testing.assert_allclose(v, c, rtol=1e-5, atol=1e-4)
