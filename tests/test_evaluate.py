"""The evaluation harness: paired statistics by hand, outputs consistent with the engine, one run per
output directory, results that re-load, modules that import alone, CLI end to end."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from analytic_values import AnalyticValueSet
from scipy import stats

from intersection_env.params import DEFAULT_PARAMS
from training.evaluation.evaluate import EvalConfig, build_scenarios, evaluate, paired_comparison, summarise
from training.evaluation.store import EvalResult
from training.io import strict_json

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
    cfg = EvalConfig(d_values=(15.0, 18.0), empathy=("e_e", "ne_ne", "complete"), decision_rule="value")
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
    # both decision rules: the default (costate) run in --out, the paper's rule in <out>/value
    for where, rule in ((tmp_path, "costate"), (tmp_path / "value", "value")):
        summary = json.loads((where / "summary.json").read_text())
        assert summary["episodes"] == 9 * 2 * 2 * 3
        assert json.loads((where / "config.json").read_text())["decision_rule"] == rule
        assert (where / "report.md").exists() and (where / "episodes.csv").exists()


SMALL = {"d_values": (15.0, 18.0), "empathy": ("e_e", "ne_ne"), "decision_rule": "value"}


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


def test_hypotheses_without_their_comparison_are_not_tested(tmp_path, fast_figures):
    from training.evaluation.report import evaluation_summary

    res = evaluate(
        EvalConfig(d_values=(15.0,), empathy=("e_e",), decision_rule="value"),
        out=tmp_path,
        value_set=AnalyticValueSet(),
        progress=False,
    )
    for name in ("H1", "H2"):
        h = res.summary["hypotheses"][name]
        assert h["tested"] is False and h["holds"] is None and h["cases"] == []
        assert "needs e_e and ne_ne" in h["not_tested"]
    out = "\n".join(evaluation_summary(res))
    assert "H1" in out and "not tested (needs e_e and ne_ne with a wrong-belief prior" in out
    assert "does NOT hold" not in out and res.summary["family"]["tests"] == 0
    report = (tmp_path / "report.md").read_text()
    assert "**not tested**" in report and "does NOT hold" not in report
    # only the right-belief settings: H2 tested, H1 not
    rows = res.rows
    part = summarise(rows, EvalConfig(d_values=(15.0,), thetas=("a_a",), priors=("a",), empathy=("e_e", "ne_ne")))
    assert part["hypotheses"]["H1"]["tested"] is False and part["hypotheses"]["H2"]["tested"] is False
    res2 = evaluate(
        EvalConfig(d_values=(15.0,), thetas=("a_a",), priors=("a",), empathy=("e_e", "ne_ne"), decision_rule="value"),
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
        "training.evaluation.study",
    ],
)
def test_each_module_imports_alone(module):
    subprocess.run([sys.executable, "-c", f"import {module}"], check=True, cwd=EVALUATION.parent.parent)


# ----------------------------------------------------------------------------- the one verdict rule
def _rows_with(differences: dict[tuple[str, str], np.ndarray]) -> list[dict]:
    """Episode rows on the 6 × 6 paper grid where (e,e) − (ne,ne) is ``differences[(θ*, prior)]`` (36,) in both
    reward modes ((ne,ne) at −100 everywhere)."""
    rows = []
    d = (15.0, 16.0, 17.0, 18.0, 19.0, 20.0)
    for (theta, prior), diff in differences.items():
        for emp in ("e_e", "ne_ne"):
            for k, (d1, d2) in enumerate((d1, d2) for d1 in d for d2 in d):
                v = -100.0 + (diff[k] if emp == "e_e" else 0.0)
                rows.append({"d1": d1, "d2": d2, "prior": prior, "theta": theta, "empathy": emp, "social_value": v,
                             "social_value_integrated": v, "collision": 0, "min_distance": 1.0, "correct_1": 0.0,
                             "correct_2": 0.0})  # fmt: skip
    return rows


def test_wins_at_some_x0_are_counts_and_never_a_verdict():
    """The old rule called H1 "supported" when (e,e) won at one x0; now H1 holds only with a positive mean whose
    interval excludes 0 after Holm, and H2 fails on a firm loss. Intervals and Holm p recomputed from the parts."""
    from training.evaluation.stats import bootstrap_mean_ci, holm

    wins_but_worse = np.r_[np.full(16, 1.0), np.full(4, -100.0), np.zeros(16)]  # 16 wins, mean −10.7
    gain = 50.0 + np.linspace(0.0, 1.0, 36)
    firm_loss = np.full(36, -5.0) + np.linspace(0.0, 0.1, 36)
    diffs = {
        ("a_a", "na"): wins_but_worse,
        ("a_a", "a"): firm_loss,
        ("na_na", "na"): np.zeros(36),
        ("na_na", "a"): gain,
    }
    cfg = EvalConfig(empathy=("e_e", "ne_ne"))
    summary = summarise(_rows_with(diffs), cfg)
    for hyps in (summary["hypotheses"], summary["integrated"]["hypotheses"]):
        h1 = {(c["theta"], c["prior"]): c for c in hyps["H1"]["cases"]}
        h2 = {(c["theta"], c["prior"]): c for c in hyps["H2"]["cases"]}
        weak = h1[("a_a", "na")]
        assert (weak["wins"], weak["losses"], weak["ties"]) == (16, 4, 16) and weak["mean_difference"] < 0
        assert weak["holds"] is False and h1[("na_na", "a")]["holds"] is True and hyps["H1"]["holds"] is False
        assert h2[("a_a", "a")]["holds"] is False and h2[("na_na", "na")]["holds"] is True
        assert hyps["H2"]["holds"] is False
    # the family: per (θ*, prior) of a_a/na, a_a/a, na_na/na, na_na/a, integrated then sampled
    order = [(s, m) for s in diffs for m in ("integrated", "sampled")]
    p_wilcoxon = [stats.wilcoxon(diffs[s][np.abs(diffs[s]) > 1e-6]).pvalue if np.any(diffs[s]) else 1.0
                  for s, _ in order]  # fmt: skip
    p_sign = []
    for s, _ in order:
        w, loss = int(np.sum(diffs[s] > 1e-6)), int(np.sum(diffs[s] < -1e-6))
        p_sign.append(stats.binomtest(w, w + loss).pvalue if w + loss else 1.0)
    adjusted = holm(p_wilcoxon + p_sign)
    assert summary["family"]["tests"] == 16
    for k, (setting, mode) in enumerate(order):
        view = summary["hypotheses"] if mode == "sampled" else summary["integrated"]["hypotheses"]
        case = next(c for h in view.values() for c in h["cases"] if (c["theta"], c["prior"]) == setting)
        lo, hi = bootstrap_mean_ci(diffs[setting], np.random.default_rng([cfg.rng_seed, k]), cfg.n_boot)
        assert (case["ci_low"], case["ci_high"]) == pytest.approx((lo, hi), abs=1e-9)
        assert case["wilcoxon_p_holm"] == pytest.approx(adjusted[k], rel=1e-9)
        assert case["sign_test_p_holm"] == pytest.approx(adjusted[len(order) + k], rel=1e-9)


def test_the_summary_lines_say_holds_only_when_the_rule_does():
    from training.evaluation.report import evaluation_summary

    diffs = {("a_a", "na"): np.r_[np.full(16, 1.0), np.full(4, -100.0), np.zeros(16)], ("na_na", "a"): np.full(36, 9.0)}
    cfg = EvalConfig(empathy=("e_e", "ne_ne"), priors=("na", "a"))
    rows = _rows_with(diffs)
    summary = summarise(rows, cfg)
    result = EvalResult(cfg, None, rows, summary, {"sweep": 1.0, "load_models": 0.5})
    lines = evaluation_summary(result)
    h1 = [line for line in lines if line.startswith("H1:")]
    assert h1 == [f"H1: {summary['hypotheses']['H1']['statement']} -> does NOT hold (1 of 2 cases hold)"] * 2
    case = next(line for line in lines if "theta*=a_a" in line)
    assert "wins/losses/ties 16/4/16" in case and case.endswith("-> does NOT hold")
    assert not any("supported" in line for line in lines)


# ----------------------------------------------------------------------------- the one output writer
def test_a_second_writer_is_refused_and_a_failed_first_run_leaves_nothing(tmp_path, capsys):
    from lock_holder import held_by_another_process

    from training.__main__ import main
    from training.io import DirectoryBusy

    out = tmp_path / "run"
    # another process holds the lock (the process holding a lock may take it again: aggregate does)
    with held_by_another_process(out) as pid, pytest.raises(DirectoryBusy, match=f"PID {pid}"):
        evaluate(EvalConfig(**SMALL), out=out, value_set=_NoSweep(), progress=False)
    assert issubclass(DirectoryBusy, OSError)  # the command line's one-line error, not a traceback
    with held_by_another_process(out) as pid:
        assert main(["evaluate", "--quick", "--no-plots", "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: output directory {out} is being written by"), err
    assert not any(out.iterdir())  # the refused run wrote nothing; the holder's lock file went with it
    out.rmdir()
    with pytest.raises(AssertionError, match="the sweep started"):
        evaluate(EvalConfig(**SMALL), out=out, value_set=_NoSweep(), progress=False)
    assert not out.exists()


def test_a_run_killed_while_writing_leaves_a_directory_the_next_run_cleans(tmp_path):
    """A writer that dies after its provisional config.json and a few files (and a temporary file): the
    directory is an evaluation's (not foreign), an unfinished one that does not load, and the next run into it
    removes what the dead run listed and did not write again, and its temporary file."""
    from training.evaluation.store import EVALUATE, OutputDir

    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), OutputDir(out, EVALUATE) as d:
        d.begin(["episodes.csv", "interactions.png"], {"note": "dying"})
        d.write("interactions.png", b"half a picture")
        (out / ".episodes.csv.x1y2.tmp").write_text("partial")
        raise KeyboardInterrupt
    meta = json.loads((out / "config.json").read_text())
    assert meta["complete"] is False and "interactions.png" in meta["files"]
    with pytest.raises(ValueError, match="did not finish"):
        EvalResult.load(out)
    res = evaluate(EvalConfig(**SMALL, plots=False), out=out, value_set=AnalyticValueSet(), progress=False)
    assert sorted(p.name for p in out.iterdir()) == res.files == json.loads((out / "config.json").read_text())["files"]
    assert "interactions.png" in res.removed and EvalResult.load(out).rows == res.rows
