"""Value-network module: gradients, gates on physical positions, persistence, batched sets."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.protocols import ValueSet
from agents.value_net import (
    ARCH_PRESETS,
    FORMAT_NAME,
    MODEL_DIR,
    ArchConfig,
    Normalisation,
    ValueModel,
    ValueModelSet,
    ValueNetwork,
    load_value_model,
    load_value_models,
    seed_model_dir,
    swap_twin,
)
from intersection_env.game import free_value as free_value_bound
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair

ROOT = Path(__file__).resolve().parents[1]
NORM = Normalisation(
    x_mean=(25.0, 18.0, 25.0, 18.0),
    x_scale=(8.0, 4.0, 8.0, 4.0),
    t_mean=1.5,
    t_scale=0.9,
    v_shift=(0.5, -1.0),
    v_scale=(30.0, 10.0),
)


def _arch_for(theta: str) -> str:
    """The shipped models' architecture of a θ pair: swap-symmetric when θ1 = θ2."""
    return "branched_mirror" if theta in ("a_a", "na_na") else "branched"


def _model(
    theta: str = "a_na", arch: str | None = None, seed: int = 0, params: GameParams = DEFAULT_PARAMS
) -> ValueModel:
    arch = arch or _arch_for(theta)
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


ARCHS = ["branched", "branched_mirror"]


def _theta_for(arch: str) -> str:
    return "a_a" if ARCH_PRESETS[arch].mirror else "a_na"  # a mirror net needs θ1 = θ2


@pytest.mark.parametrize("arch", ARCHS)
def test_gradcheck_float64(arch: str) -> None:
    net = _model(_theta_for(arch), arch=arch).network.double()
    x, t = _states(4, seed=1)
    xt = torch.tensor(x, requires_grad=True)
    tt = torch.tensor(t)
    assert torch.autograd.gradcheck(lambda a: net(a, tt), (xt,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


@pytest.mark.parametrize("arch", ARCHS)
def test_costate_matches_central_differences(arch: str) -> None:
    model = _model(_theta_for(arch), arch=arch)
    model.network.double()
    x, t = _states(40, seed=2)
    lam = model.costate(x, t)
    assert lam.shape == (40, 2, 4)
    h = 1e-5
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        fd = (model(x + e, t) - model(x - e, t)) / (2 * h)
        # + 1e-8: the finite-difference noise floor (values ~1e2, h = 1e-5) where a column is only α = 1e-6
        np.testing.assert_allclose(lam[:, :, k], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-8)


def test_save_load_round_trip(tmp_path) -> None:
    model = _model("na_a", seed=3)
    path = model.save(tmp_path / "na_a.pt")
    assert path.with_suffix(".json").is_file()
    loaded = load_value_model("na_a", tmp_path)
    x, t = _states(50, seed=4)
    np.testing.assert_array_equal(loaded(x, t), model(x, t))
    np.testing.assert_array_equal(loaded.costate(x, t), model.costate(x, t))
    assert loaded.theta_pair == "na_a"
    for spelling in (("na", "a"), "na,a", (5, 1), "5,1"):  # the one θ parser: names and numbers
        assert load_value_model(spelling, tmp_path).theta_pair == "na_a"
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


def test_torch_loading_advice_never_reaches_the_user(tmp_path) -> None:
    """A .pt that holds arbitrary objects is refused as not a model of this project, without torch's advice."""
    path = tmp_path / "a_a.pt"
    torch.save({"format": FORMAT_NAME, "format_version": 1, "state": argparse.Namespace(a=1)}, path)
    with pytest.raises(ValueError) as err:
        load_value_model("a_a", tmp_path)
    msg = str(err.value)
    assert str(path) in msg and "not a valid model file of this project" in msg
    assert "weights_only" not in msg and "\n" not in msg


def test_truncated_and_missing_files_name_the_file_in_one_line(tmp_path) -> None:
    path = _model("a_a").save(tmp_path / "a_a.pt")
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError) as err:
        load_value_model("a_a", tmp_path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    path.unlink()
    with pytest.raises(FileNotFoundError, match=str(path)):
        load_value_model("a_a", tmp_path)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("weights_sha256", "0" * 64),
        ("theta_pair", "na_na"),
        ("arch", dataclasses.replace(ARCH_PRESETS["branched_mirror"], hidden=8).to_dict()),
        ("train_config", None),  # a key the .pt does not have
    ],
)
def test_sidecar_that_contradicts_its_model_is_an_error_naming_both(tmp_path, key: str, value) -> None:
    path = _model("a_a").save(tmp_path / "a_a.pt")
    side = path.with_suffix(".json")
    assert load_value_model("a_a", tmp_path).theta_pair == "a_a"  # as written: consistent
    meta = json.loads(side.read_text())
    meta[key] = value
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError) as err:
        load_value_model("a_a", tmp_path)
    msg = str(err.value)
    assert str(path) in msg and str(side) in msg and key in msg and "\n" not in msg


def test_sidecar_unreadable_is_an_error_and_absent_is_fine(tmp_path) -> None:
    model = _model("a_a")
    path = model.save(tmp_path / "a_a.pt")
    side = path.with_suffix(".json")
    side.write_text("{not json")
    with pytest.raises(ValueError, match=r"sidecar .*a_a\.json.*not JSON"):
        load_value_model("a_a", tmp_path)
    side.unlink()  # the .pt is self-contained
    x, t = _states(5)
    np.testing.assert_array_equal(load_value_model("a_a", tmp_path)(x, t), model(x, t))


def test_removed_architectures_are_refused_and_the_shipped_records_load() -> None:
    """The architecture record of every shipped file is what this code writes; legacy ``conflict_features: false``
    is accepted; an entry with another value than the one architecture has (or a file from before an entry existed,
    which meant the other value) is refused, saying it is no longer supported."""
    for path in sorted(MODEL_DIR.glob("**/*.json")):
        stored = json.loads(path.read_text())["arch"]
        arch = ArchConfig.from_dict(stored)
        assert arch.to_dict() == stored, path
        assert ArchConfig.from_dict({**stored, "conflict_features": False}) == arch
    record = ARCH_PRESETS["branched"].to_dict()
    removed = [
        {**record, "conflict_features": True},
        {**record, "gating": "any"},
        {**record, "gating": "per_car"},
        {**record, "output": "tanh"},
        {**record, "baseline": True, "bounded": False},
        {**record, "branches": False},
        {**record, "gate_sharpness": 5.0},
        {k: v for k, v in record.items() if k != "bounded"},  # the unbounded networks of earlier versions
        {k: v for k, v in record.items() if k != "branches"},  # single-headed
    ]
    for arch in removed:
        with pytest.raises(ValueError, match="no longer supported"):
            ArchConfig.from_dict(arch)
    with pytest.raises(ValueError, match=r"unknown ArchConfig field\(s\) \['wings'\]"):
        ArchConfig.from_dict({**record, "wings": 2})


def test_a_model_with_a_removed_architecture_is_refused_by_name(tmp_path) -> None:
    path = _model("a_na").save(tmp_path / "a_na.pt")
    blob = torch.load(path, weights_only=True)
    meta = json.loads(blob["metadata"])
    meta["arch"]["output"] = "tanh"
    blob["metadata"] = json.dumps(meta)
    torch.save(blob, path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ValueError) as err:
        load_value_model("a_na", tmp_path)
    assert str(path) in str(err.value) and "no longer supported" in str(err.value) and "output" in str(err.value)


def _stacked_torch_and_numpy(models: list[ValueModel], x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The torch forward of each float64 network and the numpy forward of their ValueModelSet, (P, N, 2) each."""
    for m in models:
        m.network.double()
    with torch.no_grad():
        by_torch = np.stack([m.network(torch.tensor(x[p]), torch.tensor(t[p])).numpy() for p, m in enumerate(models)])
    return by_torch, ValueModelSet(models).values(x, t)


def test_torch_and_numpy_forward_agree_to_1e_12_in_float64() -> None:
    """The one forward pass over two operation sets: the same numbers in float64, states on both zones' edges."""
    models = [_model(name, seed=20 + k) for k, name in enumerate(THETA_PAIRS)]
    rng = np.random.default_rng(11)
    x = rng.uniform([15.0, 0.0, 15.0, 0.0], [45.0, 28.0, 45.0, 28.0], size=(4, 300, 4))
    t = rng.uniform(0.0, 3.0, size=(4, 300))
    by_torch, by_numpy = _stacked_torch_and_numpy(models, x, t)
    assert by_torch.dtype == by_numpy.dtype == np.float64
    np.testing.assert_allclose(by_numpy, by_torch, rtol=1e-12, atol=1e-12 * np.abs(by_torch).max())


@pytest.mark.skipif(not (MODEL_DIR / "a_a.pt").is_file(), reason="no shipped models in agents/models yet")
def test_shipped_models_torch_and_numpy_forward_agree_to_1e_12() -> None:
    models = [load_value_model(name) for name in THETA_PAIRS]
    rng = np.random.default_rng(12)
    x = rng.uniform([10.0, 5.0, 10.0, 5.0], [80.0, 28.0, 80.0, 28.0], size=(4, 500, 4))
    t = rng.uniform(0.0, 3.0, size=(4, 500))
    by_torch, by_numpy = _stacked_torch_and_numpy(models, x, t)
    np.testing.assert_allclose(by_numpy, by_torch, rtol=1e-12, atol=1e-12 * np.abs(by_torch).max())


def test_missing_and_unknown_theta_pair(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"a_na.*a_na\.pt"):
        load_value_model("a_na", tmp_path)
    with pytest.raises(ValueError, match=r"a pair name \(a_a, a_na, na_a, na_na\)"):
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


@pytest.mark.parametrize("n", [7, 2000])
def test_model_set_equals_single_models(tmp_path, n: int) -> None:
    for k, name in enumerate(THETA_PAIRS):
        _model(name, seed=10 + k).save(tmp_path / f"{name}.pt")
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
        ValueModelSet([_model("a_a"), _model_hidden("a_na", 16)])


def _model_hidden(theta: str, hidden: int) -> ValueModel:
    arch = dataclasses.replace(ARCH_PRESETS[_arch_for(theta)], hidden=hidden)
    return ValueModel(theta, ValueNetwork(theta_pair(theta), DEFAULT_PARAMS, arch, NORM))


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


# ------------------------------------------------------------------------ bounded by construction
def _wild_bounded(seed: int, arch: str = "branched", theta: str | None = None) -> ValueModel:
    """An untrained bounded net with large random weights and biases (outputs over a wide range)."""
    norm = dataclasses.replace(NORM, v_shift=(0.5, -1.0), v_scale=(50.0, 20.0))
    theta = theta or _theta_for(arch)
    gen = torch.Generator().manual_seed(seed)
    net = ValueNetwork(theta_pair(theta), DEFAULT_PARAMS, ARCH_PRESETS[arch], norm, gen)
    model = ValueModel(theta, net)
    with torch.no_grad():
        gen = torch.Generator().manual_seed(seed + 3)
        for w in model.network.weights:
            w.mul_(4.0)
        for b in model.network.biases:
            b.uniform_(-5.0, 5.0, generator=gen)
    return model


@pytest.mark.parametrize(
    ("seed", "arch"), [(0, "branched"), (1, "branched"), (2, "branched_mirror"), (6, "branched_mirror")]
)
def test_bounded_never_exceeds_the_free_value_in_torch_and_numpy(seed: int, arch: str) -> None:
    """V̂ᵢ ≤ V_free,i (intersection_env.game.free_value) at random states over a box much wider than the data."""
    model = _wild_bounded(seed, arch)
    rng = np.random.default_rng(seed)
    x = rng.uniform([-20.0, -5.0, -20.0, -5.0], [120.0, 45.0, 120.0, 45.0], size=(5000, 4))
    t = rng.uniform(0.0, DEFAULT_PARAMS.horizon, size=5000)
    bound = free_value_bound(x, t)
    by_numpy = ValueModelSet([model]).values(x[None], t[None])[0]
    assert (by_numpy <= bound).all()
    assert np.abs(by_numpy - bound).max() > 10.0  # the penalty is really there (not a trivially-zero expert)
    model.network.double()
    assert (model(x, t) <= bound).all()


def test_bounded_is_the_free_value_bit_for_bit_once_a_car_has_passed() -> None:
    """Once the gate (1 − p1)(1 − p2) is 0, the net's numpy values are game.free_value exactly."""
    model = _wild_bounded(4)
    rng = np.random.default_rng(4)
    x = rng.uniform([15.0, 10.0, 15.0, 10.0], [45.0, 28.0, 45.0, 28.0], size=(200, 4))
    x[:100, 0] = 90.0  # car 1 far past the zone exit (38.75 m): σ(κ(d − exit)) rounds to 1
    x[100:, 2] = 95.0
    t = rng.uniform(0.0, 3.0, size=200)
    np.testing.assert_array_equal(ValueModelSet([model]).values(x[None], t[None])[0], free_value_bound(x, t))


def test_branched_net_takes_the_branch_with_the_smaller_social_penalty() -> None:
    """Away from the switch the value is the branch whose Σᵢ penalty is smaller (the max V1 + V2 rule), computed
    here by hand from both heads; within the switch it lies between the two branches."""
    model = _wild_bounded(5, "branched")
    model.network.double()
    x, t = _states(4000, seed=5)
    with torch.no_grad():
        heads, social = model.network.branch_values(torch.tensor(x), torch.tensor(t))
    heads, social = heads.numpy(), social.numpy()
    assert heads.shape == (4000, 2, 2) and social.shape == (4000, 2)
    gap = social[:, 1] - social[:, 0]
    width = ARCH_PRESETS["branched"].branch_width
    far = np.abs(gap) > 40 * width  # σ(40) = 1 − 4e-18
    assert far.mean() > 0.5 and (gap[far] > 0).any() and (gap[far] < 0).any()  # both branches are chosen somewhere
    by_hand = np.where((gap > 0)[:, None], heads[:, 0], heads[:, 1])
    v = model(x, t)
    np.testing.assert_allclose(v[far], by_hand[far], rtol=1e-12, atol=1e-9)
    lo, hi = heads.min(axis=1), heads.max(axis=1)
    assert (v >= lo - 1e-9).all() and (v <= hi + 1e-9).all()


def test_mirror_net_is_exactly_swap_symmetric_and_takes_branch_1_at_symmetric_states() -> None:
    """A mirror net (θ1 = θ2) satisfies V̂(Px) = P V̂(x) and ∇V̂(Px) = the swapped co-states, in numpy and torch;
    its branch 2 is branch 1 at the swapped state; at d1 = d2, v1 = v2 it is branch 1 (car 1 first), not a blend."""
    model = _wild_bounded(7, "branched_mirror")
    x, t = _states(3000, seed=7)
    sx = x[:, [2, 3, 0, 1]]
    by_numpy = ValueModelSet([model]).values(np.stack([x, sx]).reshape(1, -1, 4), np.r_[t, t][None])[0]
    np.testing.assert_allclose(by_numpy[3000:], by_numpy[:3000, ::-1], rtol=1e-12, atol=1e-9)
    assert np.abs(by_numpy[:, 0] - by_numpy[:, 1]).max() > 10.0  # not trivially symmetric in the cars
    model.network.double()
    np.testing.assert_allclose(model(sx, t), model(x, t)[:, ::-1], rtol=1e-12, atol=1e-9)
    lam, lam_s = model.costate(x, t), model.costate(sx, t)
    np.testing.assert_allclose(lam_s, lam[:, ::-1][:, :, [2, 3, 0, 1]], rtol=1e-9, atol=1e-7)
    with torch.no_grad():
        heads, _ = model.network.branch_values(torch.tensor(x), torch.tensor(t))
        heads_s, _ = model.network.branch_values(torch.tensor(sx), torch.tensor(t))
    np.testing.assert_allclose(heads[:, 1].numpy(), heads_s[:, 0].numpy()[:, ::-1], rtol=1e-12, atol=1e-9)
    tie = x.copy()
    tie[:, 2:] = tie[:, :2]
    with torch.no_grad():
        tie_heads, tie_social = model.network.branch_values(torch.tensor(tie), torch.tensor(t))
    np.testing.assert_allclose(tie_social[:, 0].numpy(), tie_social[:, 1].numpy(), rtol=1e-12)
    np.testing.assert_allclose(model(tie, t), tie_heads[:, 0].numpy(), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(ValueModelSet([model]).values(tie[None], t[None])[0], tie_heads[:, 0].numpy(), rtol=1e-9)


def test_mirror_needs_a_symmetric_theta_pair_and_mixes_with_other_models_in_a_set(monkeypatch) -> None:
    with pytest.raises(ValueError, match="θ1 = θ2"):
        ValueNetwork(theta_pair("a_na"), DEFAULT_PARAMS, ARCH_PRESETS["branched_mirror"], NORM)
    # mirror models (a_a, na_na) and plain branched ones (a_na, na_a) in one set: each gives what it gives alone
    models = [
        _wild_bounded(8 + k, "branched_mirror" if th in ("a_a", "na_na") else "branched", th)
        for k, th in enumerate(THETA_PAIRS)
    ]
    x, t = _states(500, seed=9)
    vs = ValueModelSet(models).values(np.stack([x] * 4), np.stack([t] * 4))
    for p, m in enumerate(models):
        np.testing.assert_allclose(vs[p], ValueModelSet([m]).values(x[None], t[None])[0], rtol=1e-12, atol=1e-9)
    # a few states (a decision): both kinds in one stack, the same values bit for bit as two stacks
    import agents.value_net.value_set as value_set_module

    mixed = ValueModelSet(models)
    few_x, few_t = x[:10].copy(), t[:10]
    few_x[3] = [30.0, 17.0, 30.0, 17.0]  # a symmetric state: the mirror models' tie rule
    few = mixed.values(np.stack([few_x] * 4), np.stack([few_t] * 4))
    monkeypatch.setattr(value_set_module, "MERGED_ROWS", 0)
    np.testing.assert_array_equal(few, mixed.values(np.stack([few_x] * 4), np.stack([few_t] * 4)))
    with pytest.raises(ValueError, match="share an architecture"):
        ValueModelSet([models[0], _model_hidden("a_na", 8)])


def test_swap_twin_is_the_mirror_pair_read_with_the_cars_swapped(tmp_path) -> None:
    """swap_twin(a_na) is an na_a model with V̂'(x) = swap V̂(swap x) — values, co-states and both heads, in float64
    numpy (alone and in a set with other kinds) and torch; it saves and loads as such, and its twin is the model."""
    model = _wild_bounded(11, "branched", "a_na")
    twin = swap_twin(model)
    assert twin.theta_pair == "na_a" and twin.arch.swapped and twin.metadata["swap_of"] == "a_na"
    assert twin.network.theta == theta_pair("na_a")
    x, t = _states(2000, seed=11)
    sx = x[:, [2, 3, 0, 1]]
    alone = ValueModelSet([model]).values(sx[None], t[None])[0][:, ::-1]
    np.testing.assert_allclose(ValueModelSet([twin]).values(x[None], t[None])[0], alone, rtol=1e-12, atol=1e-9)
    assert np.abs(alone - ValueModelSet([model]).values(x[None], t[None])[0]).max() > 10.0  # the swap matters
    others = [_wild_bounded(12, "branched_mirror", "a_a"), model, twin, _wild_bounded(13, "branched_mirror", "na_na")]
    vs = ValueModelSet(others).values(np.stack([x] * 4), np.stack([t] * 4))
    for p, m in enumerate(others):
        np.testing.assert_allclose(vs[p], ValueModelSet([m]).values(x[None], t[None])[0], rtol=1e-12, atol=1e-9)
    model.network.double()
    twin.network.double()
    np.testing.assert_allclose(twin(x, t), model(sx, t)[:, ::-1], rtol=1e-12, atol=1e-9)
    lam = model.costate(sx, t)[:, ::-1][:, :, [2, 3, 0, 1]]  # car i of the twin is car 3 − i, its d1 is d2 …
    np.testing.assert_allclose(twin.costate(x, t), lam, rtol=1e-9, atol=1e-7)
    with torch.no_grad():
        heads, social = twin.network.branch_values(torch.tensor(x), torch.tensor(t))
        heads_m, social_m = model.network.branch_values(torch.tensor(sx), torch.tensor(t))
    # the twin's "car 1 first" branch is the model's "car 2 first" one
    np.testing.assert_allclose(heads.numpy(), heads_m.numpy()[:, ::-1, ::-1], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(social.numpy(), social_m.numpy()[:, ::-1], rtol=1e-12, atol=1e-9)
    twin.network.float()
    twin.save(tmp_path / "na_a.pt")
    loaded = load_value_model("na_a", tmp_path)
    assert loaded.arch.swapped and loaded.metadata["swap_of"] == "a_na"
    np.testing.assert_array_equal(loaded(x, t), twin(x, t))
    back = swap_twin(twin)
    assert back.theta_pair == "a_na" and not back.arch.swapped and "swap_of" not in back.metadata
    model.network.float()
    np.testing.assert_array_equal(back(x, t), model(x, t))


def test_swap_twin_needs_a_mixed_pair() -> None:
    with pytest.raises(ValueError, match="its mirror pair is itself"):
        swap_twin(_wild_bounded(1, "branched_mirror", "a_a"))
    with pytest.raises(ValueError, match="θ1 ≠ θ2"):
        ValueNetwork(theta_pair("na_na"), DEFAULT_PARAMS, dataclasses.replace(ARCH_PRESETS["branched"], swapped=True))
    with pytest.raises(ValueError, match="exclude each other"):
        dataclasses.replace(ARCH_PRESETS["branched_mirror"], swapped=True)


def test_branch_width_and_sizes_must_be_valid_and_the_scale_positive() -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="branch_width"):
            ArchConfig(branch_width=bad)
    with pytest.raises(ValueError, match="hidden and depth"):
        ArchConfig(hidden=0)
    with pytest.raises(ValueError, match="v_scale > 0"):
        ValueNetwork((1.0, 5.0), DEFAULT_PARAMS, ARCH_PRESETS["branched"], dataclasses.replace(NORM, v_scale=(1, 0)))


def test_normalisation_maps_output_zero_to_the_mean_penalty() -> None:
    x, t = _states(50)
    penalty = np.abs(np.random.default_rng(0).normal(size=(50, 2))) * [30.0, 5.0]
    norm = Normalisation.fit(x, t, penalty)
    np.testing.assert_allclose(np.array(norm.v_scale) * np.log1p(np.exp(norm.v_shift)), penalty.mean(0), rtol=1e-12)
    w = np.random.default_rng(1).uniform(0.1, 2.0, 50)
    weighted = Normalisation.fit(x, t, penalty, w)
    np.testing.assert_allclose(weighted.v_scale, (w[:, None] * penalty).sum(0) / w.sum(), rtol=1e-12)


# -------------------------------------------------------------------------- sets by seed
def test_seed_sets_load_from_their_directories(tmp_path, monkeypatch) -> None:
    import agents.value_net.io as vn

    for k, name in enumerate(THETA_PAIRS):
        _model(name, seed=k).save(tmp_path / f"{name}.pt")
        _model(name, seed=50 + k).save(tmp_path / "seed2" / f"{name}.pt")
    monkeypatch.setattr(vn, "MODEL_DIR", tmp_path)
    x, t = _states(5)
    assert seed_model_dir(0) == tmp_path and seed_model_dir(2) == tmp_path / "seed2"
    default, zero, two = load_value_models(), load_value_models(seed=0), load_value_models(seed=2)
    np.testing.assert_array_equal(default["a_na"](x, t), zero["a_na"](x, t))
    np.testing.assert_array_equal(two["a_na"](x, t), load_value_model("a_na", tmp_path / "seed2")(x, t))
    assert np.abs(two["a_na"](x, t) - default["a_na"](x, t)).max() > 0
    with pytest.raises(FileNotFoundError, match=r"seed 1: .*seed1 does not exist.*seed2"):
        load_value_models(seed=1)
    with pytest.raises(ValueError, match="not both"):
        load_value_models(directory=tmp_path, seed=2)
    with pytest.raises(ValueError, match="non-negative integer"):
        load_value_models(seed=-1)


def test_torch_softplus_is_twice_differentiable_without_nan_and_matches_numpy() -> None:
    """The co-state loss differentiates the penalty's softplus twice: torch's logaddexp gives NaN
    there below about −88 in float32; the floor keeps the values (numpy's logaddexp) and the slopes σ(a), σ'(a)."""
    from agents.value_net import SOFTPLUS_FLOOR, TorchOps

    a = torch.tensor([-300.0, -90.0, -60.0, -20.0, -1.0, 0.0, 1.0, 20.0, 90.0], requires_grad=True)
    y = TorchOps.softplus(a)
    (g,) = torch.autograd.grad(y.sum(), a, create_graph=True)
    (gg,) = torch.autograd.grad(g.sum(), a)
    assert torch.isfinite(gg).all()
    a64 = a.detach().double().numpy()
    np.testing.assert_allclose(y.detach().numpy(), np.logaddexp(0.0, a64), rtol=1e-6, atol=1e-20)
    sig = 1.0 / (1.0 + np.exp(-a64))
    above = a64 > SOFTPLUS_FLOOR  # below the floor the slopes are 0 instead of < 2e-22
    np.testing.assert_allclose(g.detach().numpy()[above], sig[above], rtol=1e-5, atol=1e-30)
    np.testing.assert_allclose(gg.numpy()[above], (sig * (1 - sig))[above], rtol=1e-4, atol=1e-30)
    assert (g.detach().numpy()[~above] == 0).all() and (gg.numpy()[~above] == 0).all()


# ------------------------------------------------------------------ shipped values, files, layering
SHIPPED_X0_VALUE_BOUND = 0.015
"""Pooled value relative MAE at the test split's x0 that every shipped network stays within (value-report's test
split errors of the three seeds are 0.1–0.7 %)."""


@pytest.mark.skipif(not (MODEL_DIR / "a_a.pt").is_file(), reason="no shipped models in agents/models yet")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shipped_models_give_the_certified_values_at_the_test_x0(seed: int) -> None:
    """The batched float64 path the agents use, at the certified equilibria's x0 (t = 0) of the test split, one
    batch for all four θ pairs: within the networks' known accuracy of the data set's values."""
    from training.dataset.format import load_split

    data = ROOT / "data" / "nash"
    if not (data / "manifest.json").is_file():
        pytest.skip("no data set in data/nash")
    tests = [load_split(data, theta, "test") for theta in THETA_PAIRS]
    x = np.stack([d.x[d.t == 0.0] for d in tests]).astype(np.float64)  # (4, 36, 4): every test x0
    value = np.stack([d.value[d.t == 0.0] for d in tests]).astype(np.float64)
    got = load_value_models(seed=seed).values(x, np.zeros(x.shape[:2]))
    for p, theta in enumerate(THETA_PAIRS):
        rel = np.abs(got[p] - value[p]).sum() / np.abs(value[p]).sum()
        assert rel <= SHIPPED_X0_VALUE_BOUND, (seed, theta, rel)


def test_a_failed_save_leaves_the_old_model_and_no_temporary_file(tmp_path, monkeypatch) -> None:
    """A save that dies half-way (here torch.save after writing some bytes) keeps the previous model whole, and
    leaves no temporary file behind; two models saved into one directory never share a temporary name."""
    old = _model("a_a", seed=1)
    path = old.save(tmp_path / "a_a.pt")
    before = path.read_bytes(), path.with_suffix(".json").read_bytes()

    def dies(obj, fh, *args, **kwargs):
        fh.write(b"half a model")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", dies)
    with pytest.raises(OSError, match="disk full"):
        _model("a_a", seed=2).save(path)
    assert (path.read_bytes(), path.with_suffix(".json").read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_a.json", "a_a.pt"]
    monkeypatch.undo()
    x, t = _states(20)
    np.testing.assert_array_equal(load_value_model("a_a", tmp_path)(x, t), old(x, t))


def test_the_library_never_imports_the_pipelines() -> None:
    """agents (the library) writes its files without importing training (the pipelines build on it)."""
    code = (
        "import sys, agents.value_net, agents.atomic\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'training'))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT).stdout
    assert out.strip() == "[]"


def test_tanh64_is_accurate_and_each_result_independent_of_its_batch_and_threads() -> None:
    import torch

    from agents.value_net.architecture import tanh64

    rng = np.random.default_rng(11)
    a = np.concatenate([rng.normal(0, 3, 5000), [0.0, -0.0, 1e-300, 40.0, -40.0, 800.0, -800.0]])
    full = tanh64(a)
    np.testing.assert_allclose(full, np.tanh(a), rtol=4e-16, atol=0)  # within about 2 ulp of numpy's
    assert np.all(np.abs(full) <= 1.0)
    for start, size in ((0, 1), (3, 2), (7, 5), (1, 17), (100, 64), (4999, 8)):
        np.testing.assert_array_equal(tanh64(a[start : start + size]), full[start : start + size])
    np.testing.assert_array_equal(tanh64(np.tile(a, 4))[: a.size], full)  # one call on all threads, not chunks
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        np.testing.assert_array_equal(tanh64(a), full)
    finally:
        torch.set_num_threads(threads)
    buf = a[:4998].reshape(-1, 7)[:, :3]  # a strided view is refused as a destination, not computed another way
    with pytest.raises(ValueError, match="C-contiguous"):
        tanh64(buf, out=buf)
