"""Dataset aggregation: the rounds' draws, what they leave out, and resuming a round."""

import json
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from training.dataset.aggregate import AggregateConfig, draw_round_states, run_aggregate, split_name
from training.dataset.format import load_manifest
from training.dataset.starts import split_starts
from training.dataset.visited import VisitedConfig, query_states


def test_draws_are_seeded_distinct_rollout_states_and_leave_out_the_excluded():
    vs = AnalyticValueSet()
    x, t0 = draw_round_states(vs, 12, seed=5)
    x2, t02 = draw_round_states(vs, 12, seed=5)
    np.testing.assert_array_equal(x, x2)
    np.testing.assert_array_equal(t0, t02)
    assert not np.array_equal(draw_round_states(vs, 12, seed=6)[0], x)
    # every drawn state is a distinct rollout state at t = k·dt in (0, 1.5] s, before a car left the zone
    everything = query_states(VisitedConfig(n_states=10**9, n_x0=0, n_q=0, seed=5), vs)
    pool = {tuple(r) for r in np.column_stack([everything.k, everything.x]).tolist()}
    k = np.rint(t0 / vs.params.dt)
    assert all(tuple(r) in pool for r in np.column_stack([k, x]).tolist())
    assert len({tuple(r) for r in x.tolist()}) == len(x)
    assert (t0 > 0).all() and (t0 <= 1.5 + 1e-12).all()
    assert (x[:, [0, 2]] <= vs.params.zone_exit).all()
    # excluded rows never come back; the rest of the seed's order is kept
    exclude = np.column_stack([k[:4], x[:4]])
    x3, _ = draw_round_states(vs, 8, seed=5, exclude=exclude)
    assert not any((np.abs(x3 - row).max(axis=1) == 0).any() for row in x[:4])
    np.testing.assert_array_equal(x3, x[4:12])


@pytest.mark.parametrize(
    ("field", "value"), [("rounds", 0), ("n_states", -1), ("workers", 0), ("backend", "dask"), ("seed", -2)]
)
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        AggregateConfig(**{field: value})
    with pytest.raises(ValueError, match="unknown TrainConfig"):
        AggregateConfig(train={"no_such_field": 1})


def test_a_round_solves_trains_and_resumes_without_redoing_anything(tmp_path: Path):
    tiny = {"epochs": 3, "lbfgs_steps": 0, "val_fraction": 0.0, "max_minutes": 0.2}
    cfg = AggregateConfig(
        rounds=1, n_states=2, data=str(tmp_path / "data"), out=str(tmp_path / "out"), base_splits=(),
        visited=None, workers=1, train=tiny,
    )  # fmt: skip
    log = run_aggregate(cfg, progress=False)
    x, t0 = split_starts(split_name(1), "a_na", directory=cfg.data)
    assert x.shape == (2, 4) and (t0 > 0).all()
    manifest = load_manifest(cfg.data)
    cases = [c for c in manifest["cases"].values() if c["split"] == "agg1"]
    assert len(cases) == 8 and log["rounds"]["1"]["certified"] == sum(c["certified"] for c in cases)
    assert {c["theta"] for c in cases} == {"a_a", "a_na", "na_a", "na_na"}
    for c in cases:  # each case starts where its start set says, with the remaining horizon
        assert any(np.allclose(c["x0"], row) for row in x)
    models = sorted(p.name for p in (tmp_path / "out" / "round1").glob("*.pt"))
    assert models == ["a_a.pt", "a_na.pt", "na_a.pt", "na_na.pt"]
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "out" / "round1").glob("*.pt")}
    manifest_bytes = (tmp_path / "data" / "manifest.json").read_bytes()
    run_aggregate(cfg, progress=False)  # resume: same start set, nothing solved or trained again
    np.testing.assert_array_equal(split_starts(split_name(1), "a_na", directory=cfg.data)[0], x)
    assert (tmp_path / "data" / "manifest.json").read_bytes() == manifest_bytes
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_a_round_with_swap_twins_trains_each_mirror_pair_once_and_mends_a_missing_twin(tmp_path: Path):
    """With swap_twin in the train settings a round trains a_a, a_na (writing na_a) and na_na; a twin missing
    beside its network is written from it, V̂_na_a(x) = swap V̂_a_na(swap x), without training."""
    import torch

    from agents.value_net import ARCH_PRESETS, Normalisation, ValueModel, ValueNetwork, load_value_model
    from intersection_env.params import DEFAULT_PARAMS, theta_pair
    from training.dataset.aggregate import round_trainings

    cfg = AggregateConfig(data=str(tmp_path / "data"), out=str(tmp_path / "out"), train={"swap_twin": True})
    round_dir = tmp_path / "out" / "round1"
    todo = round_trainings(cfg, round_dir, ("train", "agg1"))
    assert [(c.theta, c.swap_twin) for c in todo] == [("a_a", False), ("a_na", True), ("na_na", False)]
    assert all(c.splits == ("train", "agg1") and c.out == str(round_dir) for c in todo)
    assert [c.theta for c in round_trainings(AggregateConfig(), round_dir, ("train",))] == [
        "a_a", "a_na", "na_a", "na_na"
    ]  # fmt: skip

    norm = Normalisation((25.0, 18.0, 25.0, 18.0), (8.0, 4.0, 8.0, 4.0), 1.5, 0.9, (-200.0, -150.0), (120.0, 80.0))
    net = ValueNetwork(
        theta_pair("a_na"), DEFAULT_PARAMS, ARCH_PRESETS["branched"], norm, torch.Generator().manual_seed(3)
    )
    ValueModel("a_na", net, {"note": "test"}).save(round_dir / "a_na.pt")
    todo = round_trainings(cfg, round_dir, ("train",))
    assert [c.theta for c in todo] == ["a_a", "na_na"] and (round_dir / "na_a.pt").is_file()
    x = np.array([[18.0, 17.0, 16.5, 19.0], [30.0, 20.0, 33.0, 15.0]])
    t = np.array([0.3, 1.1])
    v = load_value_model("a_na", round_dir, params=None)(x[:, [2, 3, 0, 1]], t)
    w = load_value_model("na_a", round_dir, params=None)(x, t)
    np.testing.assert_allclose(w, v[:, ::-1], rtol=1e-6, atol=1e-6)
    assert not np.allclose(w, v)  # the swap matters at these states


def test_a_value_gradient_round_builds_the_new_cases_gradients_and_trains_on_them(tmp_path: Path):
    """``aggregate --value-gradient``: every certified case of the new round gets its ∇ₓV file (keyed by the
    case bytes) before the round's networks train on those targets; a rerun recomputes nothing."""
    from training.dataset.gradients import build_gradients, gradient_path

    tiny = {"epochs": 2, "lbfgs_steps": 0, "val_fraction": 0.0, "max_minutes": 0.2, "value_gradient": True}
    cfg = AggregateConfig(
        rounds=1, n_states=1, data=str(tmp_path / "data"), out=str(tmp_path / "out"), base_splits=(),
        visited=None, workers=1, train=tiny,
    )  # fmt: skip
    run_aggregate(cfg, progress=False)
    manifest = load_manifest(cfg.data)
    certified = {cid: c for cid, c in manifest["cases"].items() if c["split"] == "agg1" and c["certified"]}
    assert certified
    for cid, c in certified.items():
        with np.load(gradient_path(cfg.data, cid)) as g:
            assert str(g["case_sha256"]) == c["sha256"]
            assert g["gradient"].shape[1:] == (2, 4)
    saved = json.loads((tmp_path / "out" / "round1" / "a_a.json").read_text())
    assert saved["train_config"]["value_gradient"] is True
    assert build_gradients(cfg.data, splits=["agg1"], workers=1, progress=False)["done"] == 0


# ------------------------------------------------------------------ flags checked before any work
REPO = Path(__file__).resolve().parents[1]


def _train_data_set(directory: Path) -> Path:
    """A Nash data set holding the shipped train_000 case of every θ pair (copied with its manifest entry)."""
    import shutil

    from training.dataset.format import write_manifest

    manifest = json.loads((REPO / "data" / "nash" / "manifest.json").read_text())
    manifest["cases"] = {cid: e for cid, e in manifest["cases"].items() if cid.endswith("/train_000")}
    assert len(manifest["cases"]) == 4
    for entry in manifest["cases"].values():
        (directory / entry["file"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / "data" / "nash" / entry["file"], directory / entry["file"])
    write_manifest(directory, manifest)
    return directory


def _tree(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture
def no_rollouts(monkeypatch):
    """A rollout (the first expensive step) fails the test: every check must come before it."""

    def refuse(*args, **kwargs):
        raise AssertionError("aggregate rolled out before it had checked its flags")

    monkeypatch.setattr("training.dataset.aggregate.draw_round_states", refuse)


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--data", "{tmp}/no_such_data"], "--data"),
        (["--data", "{visited}"], "--data"),  # a visited-state set is not a Nash data set
        (["--visited", "{tmp}/no_such_visited"], "--visited"),
        (["--visited", "{data}"], "--visited"),  # a Nash data set is not a visited-state set
        (["--models", "{tmp}/no_such_models"], "--models"),
        (["--max-minutes", "nan"], "--max-minutes"),
        (["--max-minutes", "inf"], "--max-minutes"),
        (["--max-minutes", "0"], "--max-minutes"),
        (["--train-seed", "-1"], "--train-seed"),
        (["--base-splits", "bogus"], "--base-splits"),
        (["--base-splits", "train", "bogus"], "--base-splits"),
        (["--address", "127.0.0.1:1"], "--address"),  # without --backend ray
        (["--backend", "ray", "--address", "127.0.0.1:1"], "--address"),  # nothing listens on port 1
        (["--out", "{data}/manifest.json"], "--out"),
        (["--out", "{data}"], "--out"),  # a Nash data set is not an aggregation run
        (["--seed", "-2"], "--seed"),
        (["--rounds", "0"], "--rounds"),
        (["--n-states", "0"], "--n-states"),
        (["--t-max", "0"], "--t-max"),
        (["--workers", "0"], "--workers"),
        (["--backend", "dask"], "--backend"),
    ],
)
def test_every_flag_is_checked_before_any_work_and_named(tmp_path, capsys, no_rollouts, flags, named):
    from training.__main__ import main

    data = _train_data_set(tmp_path / "data")
    before = _tree(data)
    fill = {"tmp": str(tmp_path), "data": str(data), "visited": str(REPO / "data" / "visited")}
    args = ["aggregate", "--rounds", "1", "--n-states", "1", "--workers", "1", "--no-progress"]
    args += ["--data", str(data), "--out", str(tmp_path / "out"), *(f.format(**fill) for f in flags)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and named in err[0], err
    assert not (tmp_path / "out").exists() and not (tmp_path / "no_such_data").exists()
    assert _tree(data) == before


def test_the_checks_accept_what_a_run_needs(tmp_path, no_rollouts):
    """The same flags, each valid, pass the checks: the run gets to its first rollout."""
    data = _train_data_set(tmp_path / "data")
    cfg = AggregateConfig(rounds=1, n_states=1, data=str(data), out=str(tmp_path / "out"), workers=1)
    with pytest.raises(AssertionError, match="rolled out"):
        run_aggregate(cfg, progress=False)
    # a new data set of aggregated rounds only is a directory that does not exist yet, when nothing is read from it
    new = AggregateConfig(rounds=1, data=str(tmp_path / "new"), out=str(tmp_path / "out2"), base_splits=())
    with pytest.raises(AssertionError, match="rolled out"):
        run_aggregate(new, progress=False)


def test_a_second_writer_of_the_data_set_or_the_run_is_refused(tmp_path, no_rollouts):
    from lock_holder import held_by_another_process

    from training.io import DirectoryBusy

    data = _train_data_set(tmp_path / "data")
    cfg = AggregateConfig(rounds=1, n_states=1, data=str(data), out=str(tmp_path / "out"), workers=1)
    for busy in (data, tmp_path / "out"):
        with held_by_another_process(busy) as pid:
            with pytest.raises(DirectoryBusy, match=f"PID {pid}"):
                run_aggregate(cfg, progress=False)


def test_an_aggregation_run_is_recognised_by_its_log_or_its_round_directories(tmp_path):
    from training.dataset.aggregate import is_aggregate_run

    (tmp_path / "round1").mkdir()
    assert is_aggregate_run(tmp_path)  # stopped during round 1: no log yet
    (tmp_path / "notes.txt").write_text("")
    assert not is_aggregate_run(tmp_path)
    (tmp_path / "aggregate.json").write_text(json.dumps({"rounds": {}}))
    assert is_aggregate_run(tmp_path)
    (tmp_path / "aggregate.json").write_text(json.dumps({"format": "something else"}))
    assert not is_aggregate_run(tmp_path)
