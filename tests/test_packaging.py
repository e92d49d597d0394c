"""The installable package: what the wheel carries, where the commands read and write by default, the extras' skips.

.ci/run also builds the wheel, installs it in a fresh environment outside the checkout and runs evaluate,
value-report and marl-report there; these tests check the same things quickly from the checkout.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from extras import EXTRAS, REQUIRE_ENV, missing_reason, require

ROOT = Path(__file__).resolve().parents[1]


def _tracked(*paths: str) -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z", *paths], cwd=ROOT, capture_output=True, check=True)
    return [p for p in out.stdout.decode().split("\0") if p]


def _package_data() -> dict[str, list[str]]:
    tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python >= 3.11")
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return config["package-data"]


@pytest.mark.parametrize(
    ("package", "source", "tracked"),
    [
        ("intersection_data", "data", "data"),
        ("agents", "agents", "agents/models"),
        ("agents", "agents", "agents/costate_models"),
        ("agents", "agents", "agents/marl_policies"),
    ],
)
def test_the_wheel_carries_every_shipped_file(package, source, tracked):
    """Every committed file of the shipped data, networks and policies matches the package-data globs (expanded as
    setuptools expands them), so ``pip install .`` installs what the commands read by default."""
    shipped = {
        str(Path(p).relative_to(source)) for p in _tracked(tracked) if Path(p).name not in (".gitignore", "__init__.py")
    }
    assert shipped, f"nothing committed under {tracked}"
    # the lattice's training splits are train-conditioned's input, not what a command reads by default
    shipped = {p for p in shipped if not (p.startswith("lattice/") and "/test_" not in p and p.endswith(".npz"))}
    globs = _package_data()[package]
    carried = {p for pattern in globs for p in glob.glob(pattern, root_dir=ROOT / source)}
    assert sorted(shipped - carried) == [], f"committed under {tracked} but not in the wheel: fix package-data"


def test_the_shipped_data_is_the_checkouts_data_directory():
    """In a checkout importlib.resources finds the package ``intersection_data`` in the top-level data/ (through
    the link beside it), and every reader default lies in it or in agents/."""
    from agents.marl_policy import MARL_POLICY_DIR, shipped_policy_dirs
    from agents.value_net import MODEL_DIR
    from training.dataset.format import default_data_dir, shipped_data_root
    from training.value_nets.accuracy import SHIPPED_VISITED, default_visited_dirs

    assert shipped_data_root() == (ROOT / "data").resolve()
    assert (default_data_dir() / "manifest.json").is_file()
    assert [d.name for d in default_visited_dirs()] == list(SHIPPED_VISITED)
    assert MODEL_DIR == (ROOT / "agents" / "models").resolve() and (MODEL_DIR / "a_a.pt").is_file()
    assert MARL_POLICY_DIR == (ROOT / "agents" / "marl_policies").resolve() and len(shipped_policy_dirs()) == 5


def _digest(directory: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(directory.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(directory)).encode() + p.read_bytes())
    return h.hexdigest()


def test_generate_and_gradients_write_under_the_working_directory_by_default(tmp_path, monkeypatch):
    """Without --out / --data, generate writes runs/nash under the working directory and gradients adds to it;
    the shipped data set is not touched (it is package data, read-only to the commands)."""
    from training.__main__ import main
    from training.dataset.format import default_data_dir

    shipped = default_data_dir()
    before = (shipped / "manifest.json").read_bytes(), sorted(p.name for p in shipped.iterdir())
    monkeypatch.chdir(tmp_path)
    args = ["generate", "--theta", "a_a", "--split", "test", "--limit", "1", "--workers", "1", "--guesses", "paper_1"]
    assert main(args) == 0
    assert (tmp_path / "runs" / "nash" / "cases" / "a_a" / "test_000.npz").is_file()
    assert main(["gradients", "--theta", "a_a", "--workers", "1", "--no-progress"]) == 0
    assert (tmp_path / "runs" / "nash" / "gradients" / "a_a" / "test_000.npz").is_file()
    assert ((shipped / "manifest.json").read_bytes(), sorted(p.name for p in shipped.iterdir())) == before


CONFIGS = {
    "aggregate": "training.dataset.aggregate:AggregateConfig",
    "train": "training.value_nets.config:TrainConfig",
    "value-report": "training.value_nets.accuracy:ValueReportConfig",
}
"""The config dataclass whose fields a command's flags are generated from."""


def _default(command: str, dest: str):
    """What ``command`` runs with when the flag ``dest`` is not given: its parsed default, or for a flag generated
    from a config dataclass (parsed as None, "not given") the field's default."""
    from training.__main__ import command_parser

    value = getattr(command_parser(command).parse_args([command]), dest)
    if value is None:
        module, name = CONFIGS[command].split(":")
        field = {f.name: f for f in dataclasses.fields(getattr(importlib.import_module(module), name))}[dest]
        value = field.default if field.default is not dataclasses.MISSING else field.default_factory()
    return value


@pytest.mark.parametrize(
    ("command", "dest"),
    [("visited", "out"), ("aggregate", "data"), ("aggregate", "out"), ("train", "out"), ("evaluate", "out")],
)
def test_writers_default_to_a_directory_under_the_working_directory(command, dest):
    """The default output of every command that writes is a relative path: under the working directory, never
    the shipped data set or networks (generate and gradients: the test above; marl: runs/marl/<run>)."""
    from training.dataset.format import shipped_data_root

    value = _default(command, dest)
    assert not Path(value).is_absolute(), (command, dest, value)
    assert Path(value).parts[0] in ("runs", "results"), (command, dest, value)
    assert not str(value).startswith("data"), shipped_data_root()


def test_readers_default_to_the_shipped_data():
    """value-report, train and aggregate's visited-state set read the shipped data by default."""
    from training.dataset.format import default_data_dir, shipped_data_root

    assert Path(_default("value-report", "data")) == default_data_dir()
    assert Path(_default("train", "data")) == default_data_dir()
    assert Path(_default("aggregate", "visited")) == shipped_data_root() / "visited"


def test_a_missing_extra_skips_naming_it_and_fails_under_ci(monkeypatch):
    monkeypatch.delenv(REQUIRE_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match=r'needs the marl extra: pip install -e "\.\[marl\]"'):
        require("marl", "no_such_module_for_this_test")
    monkeypatch.setenv(REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match="needs the ray extra"):
        require("ray", "no_such_module_for_this_test")
    assert require("marl", "json", "os").__name__ == "json"  # present modules: the first one back
    with pytest.raises(ValueError, match="unknown extra"):
        require("gpu")


def test_every_extra_of_pyproject_is_known_to_the_tests():
    """The tests' list of extras (tests/extras.py) is pyproject.toml's, less dev (the test tools themselves)."""
    tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python >= 3.11")
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(extras) - {"dev"} == set(EXTRAS)
    assert missing_reason("ray") == 'needs the ray extra: pip install -e ".[ray]"'


def test_the_data_package_imports_from_a_checkout_without_installing(tmp_path):
    """With only the checkout on the path (no install), from another directory, the data package is found."""
    code = "import importlib.resources as r; print(r.files('intersection_data'))"
    env = {"PYTHONPATH": str(ROOT)}  # -S: no site-packages, so no installed copy can answer
    shown = subprocess.run([sys.executable, "-S", "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert shown.returncode == 0, shown.stderr
    assert Path(shown.stdout.strip()).resolve() == (ROOT / "data").resolve()
