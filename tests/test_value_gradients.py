"""Value-gradient targets of the data set (`python -m training gradients`) on two of the shipped cases."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from intersection_env.params import DEFAULT_PARAMS
from intersection_env.rewards import terminal_reward_gradient
from training.__main__ import main
from training.dataset.format import load_split
from training.dataset.gradients import build_gradients, gradient_path, load_gradients
from training.value_nets.points import load_training_data

REPO_DATA = Path(__file__).resolve().parents[1] / "data" / "nash"
CASES = ("a_a/train_000", "a_a/agg1_003")  # a t = 0 start and a time-shifted start from an evaluation rollout


def _two_case_data_set(directory: Path) -> Path:
    manifest = json.loads((REPO_DATA / "manifest.json").read_text())
    manifest["cases"] = {cid: manifest["cases"][cid] for cid in CASES}
    directory.mkdir(parents=True)
    for cid in CASES:
        dest = directory / manifest["cases"][cid]["file"]
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO_DATA / manifest["cases"][cid]["file"], dest)
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory


@pytest.fixture(scope="module")
def data_set(tmp_path_factory) -> Path:
    directory = _two_case_data_set(tmp_path_factory.mktemp("grad") / "nash")
    counts = build_gradients(directory, ["a_a"], workers=1, progress=False)
    assert counts == {"done": 2, "kept": 0, "failed": 0}
    return directory


def test_gradients_end_at_the_terminal_reward_gradient_and_differ_from_the_costates_before(data_set):
    for cid in CASES:
        split = cid.split("/")[1].rsplit("_", 1)[0]
        data = load_split(data_set, "a_a", split)
        grad = np.load(gradient_path(data_set, cid))["gradient"]
        assert grad.shape == (len(data), 2, 4) and np.isfinite(grad).all()
        # at T the value is the terminal reward: its gradient in closed form
        np.testing.assert_allclose(grad[-1], terminal_reward_gradient(data.x[-1].astype(np.float64)), atol=2e-3)
        # while the cars interact, the other car's reaction moves the own-speed slope away from λ
        own = np.array([grad[0, 0, 1], grad[0, 1, 3]])
        lam = np.array([data.costate[0, 0, 1], data.costate[0, 1, 3]])
        assert np.abs(own - lam).max() > 0.1 * np.abs(lam).max()


def test_rebuild_is_a_no_op_and_a_changed_case_is_recomputed(data_set, capsys):
    assert build_gradients(data_set, ["a_a"], workers=1, progress=False) == {"done": 0, "kept": 2, "failed": 0}
    path = gradient_path(data_set, CASES[0])
    before = path.read_bytes()
    g = dict(np.load(path))
    g["case_sha256"] = np.array("0" * 64)  # made from other case bytes
    np.savez(path, **g)
    assert main(["gradients", "--data", str(data_set), "--theta", "a_a", "--workers", "1", "--no-progress"]) == 0
    assert "1 computed (0 kept their co-states), 1 already there" in capsys.readouterr().out
    assert path.read_bytes() == before  # the same bytes again


def test_training_data_take_the_gradients_and_say_how_to_make_missing_ones(data_set, tmp_path):
    plain = load_training_data(str(data_set), "a_a", ("train", "agg1"), DEFAULT_PARAMS)
    with_grad = load_training_data(str(data_set), "a_a", ("train", "agg1"), DEFAULT_PARAMS, value_gradient=True)
    np.testing.assert_array_equal(with_grad.value, plain.value)
    for k, cid in enumerate(plain.case_ids):
        rows = plain.case == k
        np.testing.assert_array_equal(with_grad.costate[rows], np.load(gradient_path(data_set, cid))["gradient"])
    # a case whose re-solve failed (NaN) keeps its co-states
    other = _two_case_data_set(tmp_path / "nash")
    shutil.copytree(data_set / "gradients", other / "gradients")
    path = gradient_path(other, CASES[1])
    g = dict(np.load(path))
    g["gradient"] = np.full_like(g["gradient"], np.nan)
    np.savez(path, **g)
    mixed = load_gradients(other, plain)
    np.testing.assert_array_equal(mixed[plain.case == 1], plain.costate[plain.case == 1])
    np.testing.assert_array_equal(mixed[plain.case == 0], with_grad.costate[plain.case == 0])
    path.unlink()
    with pytest.raises(ValueError, match="run `python -m training gradients"):
        load_gradients(other, plain)


def test_an_unknown_split_is_refused_naming_the_flag_and_the_splits_there(data_set, capsys):
    before = {p: p.read_bytes() for p in sorted((data_set / "gradients").rglob("*.npz"))}
    args = ["gradients", "--data", str(data_set), "--theta", "a_a", "--workers", "1", "--no-progress"]
    assert main([*args, "--splits", "train", "trian"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --splits trian"), err
    assert "accepted: agg1, train" in err[0]
    assert {p: p.read_bytes() for p in sorted((data_set / "gradients").rglob("*.npz"))} == before
    assert main([*args, "--splits", "train"]) == 0  # a split of the data set is accepted


def test_theta_takes_every_spelling_and_repeats(data_set, capsys):
    """`--theta 1,1 --theta na_na`: both words count (a_a written as numbers), so a_a's missing file is made."""
    path = gradient_path(data_set, CASES[0])
    path.unlink()
    args = ["gradients", "--data", str(data_set), "--workers", "1", "--no-progress"]
    assert main([*args, "--theta", "1,1", "--theta", "na_na", "0,3"]) == 2  # one bad word: nothing done
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --theta: theta pair must be") and "'0,3'" in err[0], err
    assert not path.exists()
    assert main([*args, "--theta", "1,1", "--theta", "na_na"]) == 0
    assert "1 computed (0 kept their co-states), 1 already there" in capsys.readouterr().out
    assert path.is_file()


def test_a_second_writer_of_the_data_set_is_refused(data_set, capsys):
    from lock_holder import held_by_another_process

    path = gradient_path(data_set, CASES[0])
    path.unlink()  # there is work to do
    with held_by_another_process(data_set) as pid:
        assert main(["gradients", "--data", str(data_set), "--theta", "a_a", "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"PID {pid}" in err[0] and str(data_set) in err[0], err
    assert not path.exists()
    assert build_gradients(data_set, ["a_a"], workers=1, progress=False)["done"] == 1  # free again
