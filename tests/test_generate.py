"""End-to-end tests of ``python -m training solve`` / ``generate`` and the data set they write."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from intersection_env.nash import SolverSettings
from intersection_env.params import GameParams
from training.__main__ import main
from training.dataset import initial_states, load_manifest, load_split, new_manifest, read_case, write_manifest
from training.generate_data import data_grid, run_generate, solver_record

ROOT = Path(__file__).resolve().parents[1]
GUESSES = ("paper_1", "paper_2")  # two guesses keep the end-to-end runs short
FAST = SolverSettings(guesses=GUESSES)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "training", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _n_cases(out: Path) -> int:
    try:
        return len(json.loads((out / "manifest.json").read_text())["cases"])
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


def _same_data(a: Path, b: Path) -> None:
    ma, mb = load_manifest(a), load_manifest(b)
    assert ma["solver"] == mb["solver"] and ma["game_params"] == mb["game_params"]
    assert sorted(ma["cases"]) == sorted(mb["cases"])
    for cid, ea in ma["cases"].items():
        eb = mb["cases"][cid]
        for key in ("theta", "split", "x0", "certified", "values", "guess", "first", "status", "method", "file"):
            assert ea[key] == eb[key], (cid, key)
        ca, cb = read_case(a, ea["file"]), read_case(b, eb["file"])
        for name in ("t", "x", "costate", "value"):
            np.testing.assert_array_equal(ca[name], cb[name])


def test_interrupted_generate_resumes_to_the_same_data_set(tmp_path):
    """Kill a 2-worker run after its first case is on disk; the rerun completes the same data set."""
    ref = tmp_path / "reference"
    manifest = run_generate(ref, ["a_na"], "test", workers=1, limit=3, progress=False, settings=FAST)
    assert len(manifest["cases"]) == 3 and all(e["certified"] for e in manifest["cases"].values())

    out = tmp_path / "interrupted"
    args = _cli("generate", "--out", str(out), "--theta", "a_na", "--split", "test", "--limit", "3")
    args += ["--workers", "2", "--guesses", *GUESSES]
    proc = subprocess.Popen(
        args, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.monotonic() + 120
    while _n_cases(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, mid-run
    proc.wait()
    n_first = _n_cases(out)
    # two workers start on cases 0 and 1; case 2 waits for one of them: killed before the end
    assert 1 <= n_first < 3, "the run should have been killed between its first and last case"

    done = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "3 cases" in done.stdout
    _same_data(ref, out)

    # the trainer's reader sees the cases on the 0.01 s grid
    data = load_split(out, "a_na", "test")
    assert len(data) == 3 * 301 and data.case_ids == ("a_na/test_000", "a_na/test_001", "a_na/test_002")
    np.testing.assert_allclose(data.t[:301], data_grid(), atol=1e-6)
    np.testing.assert_allclose(data.x0, initial_states("test")[:3])
    np.testing.assert_allclose(data.x[0], initial_states("test")[0], atol=1e-5)
    entry = manifest["cases"]["a_na/test_000"]
    assert set(entry) >= {"theta", "split", "x0", "certified", "values", "seconds", "file", "gains", "guess"}
    assert set(entry) >= {"first", "status", "method"}
    np.testing.assert_allclose(data.value[0], entry["values"], rtol=1e-6)


def test_generate_refuses_other_constants_and_other_solver_settings(tmp_path, capsys):
    other = GameParams(collision_weight=5e3)
    write_manifest(tmp_path, new_manifest(other, solver_record(FAST, other), "test"))
    before = (tmp_path / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="other game constants"):
        run_generate(tmp_path, ["a_a"], "test", workers=1, limit=1, progress=False, settings=FAST)
    assert (tmp_path / "manifest.json").read_bytes() == before  # nothing touched

    d2 = tmp_path / "settings"
    write_manifest(d2, new_manifest(GameParams(), solver_record(SolverSettings(guesses=("paper_1",))), "test"))
    with pytest.raises(ValueError, match="other solver settings"):
        run_generate(d2, ["a_a"], "test", workers=1, limit=1, progress=False, settings=FAST)
    # the CLI reports it as an error message and exit code 2, not a traceback
    assert main(["generate", "--out", str(d2), "--limit", "1", "--guesses", *GUESSES]) == 2
    assert "other solver settings" in capsys.readouterr().err


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="theta pair"):
        run_generate(tmp_path, ["x_y"], progress=False)
    with pytest.raises(ValueError, match="split"):
        run_generate(tmp_path, split="valid", progress=False)
    with pytest.raises(ValueError, match="limit"):
        run_generate(tmp_path, limit=0, progress=False)
    assert not (tmp_path / "manifest.json").exists()


def test_solve_json(capsys):
    code = main(["solve", "--theta", "na_a", "--x0", "20.1", "18", "15", "18", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["certified"] is True and out["status"] == 0 and out["first"] == 1
    assert len(out["values"]) == 2 and len(out["gains"]) == 2 and out["seconds"] > 0
    assert max(out["gains"]) <= max(out["tolerance"])
    # car 1 is 5 m ahead and goes first; car 2 pays for braking and for restoring its speed
    assert out["values"][1] < out["values"][0] < 0


def test_solve_bad_input_is_an_error_message(capsys):
    assert main(["solve", "--theta", "a_a", "--x0", "15", "nan", "15", "18"]) == 2
    assert "x0 must be 4 finite numbers" in capsys.readouterr().err
