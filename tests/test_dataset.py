"""The data set's on-disk format: damaged files and manifests, file modes, strict JSON, the default directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS
from training.__main__ import main
from training.dataset.format import (
    file_sha256,
    load_manifest,
    load_split,
    load_splits,
    new_manifest,
    read_case,
    write_case,
    write_manifest,
)
from training.dataset.starts import (
    WIDE_BOX,
    WIDE_COUNT,
    initial_states,
    other_order_starts,
    split_starts,
    split_starts_ordered,
    stored_start_sets,
    wide_starts,
    write_starts,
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
    from training.dataset.format import default_data_dir

    code = "from training.dataset.format import default_data_dir; print(default_data_dir())"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    shown = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert Path(shown.stdout.strip()) == SHIPPED == default_data_dir()


def test_shipped_manifest_checksums_match_the_files():
    """Every shipped case entry records the SHA-256 of its file (computed from the files, nothing re-solved)."""
    if not (SHIPPED / "manifest.json").is_file():
        pytest.skip("no shipped data set")
    cases = load_manifest(SHIPPED)["cases"]
    assert sum(e["split"] in ("train", "test") for e in cases.values()) == 628  # the paper's grids, all four pairs
    for cid, entry in cases.items():
        assert entry.get("sha256") == file_sha256(SHIPPED / entry["file"]), cid


# ------------------------------------------------------------------ splits, start sets, t0 (issue 12)
def test_start_sets_round_trip_and_refuse_conflicting_rewrites(tmp_path):
    x0 = np.array([[30.0, 20.0, 28.5, 16.0], [22.0, 24.0, 25.0, 18.5]])
    t0 = np.array([0.75, 0.25])
    path = write_starts(tmp_path, "a_na", "round1", x0, t0)
    assert path == tmp_path / "starts" / "a_na" / "round1.npz"
    got_x0, got_t0 = split_starts("round1", "a_na", directory=tmp_path)
    np.testing.assert_array_equal(got_x0, x0)
    np.testing.assert_array_equal(got_t0, t0)
    assert got_x0.dtype == np.float64
    assert stored_start_sets(tmp_path, "a_na") == ["round1"] and stored_start_sets(tmp_path, "a_a") == []

    before, stamp = path.read_bytes(), path.stat().st_mtime_ns
    write_starts(tmp_path, "a_na", "round1", x0.tolist(), t0.tolist())  # the same starts again: a no-op
    assert path.read_bytes() == before and path.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match=f"{path}.*other starts"):
        write_starts(tmp_path, "a_na", "round1", x0 + 0.5, t0)
    assert path.read_bytes() == before  # nothing overwritten
    # another θ pair has its own start set of that name
    write_starts(tmp_path, "na_a", "round1", x0[:1], t0[:1])
    assert split_starts("round1", "na_a", directory=tmp_path)[0].shape == (1, 4)


@pytest.mark.parametrize(
    ("split", "x0", "t0", "what"),
    [
        ("wide", [[20.0, 18.0, 20.0, 18.0]], [0.0], "built in"),
        ("all", [[20.0, 18.0, 20.0, 18.0]], [0.0], "bad split name"),
        ("a/b", [[20.0, 18.0, 20.0, 18.0]], [0.0], "bad split name"),
        ("s", [[20.0, 18.0, 20.0]], [0.0], r"\(N, 4\)"),
        ("s", [[20.0, 18.0, 20.0, 18.0]], [0.0, 0.05], r"\(N, 4\)"),
        ("s", [[20.0, np.nan, 20.0, 18.0]], [0.0], "non-finite"),
        ("s", [[20.0, 18.0, 20.0, 18.0]], [0.07], "k·dt"),
        ("s", [[20.0, 18.0, 20.0, 18.0]], [3.0], "k·dt"),
        ("s", [[20.0, 18.0, 20.0, 18.0]], [-0.05], "k·dt"),
    ],
)
def test_write_starts_rejects_bad_input(tmp_path, split, x0, t0, what):
    with pytest.raises(ValueError, match=what):
        write_starts(tmp_path, "a_a", split, x0, t0)
    assert not (tmp_path / "starts").exists() or not any((tmp_path / "starts").rglob("*.npz"))


def test_start_orders_round_trip_and_default_to_the_game_selection(tmp_path):
    x0 = np.array([[18.1, 18.0, 18.0, 18.0], [18.0, 18.0, 18.4, 18.0]])
    write_starts(tmp_path, "a_a", "o", x0, [0.0, 0.0], first=[2, 1])
    got = split_starts_ordered("o", "a_a", directory=tmp_path)
    np.testing.assert_array_equal(got[0], x0)
    np.testing.assert_array_equal(got[2], [2, 1])
    # all zeros is the same file as no orders; a start set without orders reads as zeros; built-ins are zeros
    a = write_starts(tmp_path, "a_a", "z", x0, [0.0, 0.0], first=[0, 0]).read_bytes()
    b = write_starts(tmp_path / "other", "a_a", "z", x0, [0.0, 0.0]).read_bytes()
    assert a == b
    np.testing.assert_array_equal(split_starts_ordered("z", "a_a", directory=tmp_path)[2], [0, 0])
    np.testing.assert_array_equal(split_starts_ordered("train", "a_a")[2], np.zeros(121))
    for bad in ([3, 1], [1], [-1, 0]):
        with pytest.raises(ValueError, match=r"first must be \(N,\)"):
            write_starts(tmp_path, "a_a", "bad", x0, [0.0, 0.0], first=bad)
    assert not (tmp_path / "starts" / "a_a" / "bad.npz").exists()


def test_other_order_starts_are_the_cases_next_to_a_case_of_the_other_order(tmp_path):
    """By hand on a manifest of six cases: (a) and (b) are 0.5 apart with other orders, (c) is 0.5 from (b) with
    (b)'s order and 1.0 from (a), (d) is (b)'s state at another start time, (e) a symmetric tie 0.5 from (a),
    (f) an other-order case itself (never a start of this kind)."""
    manifest = new_manifest(DEFAULT_PARAMS, {}, "test")

    def entry(k, x0, first, t0=0.0, **extra):
        e = {"theta": "a_a", "split": "s", "x0": x0, "t0": t0, "first": first, "certified": True}
        manifest["cases"][f"a_a/s_00{k}"] = e | extra

    entry(0, [18.5, 18.0, 18.0, 18.0], 1)  # (a)
    entry(1, [18.5, 18.0, 18.0, 18.5], 2)  # (b)
    entry(2, [18.5, 18.0, 18.0, 19.0], 2)  # (c)
    entry(3, [18.5, 18.0, 18.0, 18.5], 1, t0=0.5)  # (d)
    entry(4, [18.0, 18.0, 18.0, 18.0], 1)  # (e)
    entry(5, [18.5, 18.0, 18.0, 19.0], 1, order=1)  # (f): next to (c), ignored
    write_manifest(tmp_path, manifest)
    x0, t0, first = other_order_starts(tmp_path, "a_a", "s", radius=0.6)
    np.testing.assert_array_equal(x0, [[18.5, 18.0, 18.0, 18.0], [18.5, 18.0, 18.0, 18.5]])
    np.testing.assert_array_equal(first, [2, 1])
    np.testing.assert_array_equal(t0, [0.0, 0.0])
    x0, _, first = other_order_starts(tmp_path, "a_a", "s", radius=1.0)  # (c) is 1.0 from (a)
    np.testing.assert_array_equal(x0[2], [18.5, 18.0, 18.0, 19.0])
    assert first.tolist() == [2, 1, 1]
    with pytest.raises(ValueError, match="no certified cases of theta=a_a, split=t"):
        other_order_starts(tmp_path, "a_a", "t")
    with pytest.raises(ValueError, match="radius"):
        other_order_starts(tmp_path, "a_a", "s", radius=0.0)


def test_split_starts_of_the_meshes_and_of_a_missing_start_set(tmp_path):
    for split, n in (("train", 121), ("test", 36)):
        x0, t0 = split_starts(split, "a_a")
        np.testing.assert_array_equal(x0, initial_states(split))
        assert x0.shape == (n, 4) and np.array_equal(t0, np.zeros(n))
    with pytest.raises(ValueError, match=f"no starts for theta=a_a.*{tmp_path / 'starts' / 'a_a' / 'nope.npz'}"):
        split_starts("nope", "a_a", directory=tmp_path)
    with pytest.raises(ValueError, match="theta pair"):
        split_starts("train", "x_y")


def test_wide_split_is_seeded_per_theta_pair_and_within_its_box():
    p = DEFAULT_PARAMS
    starts = {th: wide_starts(th) for th in THETA_PAIRS}
    for theta, (x0, t0) in starts.items():
        again_x0, again_t0 = split_starts("wide", theta)
        np.testing.assert_array_equal(again_x0, x0)  # deterministic: the same numbers every call
        np.testing.assert_array_equal(again_t0, t0)
        assert x0.shape == (WIDE_COUNT, 4) and t0.shape == (WIDE_COUNT,)
        k = t0 / p.dt
        np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # decision times k·dt
        assert t0.min() == 0.0 and t0.max() == WIDE_BOX["t0_max"]
        d, v = x0[:, [0, 2]], x0[:, [1, 3]]
        assert v.min() >= WIDE_BOX["v_low"] and v.max() <= WIDE_BOX["v_high"]
        assert v.min() < 13 and v.max() > 27  # the draws fill the speed range, not a corner of it
        assert d.min() >= p.d0_low and d.max() <= p.zone_exit
        assert np.all(d >= (p.d0_low + WIDE_BOX["slow"] * t0)[:, None] - 1e-9)
        assert np.all(d <= (p.d0_high + WIDE_BOX["fast"] * t0)[:, None] + 1e-9)
        assert np.abs(d[:, 0] - d[:, 1]).max() <= WIDE_BOX["max_separation"]
        assert len({tuple(r) for r in x0}) == WIDE_COUNT
    # each θ pair draws its own stream
    firsts = {tuple(x0[0]) for x0, _ in starts.values()}
    assert len(firsts) == len(THETA_PAIRS)
    # the seed decides the starts (the visited-state test set's seed 1212 gives others)
    assert not np.array_equal(wide_starts("a_a", seed=1212)[0], starts["a_a"][0])


def _case_set(directory: Path, cases: dict[str, tuple[str, float, int]]) -> None:
    """A data directory with synthetic cases {case id: (split, t0, points)}; case k is certified unless k == 99."""
    entries = {}
    for cid, (split, t0, m) in cases.items():
        arrays = _arrays(m, seed=len(entries)) | {"t": np.linspace(t0, 3.0, m)}
        rel = write_case(directory, cid, **arrays)
        entry = {"theta": cid.split("/")[0], "split": split, "x0": arrays["x"][0].tolist(), "certified": True}
        entry |= {"file": rel, "sha256": file_sha256(directory / rel)}
        if t0:
            entry["t0"] = t0
        entries[cid] = entry
    write_manifest(directory, new_manifest(DEFAULT_PARAMS, {}, "test") | {"cases": entries})


def test_load_splits_concatenates_with_renumbered_cases_and_start_times(tmp_path):
    _case_set(
        tmp_path,
        {
            "a_a/test_000": ("test", 0.0, 5),
            "a_a/test_001": ("test", 0.0, 5),
            "a_a/round1_000": ("round1", 1.25, 3),
            "a_a/round1_001": ("round1", 0.5, 4),
            "na_na/round1_000": ("round1", 0.5, 4),  # another θ pair: never read for a_a
        },
    )
    data = load_splits(tmp_path, "a_a", ["round1", "test"])
    assert data.case_ids == ("a_a/round1_000", "a_a/round1_001", "a_a/test_000", "a_a/test_001")
    assert len(data) == 3 + 4 + 5 + 5
    np.testing.assert_array_equal(data.case, np.repeat([0, 1, 2, 3], [3, 4, 5, 5]))
    np.testing.assert_array_equal(data.t0, [1.25, 0.5, 0.0, 0.0])  # absent t0 (old entries) = 0
    assert data.x0.shape == (4, 4) and data.certified.all()
    for k, cid in enumerate(data.case_ids):  # every case's points are its own file's
        arrays = read_case(tmp_path, f"cases/{cid}.npz")
        np.testing.assert_array_equal(data.case_points(k)["value"], arrays["value"].astype(np.float64))
        assert data.case_points(k)["t"][0] == pytest.approx(data.t0[k])
    # a split named twice is read once; one split alone is load_split's answer
    assert load_splits(tmp_path, "a_a", ["test", "test"]).case_ids == ("a_a/test_000", "a_a/test_001")
    single = load_split(tmp_path, "a_a", "round1")
    assert single.case_ids == ("a_a/round1_000", "a_a/round1_001") and len(single) == 7
    # load_split over several: the splits that have cases, in name order
    assert load_split(tmp_path, "a_a", ["test", "round1", "wide"]).case_ids == data.case_ids
    with pytest.raises(ValueError, match="theta=a_a, split=wide"):
        load_splits(tmp_path, "a_a", ["test", "wide"])
    with pytest.raises(ValueError, match="bad split name"):
        load_splits(tmp_path, "a_a", ["test", "../x"])


def test_every_theta_pair_has_its_own_wide_stream():
    from intersection_env.params import HELD_OUT_THETA_PAIRS, THETA_LATTICE, THETA_PAIRS
    from training.dataset.starts import theta_stream_key

    names = [*THETA_LATTICE, *HELD_OUT_THETA_PAIRS]
    keys = [theta_stream_key(n) for n in names]
    assert len(set(keys)) == len(keys)
    assert [theta_stream_key(n) for n in THETA_PAIRS] == [(0,), (1,), (2,), (3,)]  # the shipped wide splits' streams
    first = [wide_starts(n, n=5)[0][0, 0] for n in ("2_3", "3_2", "1.5_3.5")]
    assert len(set(first)) == 3
