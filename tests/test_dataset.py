"""The data set's on-disk format: damaged files and manifests, file modes, strict JSON, the default directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intersection_env.params import DEFAULT_PARAMS
from training.__main__ import main
from training.dataset import (
    file_sha256,
    load_manifest,
    load_split,
    new_manifest,
    read_case,
    write_case,
    write_manifest,
)

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "data" / "nash"


def _arrays(m: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "t": np.linspace(0.0, 3.0, m),
        "x": rng.normal(size=(m, 4)),
        "costate": rng.normal(size=(m, 2, 4)),
        "value": rng.normal(size=(m, 2)),
    }


def _one_case_set(directory: Path, with_sha: bool = True) -> Path:
    """A data directory with one certified case a_a/test_000; returns its case file."""
    rel = write_case(directory, "a_a/test_000", **_arrays())
    entry = {"theta": "a_a", "split": "test", "x0": [15.0, 18.0, 15.0, 18.0], "certified": True, "file": rel}
    if with_sha:
        entry["sha256"] = file_sha256(directory / rel)
    manifest = new_manifest(DEFAULT_PARAMS, {}, "test") | {"cases": {"a_a/test_000": entry}}
    write_manifest(directory, manifest)
    return directory / rel


def test_write_case_reproduces_the_shipped_bytes(tmp_path):
    """A case file's bytes depend only on its arrays: rewriting a shipped case gives the shipped file."""
    shipped = SHIPPED / "cases" / "a_na" / "test_004.npz"
    if not shipped.is_file():
        pytest.skip("no shipped data set")
    rel = write_case(tmp_path, "a_na/test_004", **read_case(SHIPPED, "cases/a_na/test_004.npz"))
    assert (tmp_path / rel).read_bytes() == shipped.read_bytes()


@pytest.mark.parametrize("with_sha", [True, False])
def test_damaged_case_file_is_a_value_error_naming_it(tmp_path, with_sha):
    path = _one_case_set(tmp_path, with_sha)
    assert len(load_split(tmp_path, "a_a", "test")) == 5
    good = path.read_bytes()

    path.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(ValueError, match=f"{path}.*damaged"):
        load_split(tmp_path, "a_a", "test")

    arrays = _arrays()
    del arrays["costate"]
    np.savez_compressed(path, **arrays)  # a readable npz without one array
    with pytest.raises(ValueError, match=f"{path}.*damaged"):
        load_split(tmp_path, "a_a", "test")

    np.savez_compressed(path, **(_arrays() | {"x": np.zeros((5, 3))}))  # wrong shape
    with pytest.raises(ValueError, match=f"{path}.*damaged"):
        load_split(tmp_path, "a_a", "test")

    path.unlink()  # listed but missing
    with pytest.raises(ValueError, match=f"{path}"):
        load_split(tmp_path, "a_a", "test")


def test_other_contents_are_caught_by_the_checksum(tmp_path):
    """A well-formed file with other numbers than were written is refused when the manifest has its sha256."""
    path = _one_case_set(tmp_path)
    np.savez_compressed(path, **_arrays(seed=1))
    with pytest.raises(ValueError, match=f"{path}.*SHA-256"):
        load_split(tmp_path, "a_a", "test")


@pytest.mark.parametrize(
    ("text", "what"),
    [
        (b"[]", "cases"),
        (b'{"format": "intersection-nash-dataset"}', "cases"),
        (b"{not json", "JSON"),
        (b"\xff\xfe", "JSON"),
    ],
)
def test_garbage_manifest_is_one_clear_error(tmp_path, capsys, text, what):
    (tmp_path / "manifest.json").write_bytes(text)
    path = tmp_path / "manifest.json"
    with pytest.raises(ValueError, match=what) as err:
        load_manifest(tmp_path)
    assert str(path) in str(err.value)
    # the CLI: one error line, exit code 2, the file untouched
    assert main(["generate", "--out", str(tmp_path), "--theta", "a_a", "--limit", "1", "--workers", "1"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0], lines
    assert path.read_bytes() == text


@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_files_get_normal_modes(tmp_path, mask):
    """Case files and the manifest get 0666 minus the umask, as ``open(..., "w")`` would (mkstemp gives 0600)."""
    old = os.umask(mask)
    try:
        path = _one_case_set(tmp_path)
        (tmp_path / "plain").write_text("")
    finally:
        os.umask(old)
    expected = (tmp_path / "plain").stat().st_mode & 0o777
    assert expected == 0o666 & ~mask
    assert path.stat().st_mode & 0o777 == expected
    assert (tmp_path / "manifest.json").stat().st_mode & 0o777 == expected


def test_rewriting_an_unchanged_manifest_leaves_the_file_alone(tmp_path):
    _one_case_set(tmp_path)
    path = tmp_path / "manifest.json"
    path.chmod(0o664)
    os.utime(path, ns=(1_000_000_000, 1_000_000_000))
    before = path.read_bytes()
    write_manifest(tmp_path, load_manifest(tmp_path))
    assert path.read_bytes() == before
    assert path.stat().st_mode & 0o777 == 0o664 and path.stat().st_mtime_ns == 1_000_000_000


def test_manifest_is_strict_json(tmp_path):
    manifest = new_manifest(DEFAULT_PARAMS, {}, "test")
    manifest["failed"] = {"a_a/test_000": {"values": [float("nan"), float("inf")], "gains": [np.float64("nan")]}}
    write_manifest(tmp_path, manifest)

    def refuse(name):
        raise ValueError(name)

    saved = json.loads((tmp_path / "manifest.json").read_text(), parse_constant=refuse)
    assert saved["failed"]["a_a/test_000"] == {"values": [None, None], "gains": [None]}


def test_default_data_dir_does_not_depend_on_the_working_directory(tmp_path):
    from training.dataset import default_data_dir

    code = "from training.dataset import default_data_dir; print(default_data_dir())"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    shown = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert Path(shown.stdout.strip()) == SHIPPED == default_data_dir()


def test_shipped_manifest_checksums_match_the_files():
    """Every shipped case entry records the SHA-256 of its file (computed from the files, nothing re-solved)."""
    if not (SHIPPED / "manifest.json").is_file():
        pytest.skip("no shipped data set")
    cases = load_manifest(SHIPPED)["cases"]
    assert len(cases) == 628
    for cid, entry in cases.items():
        assert entry.get("sha256") == file_sha256(SHIPPED / entry["file"]), cid
