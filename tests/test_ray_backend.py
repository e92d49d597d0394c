"""``generate --backend ray``: the same case files as the local backend, and resumable after a kill.

Skipped when Ray is not installed (``pip install -e ".[ray]"``; CI installs it). One local Ray
instance with 2 CPUs serves the whole module (Ray takes seconds to start).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from extras import require

from intersection_env.nash import SolverSettings
from training.dataset.format import load_manifest
from training.dataset.generate import run_generate
from training.dataset.starts import write_starts

ray = require("ray")

ROOT = Path(__file__).resolve().parents[1]
GUESSES = ("paper_1", "paper_2")  # two guesses keep the runs short
FAST = SolverSettings(guesses=GUESSES)
ENTRY_KEYS = ("theta", "split", "index", "x0", "t0", "certified", "values", "guess", "first", "file", "sha256")


def _case_bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "cases").rglob("*.npz"))}


def _entries(out: Path) -> dict[str, dict]:
    return {cid: {k: e.get(k) for k in ENTRY_KEYS} for cid, e in load_manifest(out)["cases"].items()}


def _starts(out: Path) -> None:
    """A tiny start set: one case at t0 = 0 and one at t0 = 0.5 s (a time-shifted solve)."""
    write_starts(out, "a_na", "mini", [[16.0, 18.0, 19.0, 18.0], [26.0, 20.0, 27.5, 17.0]], [0.0, 0.5])


@pytest.fixture(scope="module")
def local_ray():
    """This process's Ray instance (2 CPUs); ``run_generate(backend="ray")`` uses it and leaves it running."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield
    ray.shutdown()


def _generate(out: str | Path, backend: str) -> None:
    """The module's small data set: the first test-mesh case and the two starts of ``mini``."""
    run_generate(out, ["a_na"], "test", workers=2, limit=1, progress=False, settings=FAST, backend=backend)
    run_generate(out, ["a_na"], "mini", workers=2, progress=False, settings=FAST, backend=backend)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The small data set solved by the local backend."""
    out = tmp_path_factory.mktemp("local")
    _starts(out)
    _generate(out, "local")
    assert len(load_manifest(out)["cases"]) == 3
    return out


def test_ray_backend_writes_the_local_backends_bytes(tmp_path, local_ray, reference):
    out = tmp_path / "ray"
    _starts(out)
    _generate(out, "ray")
    assert ray.is_initialized()  # an instance this process started is used and left running
    assert _case_bytes(out) == _case_bytes(reference)
    assert _entries(out) == _entries(reference)


def _n_cases(out: Path) -> int:
    try:
        return len(json.loads((out / "manifest.json").read_text())["cases"])
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


def test_killed_ray_run_resumes_to_identical_bytes(tmp_path, local_ray, reference):
    """SIGKILL on a Ray run (its own local instance, in a subprocess) once its first case is on disk;
    rerunning completes the same case files as the local backend."""
    out = tmp_path / "killed"
    _starts(out)
    code = (  # _generate(sys.argv[1], "ray"), without importing this test module
        "import sys; from intersection_env.nash import SolverSettings; "
        "from training.dataset.generate import run_generate; "
        f"s = SolverSettings(guesses={GUESSES!r}); "
        "run_generate(sys.argv[1], ['a_na'], 'test', workers=2, limit=1, progress=False, settings=s, backend='ray'); "
        "run_generate(sys.argv[1], ['a_na'], 'mini', workers=2, progress=False, settings=s, backend='ray')"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(out)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 90
        while _n_cases(out) < 1 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and the Ray instance it started
        proc.wait()
    n_first = _n_cases(out)
    assert 1 <= n_first < 3, f"the run should have been killed between its first and last case ({n_first})"

    _generate(out, "ray")
    assert _case_bytes(out) == _case_bytes(reference)
    assert _entries(out) == _entries(reference)
    assert not list(out.rglob("*.tmp"))


def test_an_address_where_nothing_listens_is_one_error_line_and_nothing_written(tmp_path, capsys):
    """Nothing listens on port 1 of this machine: refused at once (not after minutes of Ray retries), before the
    directory is touched."""
    from training.__main__ import main

    out = tmp_path / "d"
    args = ["generate", "--out", str(out), "--split", "test", "--limit", "1", "--workers", "1"]
    initialized = ray.is_initialized()  # the module's local instance may be running
    assert main([*args, "--backend", "ray", "--address", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--address 127.0.0.1:1" in err[0], err
    assert not out.exists()
    assert ray.is_initialized() == initialized  # no Ray instance started or stopped
