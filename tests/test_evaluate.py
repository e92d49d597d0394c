"""The evaluation harness: paired statistics by hand, outputs consistent with the engine, one run per
output directory, results that re-load, modules that import alone, CLI end to end."""

import ast
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from intersection_env.params import DEFAULT_PARAMS
from training.evaluation.evaluate import EvalConfig, build_scenarios, evaluate, paired_comparison, summarise
from training.evaluation.store import EvalResult, strict_json

EVALUATION = Path(__file__).resolve().parent.parent / "training" / "evaluation"


def test_paired_comparison_by_hand():
    a = [1.0, 2.0, 3.0, 4.0, 5.0, 5.0]
    b = [0.0, 2.0, 1.0, 5.0, 2.0, 5.0 + 1e-9]
    c = paired_comparison(a, b, tie_tolerance=1e-6)
    assert (c["wins"], c["losses"], c["ties"]) == (3, 1, 2)
    assert c["mean_difference"] == pytest.approx((1 + 0 + 2 - 1 + 3 - 1e-9) / 6)
    # sign test: 3 wins of 4 untied, two-sided binomial = 2 * P(X >= 3) = 2 * 5/16
    assert c["sign_test_p"] == pytest.approx(10 / 16)
    # Wilcoxon on untied diffs (1, 2, -1, 3): ranks |d| = 1.5, 3, 1.5, 4; W- = 1.5; exact n=4 two-sided
    # with ties in |d| scipy uses the normal approximation; check it is a valid probability and the all-tie case
    assert 0.0 < c["wilcoxon_p"] <= 1.0
    same = paired_comparison([1.0, 2.0], [1.0, 2.0])
    assert (same["ties"], same["wilcoxon_p"], same["sign_test_p"]) == (2, 1.0, 1.0)
    with pytest.raises(ValueError, match="equal"):
        paired_comparison([1.0], [1.0, 2.0])


def test_config_validation():
    with pytest.raises(ValueError, match="thetas"):
        EvalConfig(thetas=("a_b",))
    with pytest.raises(ValueError, match="empathy"):
        EvalConfig(empathy=("kind",))
    with pytest.raises(ValueError, match="epsilon"):
        EvalConfig(epsilon=2.0)
    with pytest.raises(ValueError, match="duplicates"):
        EvalConfig(thetas=("a_na", "1,5"))
    for grid in ((100.0,), (float("nan"),), (0.0, 0.0)):
        with pytest.raises(ValueError, match="action grid"):
            EvalConfig(action_grid=grid)
    # every spelling parse_theta_pair / empathy_pair accept, stored as names
    cfg = EvalConfig(thetas=("1,5", ("na", "a")), empathy=(("e", "ne"), "e_e"))
    assert cfg.thetas == ("a_na", "na_a") and cfg.empathy == ("e_ne", "e_e")


def test_scenario_space_size_and_labels():
    cfg = EvalConfig()
    scenarios, labels = build_scenarios(cfg)
    assert len(scenarios) == 36 * 2 * 2 * 5
    assert len({(lab["d1"], lab["d2"], lab["prior"], lab["theta"], lab["empathy"]) for lab in labels}) == len(labels)
    s, lab = scenarios[0], labels[0]
    assert s.x0 == (lab["d1"], 18.0, lab["d2"], 18.0) and s.theta == tuple(lab["theta"].split("_"))


def _first_by_hand(states: np.ndarray, dt: float) -> int:
    """Who reaches the zone start first: linear interpolation of each car's crossing time, ties to car 1."""
    lo = DEFAULT_PARAMS.physical_zone[0]
    times = []
    for d in (states[:, 0], states[:, 2]):
        k = next((k for k in range(len(d)) if d[k] >= lo), None)
        if k is None:
            times.append(math.inf)
        elif k == 0:
            times.append(0.0)
        else:
            times.append((k - 1 + (lo - d[k - 1]) / (d[k] - d[k - 1])) * dt)
    if math.isinf(times[0]) and math.isinf(times[1]):
        return 1 if states[-1, 0] >= states[-1, 2] else 2
    return 1 if times[0] <= times[1] else 2


def test_outputs_agree_with_the_engine(tmp_path):
    cfg = EvalConfig(d_values=(15.0, 18.0), empathy=("e_e", "ne_ne", "complete"))
    res = evaluate(cfg, out=tmp_path, value_set=AnalyticValueSet(), progress=False)
    with (tmp_path / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4 * 2 * 2 * 3
    required = {
        "d1",
        "d2",
        "prior",
        "theta",
        "empathy",
        "value_1",
        "value_2",
        "social_value",
        "collision",
        "min_distance",
        "correct_1",
        "correct_2",
    }
    assert required <= set(rows[0])
    for r, s in zip(rows, range(len(rows)), strict=True):
        assert int(r["first"]) == _first_by_hand(res.batch.states[s], DEFAULT_PARAMS.dt)
        np.testing.assert_allclose(float(r["social_value"]), res.batch.values[s].sum(), rtol=1e-12)
        assert int(r["collision"]) == int(res.batch.collision[s])
        if r["empathy"] == "complete":
            assert float(r["correct_1"]) == 1.0 and float(r["correct_2"]) == 1.0
    summary = json.loads((tmp_path / "summary.json").read_text())
    # recompute one H1 comparison from the CSV
    h1 = {(c["theta"], c["prior"]): c for c in summary["hypotheses"]["H1"]["cases"]}
    sel = {
        e: {
            (r["d1"], r["d2"]): float(r["social_value"])
            for r in rows
            if r["theta"] == "a_a" and r["prior"] == "na" and r["empathy"] == e
        }
        for e in ("e_e", "ne_ne")
    }
    keys = sorted(sel["e_e"])
    diff = np.array([sel["e_e"][k] - sel["ne_ne"][k] for k in keys])
    assert h1[("a_a", "na")]["wins"] == int((diff > 1e-6).sum())
    assert h1[("a_a", "na")]["mean_difference"] == pytest.approx(diff.mean())
    assert set(h1) == {("a_a", "na"), ("na_na", "a")}
    assert {(c["theta"], c["prior"]) for c in summary["hypotheses"]["H2"]["cases"]} == {("a_a", "a"), ("na_na", "na")}
    report = (tmp_path / "report.md").read_text()
    for name in ("interactions.png", "social_value_difference.png", "collision_term.png"):
        assert (tmp_path / name).stat().st_size > 10_000
        assert name in report


def test_quick_cli_end_to_end(tmp_path):
    pytest.importorskip("agents.value_net")
    from agents.value_net import MODEL_DIR

    if not all((Path(MODEL_DIR) / f).exists() for f in ("a_a.pt",)):
        pytest.skip("shipped value networks are not in agents/models yet")
    from training.__main__ import main

    assert main(["evaluate", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 9 * 2 * 2 * 3
    assert (tmp_path / "report.md").exists() and (tmp_path / "episodes.csv").exists()


SMALL = {"d_values": (15.0, 18.0), "empathy": ("e_e", "ne_ne")}


@pytest.fixture
def fast_figures(monkeypatch):
    """evaluation_figures that writes two small placeholder pictures under their real names (the real
    pictures are drawn in test_outputs_agree_with_the_engine)."""
    from training.evaluation import figures as plots

    def figures(result, out, value_set=None, data_dir=None):
        paths = {name: Path(out) / f"{name}.png" for name in plots.FIGURES[:2]}
        for path in paths.values():
            path.write_bytes(b"png")
        return paths

    monkeypatch.setattr(plots, "evaluation_figures", figures)


def test_rerun_removes_only_its_own_stale_files(tmp_path, fast_figures):
    out = tmp_path / "run"
    first = evaluate(EvalConfig(**SMALL), out=out, value_set=AnalyticValueSet(), progress=False)
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs and (out / "report.md").exists() and set(pngs) <= set(first.files)
    (out / "notes.txt").write_text("mine")  # a file the user put there
    second = evaluate(
        EvalConfig(**SMALL, thetas=("a_a",), plots=False), out=out, value_set=AnalyticValueSet(), progress=False
    )
    left = sorted(p.name for p in out.iterdir())
    assert left == sorted(["config.json", "episodes.csv", "summary.json", "trajectories.npz", "notes.txt"])
    assert sorted(second.removed) == sorted([*pngs, "report.md"])
    config = json.loads((out / "config.json").read_text())
    assert config["thetas"] == ["a_a"] and sorted(config["files"]) == sorted(second.files)
    with (out / "episodes.csv").open() as fh:
        assert {r["theta"] for r in csv.DictReader(fh)} == {"a_a"}


class _NoSweep:
    """A value set that fails the moment a sweep uses it."""

    theta_pairs = ("a_a", "a_na", "na_a", "na_na")

    def values(self, *args, **kwargs):
        raise AssertionError("the sweep started")


def test_out_that_is_a_file_or_foreign_directory_is_refused_before_work(tmp_path):
    target = tmp_path / "results"
    target.write_text("not a directory")
    with pytest.raises(NotADirectoryError, match="is a file"):
        evaluate(EvalConfig(**SMALL), out=target, value_set=_NoSweep(), progress=False)
    assert target.read_text() == "not a directory"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "report.md").write_text("someone else's")
    with pytest.raises(FileExistsError, match="--force"):
        evaluate(EvalConfig(**SMALL), out=foreign, value_set=_NoSweep(), progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["report.md"]
    # with force it writes, and a rerun never removes the file it did not write
    evaluate(EvalConfig(**SMALL, plots=False), out=foreign, value_set=AnalyticValueSet(), progress=False, force=True)
    evaluate(EvalConfig(**SMALL, plots=False), out=foreign, value_set=AnalyticValueSet(), progress=False)
    assert (foreign / "report.md").read_text() == "someone else's"


def test_hypotheses_without_their_comparison_are_not_tested(tmp_path, capsys, fast_figures):
    from training.evaluation.evaluate import _print_summary

    res = evaluate(
        EvalConfig(d_values=(15.0,), empathy=("e_e",)), out=tmp_path, value_set=AnalyticValueSet(), progress=False
    )
    for name in ("H1", "H2"):
        h = res.summary["hypotheses"][name]
        assert h["tested"] is False and h["supported"] is None and h["cases"] == []
        assert "needs e_e and ne_ne" in h["not_tested"]
    _print_summary(res)
    out = capsys.readouterr().out
    assert "H1" in out and "not tested (needs e_e and ne_ne with a wrong-belief prior" in out
    assert "NOT supported" not in out
    report = (tmp_path / "report.md").read_text()
    assert "**not tested**" in report and "not supported" not in report
    # only the right-belief settings: H2 tested, H1 not
    rows = res.rows
    part = summarise(rows, EvalConfig(d_values=(15.0,), thetas=("a_a",), priors=("a",), empathy=("e_e", "ne_ne")))
    assert part["hypotheses"]["H1"]["tested"] is False and part["hypotheses"]["H2"]["tested"] is False
    res2 = evaluate(
        EvalConfig(d_values=(15.0,), thetas=("a_a",), priors=("a",), empathy=("e_e", "ne_ne")),
        out=None,
        value_set=AnalyticValueSet(),
        progress=False,
    )
    assert res2.summary["hypotheses"]["H1"]["tested"] is False
    assert res2.summary["hypotheses"]["H2"]["tested"] is True


def _strict(text: str):
    def refuse(token):
        raise ValueError(f"invalid JSON constant {token}")

    return json.loads(text, parse_constant=refuse)


def test_json_is_strict(tmp_path):
    assert _strict(strict_json({"p": float("nan"), "q": [float("inf"), 1.5]})) == {"p": None, "q": [None, 1.5]}
    res = evaluate(EvalConfig(**SMALL, plots=False), out=None, value_set=AnalyticValueSet(), progress=False)
    res.summary["comparisons"][0]["wilcoxon_p"] = float("nan")
    res.seconds["sweep"] = float("nan")
    res.save(tmp_path)
    summary = _strict((tmp_path / "summary.json").read_text())
    assert summary["comparisons"][0]["wilcoxon_p"] is None and summary["seconds"]["sweep"] is None
    _strict((tmp_path / "config.json").read_text())


def test_result_round_trips_through_its_files(tmp_path):
    res = evaluate(EvalConfig(**SMALL, plots=False), out=tmp_path, value_set=AnalyticValueSet(), progress=False)
    back = EvalResult.load(tmp_path)
    assert back.config == res.config and back.rows == res.rows and back.summary == res.summary
    assert back.seconds == res.seconds and sorted(back.files) == sorted(res.files)
    for name in ("states", "actions", "action_index", "other_theta", "planning", "rewards", "values", "collision"):
        np.testing.assert_array_equal(getattr(back.batch, name), getattr(res.batch, name), err_msg=name)
    np.testing.assert_array_equal(back.batch.min_distance, res.batch.min_distance)
    np.testing.assert_array_equal(back.batch.correct, res.batch.correct)
    np.testing.assert_allclose(back.batch.beliefs, res.batch.beliefs, rtol=1e-6, atol=1e-7)  # stored as float32
    assert back.batch.params == res.batch.params and [s.x0 for s in back.batch.scenarios] == [
        s.x0 for s in res.batch.scenarios
    ]
    # the pictures redraw from the loaded result alone
    from training.evaluation import figures as plots

    assert plots.plot_interactions(tmp_path / "again.png", back).stat().st_size > 10_000


@pytest.mark.parametrize(
    "module",
    [
        "training.evaluation.store",
        "training.evaluation.evaluate",
        "training.evaluation.figures",
        "training.evaluation.report",
    ],
)
def test_each_module_imports_alone(module):
    subprocess.run([sys.executable, "-c", f"import {module}"], check=True, cwd=EVALUATION.parent.parent)


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_no_import_circle_between_evaluate_plots_report():
    for reader in ("figures", "report", "store"):
        imported = _imports(EVALUATION / f"{reader}.py")
        others = {f"training.evaluation.{m}" for m in ("evaluate", "figures", "report") if m != reader}
        assert not imported & others, f"training/evaluation/{reader}.py imports {imported & others}"
