"""The evaluation harness: paired statistics by hand, outputs consistent with the engine, CLI end to end."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet

from intersection_env.params import DEFAULT_PARAMS
from training.evaluate import EvalConfig, build_scenarios, evaluate, first_to_pass, paired_comparison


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


def test_scenario_space_size_and_labels():
    cfg = EvalConfig()
    scenarios, labels = build_scenarios(cfg)
    assert len(scenarios) == 36 * 2 * 2 * 5
    assert len({(lab["d1"], lab["d2"], lab["prior"], lab["theta"], lab["empathy"]) for lab in labels}) == len(labels)
    s, lab = scenarios[0], labels[0]
    assert s.x0 == (lab["d1"], 18.0, lab["d2"], 18.0) and s.theta == tuple(lab["theta"].split("_"))


def test_first_to_pass():
    lo = DEFAULT_PARAMS.physical_zone[0]
    traj = np.zeros((3, 3, 4))
    traj[0, :, 0] = [lo - 2, lo - 1, lo + 1]  # car 1 enters at step 2
    traj[0, :, 2] = [lo - 2, lo - 1.5, lo - 0.5]  # car 2 never does
    traj[1, :, 0] = [lo - 3, lo - 2, lo + 0.1]
    traj[1, :, 2] = [lo - 3, lo + 0.5, lo + 1]  # car 2 first
    traj[2, :, 0] = traj[2, :, 2] = lo - 5  # nobody
    np.testing.assert_array_equal(first_to_pass(traj, DEFAULT_PARAMS), [1, 2, 0])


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
