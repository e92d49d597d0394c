"""End-to-end tests of ``python -m training solve`` / ``generate`` and the data set they write."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from processes import alive, children

from intersection_env.nash import SolverSettings
from intersection_env.params import GameParams
from training.__main__ import build_parser, main
from training.dataset.format import load_manifest, load_split, new_manifest, read_case, write_manifest
from training.dataset.generate import LOCK_NAME, data_grid, resolve_splits, run_generate, solver_record
from training.dataset.starts import initial_states, write_starts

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
    with pytest.raises(ValueError, match="split 'valid' has no starts for theta=a_a"):
        run_generate(tmp_path, split="valid", progress=False)  # neither built in nor a stored start set
    with pytest.raises(ValueError, match="bad split name"):
        run_generate(tmp_path, split=["test", "../x"], progress=False)
    with pytest.raises(ValueError, match="backend"):
        run_generate(tmp_path, backend="dask", progress=False)
    with pytest.raises(ValueError, match="--backend ray"):
        run_generate(tmp_path, address="auto", progress=False)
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


# ----------------------------------------------------------------- issue 11: nothing lost, nothing stale
def _runner(out: Path, workers: int, theta: str = "a_na", limit: int = 3) -> list[str]:
    """A `generate` run in a subprocess without the CLI's other subcommands (no torch import: fast start)."""
    code = (
        "import sys; from intersection_env.nash import SolverSettings; "
        "from training.dataset.generate import run_generate; "
        f"run_generate(sys.argv[1], [{theta!r}], 'test', workers={workers}, limit={limit}, progress=False, "
        f"settings=SolverSettings(guesses={GUESSES!r}))"
    )
    return [sys.executable, "-c", code, str(out)]


def _case_bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "cases").rglob("*.npz"))}


def _strict_json(text: str):
    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_second_writer_is_refused_and_no_entry_is_lost(tmp_path, capsys):
    """Two runs into one directory at once: the second is refused (exit 2, the directory and the first
    run's PID named); after the first ends, the second run adds its cases next to the first's."""
    out = tmp_path / "data"
    build_parser()  # import every subcommand now, not while the first run works
    first = subprocess.Popen(_runner(out, 1, "a_a", 3), env=_env(), stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "manifest.json").exists() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert first.poll() is None, "the first run should still be solving"
        second = ["generate", "--out", str(out), "--theta", "na_na", "--split", "test", "--limit", "1"]
        second += ["--workers", "1", "--guesses", *GUESSES]
        assert main(second) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        assert str(out) in err[0] and f"PID {first.pid}" in err[0]
    finally:
        first.wait(timeout=120)
    assert first.returncode == 0, first.stderr.read()
    assert main(second) == 0  # now the directory is free
    manifest = load_manifest(out)
    assert sorted(manifest["cases"]) == ["a_a/test_000", "a_a/test_001", "a_a/test_002", "na_na/test_000"]
    assert load_split(out, "a_a", "test").case_ids == ("a_a/test_000", "a_a/test_001", "a_a/test_002")
    assert load_split(out, "na_na", "test").case_ids == ("na_na/test_000",)
    assert not (out / LOCK_NAME).exists()  # the lock file goes with the run


def test_damaged_case_files_are_resolved_on_resume(tmp_path, capsys):
    """A truncated file and a file with other contents are solved again (to the same bytes); an intact
    file listed by an old manifest without checksums is kept and gains its sha256."""
    out = tmp_path / "data"
    run_generate(out, ["a_na"], "test", workers=1, limit=3, progress=False, settings=FAST)
    original = _case_bytes(out)
    listed = load_manifest(out)["cases"]
    for cid, entry in listed.items():  # the recorded checksum is the file's
        assert entry["sha256"] == hashlib.sha256((out / entry["file"]).read_bytes()).hexdigest(), cid

    f0, f1, f2 = (out / listed[f"a_na/test_00{k}"]["file"] for k in range(3))
    f0.write_bytes(f0.read_bytes()[:100])  # truncated
    arrays = read_case(out, listed["a_na/test_001"]["file"])
    np.savez_compressed(f1, **(arrays | {"value": arrays["value"] + 1}))  # loads, but other contents
    manifest = load_manifest(out)
    del manifest["cases"]["a_na/test_002"]["sha256"]  # as written before checksums existed
    write_manifest(out, manifest)
    stamp2 = f2.stat().st_mtime_ns
    capsys.readouterr()

    resumed = run_generate(out, ["a_na"], "test", workers=1, limit=3, progress=False, settings=FAST)
    said = capsys.readouterr().out
    assert "re-solving 2 damaged or missing case file(s)" in said
    assert str(f0) in said and str(f1) in said and str(f2) not in said
    assert _case_bytes(out) == original
    assert f2.stat().st_mtime_ns == stamp2  # not re-solved
    assert resumed["cases"]["a_na/test_002"]["sha256"] == hashlib.sha256(original[str(f2.relative_to(out))]).hexdigest()
    assert load_split(out, "a_na", "test").case_ids == ("a_na/test_000", "a_na/test_001", "a_na/test_002")


def test_workers_die_with_their_parent(tmp_path):
    """SIGKILL on a 2-worker run's parent: its workers (and the resource tracker) end within seconds
    and write no further case."""
    out = tmp_path / "data"
    # all 36 test cases: a run of 4 could finish before the kill on a quiet machine (the parent is killed ~1 s
    # after its workers start, so the test takes no longer)
    proc = subprocess.Popen(_runner(out, 2, "a_a", 36), env=_env(), stderr=subprocess.DEVNULL)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            kids = children(proc.pid)
            if len(kids) >= 3:  # the resource tracker and two workers
                break
            time.sleep(0.05)
        time.sleep(1.0)  # the workers import and start solving
        kids = sorted(set(kids) | set(children(proc.pid)))
        assert proc.poll() is None and len(kids) >= 2, kids
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        written = _case_bytes(out) if (out / "cases").exists() else {}
        deadline = time.monotonic() + 5
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = [k for k in kids if alive(k)]
        time.sleep(0.5)
        after = _case_bytes(out) if (out / "cases").exists() else {}
    finally:
        for k in kids:  # processes this test started: never leave them running
            if alive(k):
                os.kill(k, signal.SIGKILL)
    assert survivors == [], f"processes outlived their parent: {survivors}"
    assert after == written, "a case was written after the parent died"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> tuple[Path, float]:
    """A 3-case run that nobody interrupted, and its wall time [s]."""
    ref = tmp_path_factory.mktemp("uninterrupted")
    start = time.perf_counter()
    subprocess.run(_runner(ref, 1), env=_env(), check=True, timeout=300)
    return ref, time.perf_counter() - start


@pytest.mark.parametrize("workers", [1, 2])
def test_generate_killed_at_random_points_resumes_to_identical_bytes(tmp_path, workers, uninterrupted):
    """Three SIGKILLs (of the whole process group) at seeded random times, then an uninterrupted
    rerun: the case files are byte-identical to a run that was never interrupted."""
    ref, t_ref = uninterrupted
    reference = _case_bytes(ref)
    assert len(reference) == 3

    out = tmp_path / "killed"
    rng = np.random.default_rng(11 + workers)
    for k, frac in enumerate(rng.uniform([0.2, 0.1, 0.1], [0.6, 0.9, 0.9])):
        proc = subprocess.Popen(_runner(out, workers), env=_env(), stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(frac * t_ref)
        running = proc.poll() is None
        if running:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        if k == 0:
            assert running, "the first kill should land while the run is working"
    subprocess.run(_runner(out, workers), env=_env(), check=True, timeout=300)
    assert _case_bytes(out) == reference
    manifest = load_manifest(out)
    assert sorted(manifest["cases"]) == sorted(load_manifest(ref)["cases"])
    for entry in manifest["cases"].values():
        assert entry["sha256"] == hashlib.sha256((out / entry["file"]).read_bytes()).hexdigest()
    assert not list(out.rglob("*.tmp")) and not (out / LOCK_NAME).exists()


def test_generate_onto_a_file_or_a_read_only_directory_is_one_error_line(tmp_path, capsys, monkeypatch):
    args = ["--theta", "a_a", "--split", "test", "--limit", "1", "--workers", "1", "--guesses", *GUESSES]
    target = tmp_path / "a_file"
    target.write_text("not a directory")
    assert main(["generate", "--out", str(target), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(target) in err[0], err
    assert target.read_text() == "not a directory"

    ro = tmp_path / "read_only"
    ro.mkdir()
    if os.geteuid() == 0:  # root writes anywhere: make the file system refuse writes under ro instead
        real_open = os.open

        def refusing_open(path, flags, *rest, **kw):
            if str(path).startswith(str(ro)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                raise PermissionError(13, "Permission denied", str(path))
            return real_open(path, flags, *rest, **kw)

        monkeypatch.setattr(os, "open", refusing_open)
    else:
        ro.chmod(0o555)
    try:
        assert main(["generate", "--out", str(ro), *args]) == 2
    finally:
        ro.chmod(0o755)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(ro) in err[0], err
    assert list(ro.iterdir()) == []


@pytest.fixture
def unsolved(monkeypatch) -> dict:
    """``solve`` answered by a stand-in whose result has NaN / inf entries (as when no guess converges)."""
    import training.dataset.generate as gd

    seen: dict = {}

    class Unsolved:
        certified = False

        def summary(self):
            return {"values": [math.nan, math.nan], "gains": [math.inf, -math.inf], "certified": False, "x0": [1.0]}

    def fake_solve(x0, theta, *rest):
        seen["theta"] = theta
        return Unsolved()

    monkeypatch.setattr(gd, "solve_nash", fake_solve)
    return seen


def test_solve_json_is_strict_json(capsys, unsolved):
    """A result with NaN / inf entries prints null, never NaN."""
    assert main(["solve", "--theta", "a_na", "--x0", "20", "18", "15", "18", "--json"]) == 1
    out = _strict_json(capsys.readouterr().out)
    assert out["values"] == [None, None] and out["gains"] == [None, None] and out["x0"] == [1.0]


def test_solve_theta_accepts_numbers(capsys, unsolved):
    assert main(["solve", "--theta", "1,5", "--x0", "20", "18", "15", "18", "--json"]) == 1
    assert _strict_json(capsys.readouterr().out)["theta_pair"] == "a_na" and unsolved["theta"] == (1.0, 5.0)


def test_theta_arguments_accept_names_and_numbers(tmp_path, capsys):
    out = tmp_path / "data"
    args = ["--split", "test", "--limit", "1", "--workers", "1", "--guesses", *GUESSES]
    assert main(["generate", "--out", str(out), "--theta", "na,a", *args]) == 0
    assert list(load_manifest(out)["cases"]) == ["na_a/test_000"]
    capsys.readouterr()
    # any pair in [1, 5]² is accepted (tests/test_conditioned.py solves 1.5,3.5); one outside is refused
    assert main(["generate", "--out", str(out), "--theta", "2,7", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "theta pair must be" in err[0] and "a_na" in err[0] and "[1, 5]" in err[0], err
    assert main(["solve", "--theta", "x", "--x0", "20", "18", "15", "18"]) == 2
    assert "theta pair must be" in capsys.readouterr().err


# ------------------------------------------------------------------ start times and start sets (issue 12)
SHIPPED = ROOT / "data" / "nash"


def test_time_shifted_case_equals_the_full_horizon_equilibrium_from_t0(tmp_path, capsys):
    """A case started at t0 = k·dt from a state on a shipped equilibrium trajectory is that equilibrium's
    tail: same times t0 … T, same states, values and co-states (V(x, t; T) = V(x, 0; T − t)).

    Tolerances: the start state is the float32 value stored in the case file (≤ 2e-6 m off the true
    trajectory), the stored arrays are float32 (relative 6e-8), and both solves meet the BVP's relative
    tolerance 1e-3, so values and co-states agree to 1e-3 of their scale along the trajectory and the
    states to 1e-3 m. (Measured: values 3e-5, co-states 2e-4, states 8e-6 m.)
    """
    if not (SHIPPED / "manifest.json").is_file():
        pytest.skip("no shipped data set")
    full = read_case(SHIPPED, "cases/na_a/test_020.npz")  # d1 = 18, d2 = 17: both cars near each other
    ks = np.array([6, 20])  # t0 = 0.3 s and 1.0 s
    j0 = [round(k * 0.05 / 0.01) for k in ks]  # rows of t0 on the 0.01 s grid
    out = tmp_path / "data"
    write_starts(out, "na_a", "tail", np.array([full["x"][j] for j in j0], dtype=np.float64), ks * 0.05)
    args = ["generate", "--out", str(out), "--theta", "na_a", "--split", "tail", "--workers", "1"]
    assert main([*args, "--guesses", *GUESSES]) == 0
    assert "2 cases" in capsys.readouterr().out

    manifest = load_manifest(out)
    data = load_split(out, "na_a", "tail")
    assert data.case_ids == ("na_a/tail_000", "na_a/tail_001")
    np.testing.assert_allclose(data.t0, ks * 0.05, rtol=0, atol=1e-12)
    assert [manifest["cases"][c]["t0"] for c in data.case_ids] == pytest.approx(ks * 0.05)
    for k, j in enumerate(j0):
        case = data.case_points(k)
        assert case["t"].shape == (301 - j,)
        np.testing.assert_array_equal(case["t"], full["t"][j:])  # the true times t0 … T, the full case's grid
        np.testing.assert_allclose(case["x"], full["x"][j:], rtol=0, atol=1e-3)
        v_scale, l_scale = np.abs(full["value"][j:]).max(), np.abs(full["costate"][j:]).max()
        np.testing.assert_allclose(case["value"], full["value"][j:], rtol=0, atol=1e-3 * v_scale)
        np.testing.assert_allclose(case["costate"], full["costate"][j:], rtol=0, atol=1e-3 * l_scale)
        np.testing.assert_allclose(manifest["cases"][data.case_ids[k]]["values"], full["value"][j], rtol=1e-3)


def test_all_covers_the_built_in_splits_and_every_stored_start_set(tmp_path):
    write_starts(tmp_path, "a_a", "round1", [[25.0, 20.0, 24.0, 19.0]], [0.5])
    write_starts(tmp_path, "a_a", "round0", [[25.0, 20.0, 24.0, 19.0]], [0.5])
    assert resolve_splits("all", "a_a", tmp_path) == ["train", "test", "wide", "round0", "round1"]
    assert resolve_splits("all", "na_na", tmp_path) == ["train", "test", "wide"]  # start sets are per θ pair
    assert resolve_splits(["round1", "test", "round1"], "a_a", tmp_path) == ["round1", "test"]
    # a named split without starts for one of the run's θ pairs is refused before anything is written
    with pytest.raises(ValueError, match=r"split 'round1' has no starts for theta=na_na.*round1\.npz"):
        run_generate(tmp_path, ["a_a", "na_na"], "round1", workers=1, progress=False, settings=FAST)
    assert not (tmp_path / "manifest.json").exists()


def test_a_listed_case_whose_start_changed_is_refused(tmp_path, capsys):
    """A start set deleted and written again with other starts: its listed cases are refused, not mixed."""
    out = tmp_path / "data"
    write_starts(out, "a_na", "s", [[16.0, 18.0, 20.0, 18.0]], [0.0])
    args = ["generate", "--out", str(out), "--theta", "a_na", "--split", "s", "--workers", "1", "--guesses", *GUESSES]
    assert main(args) == 0
    before = (out / "manifest.json").read_bytes()
    (out / "starts" / "a_na" / "s.npz").unlink()
    write_starts(out, "a_na", "s", [[16.0, 18.0, 20.0, 18.0]], [0.05])
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "case a_na/s_000" in err[0] and "refusing to mix" in err[0], err
    assert (out / "manifest.json").read_bytes() == before


def test_ray_backend_without_ray_is_one_error_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    args = ["generate", "--out", str(tmp_path / "d"), "--split", "test", "--limit", "1", "--backend", "ray"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and 'pip install -e ".[ray]"' in err[0], err
    assert not (tmp_path / "d").exists()


def test_generate_split_wide_from_the_command_line(tmp_path, capsys):
    """`generate --split wide`: the case starts where the wide split says, and its file runs from t0 to T."""
    from training.dataset.starts import wide_starts

    out = tmp_path / "data"
    args = ["generate", "--out", str(out), "--theta", "a_na", "--split", "wide", "--limit", "1", "--workers", "1"]
    assert main([*args, "--guesses", *GUESSES]) == 0  # certified
    entry = load_manifest(out)["cases"]["a_na/wide_000"]
    x0, t0 = wide_starts("a_na")
    assert entry["x0"] == x0[0].tolist() and entry["t0"] == t0[0] and entry["split"] == "wide"
    arrays = read_case(out, entry["file"])
    np.testing.assert_allclose(arrays["t"][[0, -1]], [t0[0], 3.0], atol=1e-6)
    assert arrays["t"].shape == (round((3.0 - t0[0]) / 0.01) + 1,)
    np.testing.assert_allclose(arrays["x"][0], x0[0], rtol=1e-6)
    np.testing.assert_allclose(arrays["value"][0], entry["values"], rtol=1e-6)


def test_other_order_solves_the_equilibria_the_game_does_not_select_near_the_switch(tmp_path, capsys):
    """`generate --other-order s`: the cases of s within the radius of the other order are solved again with the
    other car first; each is certified, has that car first and a V1 + V2 no larger than the game's selection
    (the largest certified one) from the same x0; a far case does not qualify."""
    from training.value_nets.points import mirror

    out = tmp_path / "data"
    # a_a near its diagonal: car 1 ahead by 0.1 m goes first, car 2 ahead by 0.4 m goes first; 4 m ahead: far
    x0 = [[15.1, 18.0, 15.0, 18.0], [15.0, 18.0, 15.4, 18.0], [15.0, 18.0, 19.0, 18.0]]
    write_starts(out, "a_a", "s", x0, [0.0, 0.0, 0.0])
    args = ["generate", "--out", str(out), "--theta", "a_a", "--split", "s", "--workers", "1", "--guesses", *GUESSES]
    assert main([*args, "--other-order", "s", "--switch-radius", "1.0"]) == 0
    assert "a_a 2" in capsys.readouterr().out
    cases = load_manifest(out)["cases"]
    best = [cases[f"a_a/s_00{k}"] for k in range(3)]
    assert [e["first"] for e in best[:2]] == [1, 2] and "order" not in best[0]
    for k in range(2):
        alt = cases[f"a_a/s_other_00{k}"]
        assert alt["x0"] == x0[k] and alt["certified"]
        assert alt["order"] == alt["first"] == 3 - best[k]["first"]
        assert sum(alt["values"]) <= sum(best[k]["values"]) + 1e-9
    assert "a_a/s_other_002" not in cases
    data = load_split(out, "a_a", "s_other")
    np.testing.assert_array_equal(data.order, [2, 1])
    np.testing.assert_array_equal(mirror(data).order, [1, 2])  # car 2 first becomes car 1 first
    np.testing.assert_array_equal(load_split(out, "a_a", "s").order, [0, 0, 0])
    # the other-order start set is a stored start set like any other: `--split all` resumes it, solving nothing
    before = (out / "manifest.json").read_bytes()
    assert (
        main(
            [
                "generate",
                "--out",
                str(out),
                "--theta",
                "a_a",
                "--split",
                "s",
                "s_other",
                "--workers",
                "1",
                "--guesses",
                *GUESSES,
            ]
        )
        == 0
    )
    assert (out / "manifest.json").read_bytes() == before


@pytest.mark.parametrize("workers", ["0", "-4"])
def test_generate_refuses_fewer_than_one_worker_before_writing(tmp_path, capsys, workers):
    out = tmp_path / "d"
    assert main(["generate", "--out", str(out), "--split", "test", "--limit", "1", "--workers", workers]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --workers") and workers in err[0], err
    assert not out.exists()


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--guesses", "paper_1", "nope"], "--guesses"),
        (["--other-order", "test", "--switch-radius", "-1"], "--switch-radius"),
        (["--other-order", "test", "--switch-radius", "nan"], "--switch-radius"),
        (["--theta", "a_a", "--theta", "2,7"], "--theta"),
        (["--limit", "0"], "--limit"),
        (["--backend", "dask"], "--backend"),
    ],
)
def test_generate_refuses_a_bad_flag_naming_it_before_solving(tmp_path, capsys, flags, named):
    """Each flag is checked before the first solve (a bad --switch-radius too, though it is used after the first
    pass): one error line that starts with the flag, and no directory left behind."""
    out = tmp_path / "d"
    argv = ["generate", "--out", str(out), "--theta", "a_a", "--split", "test", "--limit", "1", "--workers", "1"]
    assert main([*argv, *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {named}"), err
    assert not out.exists()


def test_generate_refuses_a_foreign_directory_without_force_and_never_replaces_another_manifest(tmp_path, capsys):
    """A non-empty directory that holds no data set is refused (exit 2, the flag and --force named); with --force the
    cases go in beside what is there. A visited-state set's manifest.json is never replaced, --force or not."""
    args = ["--theta", "a_a", "--split", "test", "--limit", "1", "--workers", "1", "--guesses", *GUESSES]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert main(["generate", "--out", str(foreign), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--out {foreign}" in err[0] and "--force" in err[0], err
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    assert main(["generate", "--out", str(foreign), *args, "--force"]) == 0
    assert (foreign / "notes.txt").read_text() == "mine" and list(load_manifest(foreign)["cases"]) == ["a_a/test_000"]
    assert main(["generate", "--out", str(foreign), *args]) == 0  # now it holds a data set: a resume
    capsys.readouterr()

    visited = ROOT / "data" / "visited"
    other = tmp_path / "visited"
    other.mkdir()
    (other / "manifest.json").write_bytes((visited / "manifest.json").read_bytes())
    for flags in ([], ["--force"]):
        assert main(["generate", "--out", str(other), *args, *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--out {other}" in err[0], err
    assert (other / "manifest.json").read_bytes() == (visited / "manifest.json").read_bytes()
    assert [p.name for p in other.iterdir()] == ["manifest.json"]
