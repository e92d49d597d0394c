"""The study (training/evaluation: study, analysis, stats): statistics by hand, the analysis on synthetic
outcomes with known answers, the engine runs against `evaluate`, the output directory's rules, and a study
killed at a random moment (no worker outlives it; a rerun into its directory succeeds)."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from processes import alive, children
from scipy import stats

from training.evaluation.analysis import analyse
from training.evaluation.config import WRONG, EvalConfig
from training.evaluation.engine import run_task
from training.evaluation.evaluate import evaluate
from training.evaluation.figures import STUDY_FIGURE_FILES
from training.evaluation.stats import bootstrap_mean_ci, holm, paired_stats
from training.evaluation.store import STUDY, OutputDir, previous_run_files
from training.evaluation.study import study, write_study

ROOT = Path(__file__).resolve().parent.parent


def dense(**overrides) -> EvalConfig:
    """The study's preset with ``overrides``."""
    return EvalConfig.preset("dense", **overrides)


# ----------------------------------------------------------------------------- statistics
def test_holm_matches_a_hand_computation():
    # sorted 0.005, 0.01, 0.03, 0.04 -> ×4, ×3, ×2, ×1 = 0.02, 0.03, 0.06, 0.04 -> running max 0.02, 0.03, 0.06, 0.06
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02], rtol=1e-12)
    np.testing.assert_allclose(holm([0.5, 0.4]), [0.8, 0.8])  # 2·0.4 = 0.8, then max(0.8, 0.5)
    np.testing.assert_allclose(holm([0.6, 0.7]), [1.0, 1.0])  # capped at 1
    np.testing.assert_allclose(holm([0.02]), [0.02])
    for bad in ([0.1, np.nan], [1.5], [[0.1]]):
        with pytest.raises(ValueError, match="p-values"):
            holm(bad)


def test_bootstrap_interval_by_hand():
    rng = np.random.default_rng(0)
    lo, hi = bootstrap_mean_ci(np.full(7, 3.25), rng, 200)
    assert lo == hi == 3.25
    # two values 0 and 1: resampled means are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4 -> the 2.5 % and 97.5 %
    # quantiles are 0 and 1
    assert bootstrap_mean_ci(np.array([0.0, 1.0]), np.random.default_rng(1), 4000) == (0.0, 1.0)
    # normal data: the interval is about mean ± 1.96 σ/√n
    x = np.random.default_rng(2).normal(5.0, 2.0, 400)
    lo, hi = bootstrap_mean_ci(x, np.random.default_rng(3), 4000)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.15 * half)
    assert hi == pytest.approx(x.mean() + half, abs=0.15 * half)
    # seeded: the same generator seed gives the same interval
    assert bootstrap_mean_ci(x, np.random.default_rng(3), 4000) == (lo, hi)
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_mean_ci(np.array([]), rng)


def test_paired_stats_against_scipy():
    a = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0])
    b = np.array([2.0, 1.0, 1.0, 2.0, 3.0, 4.0, 2.0, 1.0])
    c = paired_stats(a, b, np.random.default_rng(0), 500)
    d = a - b  # +1 0 +3 −1 +2 +5 0 +5: 5 wins, 1 loss, 2 ties
    assert (c["wins"], c["losses"], c["ties"], c["n"]) == (5, 1, 2, 8)
    assert c["mean_difference"] == pytest.approx(d.mean())
    assert c["wilcoxon_p"] == pytest.approx(stats.wilcoxon(d[d != 0]).pvalue)
    assert c["sign_test_p"] == pytest.approx(stats.binomtest(5, 6).pvalue)
    assert c["ci_low"] <= d.mean() <= c["ci_high"]


# ----------------------------------------------------------------------------- the analysis on known outcomes
def _synthetic(config, gain):
    """Outcomes where (e,e) − (ne,ne) is gain(dt, seed, x0) in the wrong-belief settings and 0 in the right ones;
    car 1 leads at every x0 with d1 > d2; the trailer's estimate is always right with (e,e), nobody's with (ne,ne)."""
    data = {}
    rng = np.random.default_rng(0)
    for seed in config.seeds:
        for dt in (config.dt, *config.h3_dts):
            x0 = config.x0(dt)
            base = -100.0 + rng.normal(0.0, 1.0, len(x0))
            first = np.where(x0[:, 0] >= x0[:, 1], 1, 2)
            for theta, prior in config.settings():
                wrong = (theta, prior) in WRONG
                if dt != config.dt and not wrong:
                    continue
                for emp in config.empathy:
                    extra = gain(dt, seed, x0) if (wrong and emp == "e_e") else 0.0
                    correct = np.zeros((len(x0), 2))
                    if emp == "e_e" or not wrong:
                        correct[np.arange(len(x0)), 2 - first] = 1.0  # the trailer is right
                    data[(seed, dt, theta, prior, emp)] = {
                        "sampled": base + extra + 0.5,
                        "integrated": base + extra,
                        "first": first,
                        "correct": correct,
                        "collision": np.zeros(len(x0), bool),
                    }
    return data


SMALL = dense(seeds=(0, 1), d_values=(15.0, 16.0, 17.0, 18.0), speeds=(18.0,), n_boot=300)


def test_analysis_finds_a_known_effect_that_grows_with_the_interval():
    # a positive effect everywhere, larger at each larger ΔT: H1 firm in every seed, H2 untouched, H3 supported
    result = analyse(_synthetic(SMALL, lambda dt, seed, x0: 10.0 * dt + 1.0 + 0.01 * x0[:, 0]), SMALL)
    for key, v in result["verdicts"]["H1"].items():
        assert v["holds"] and (v["wins"], v["losses"], v["ties"]) == (16, 0, 0), key
    for key, v in result["verdicts"]["H2"].items():
        assert v["holds"] and (v["wins"], v["losses"], v["ties"]) == (0, 0, 16), key
    assert all(v.startswith("holds") for v in result["verdicts"]["H3"].values())
    h1 = next(c for c in result["h1_h2"] if c["hypothesis"] == "H1" and c["seed"] == "pooled")
    assert h1["mean_difference"] == pytest.approx(0.5 + 1.0 + 0.01 * 16.5)
    assert (h1["wins"], h1["losses"], h1["ties"]) == (16, 0, 0)
    levels = [c for c in result["h3_levels"] if c["theta"] == "a_a" and c["mode"] == "integrated" and c["seed"] == 0]
    assert [c["dt"] for c in levels] == [0.01, 0.05, 0.25, 1.0]
    np.testing.assert_allclose(
        [c["mean_difference"] for c in levels], [10 * dt + 1.165 for dt in (0.01, 0.05, 0.25, 1)]
    )
    # Holm over the family: every adjusted p-value is at least the raw one
    for c in result["h1_h2"] + result["h3_levels"] + result["h3_trend"]:
        assert c["wilcoxon_p_holm"] >= c["wilcoxon_p"] and c["sign_test_p_holm"] >= c["sign_test_p"]
    assert result["family"]["tests"] == 2 * (len(result["h1_h2"]) + len(result["h3_levels"]) + len(result["h3_trend"]))


def test_analysis_refuses_a_decreasing_effect_and_splits_policies_by_leader():
    result = analyse(_synthetic(SMALL, lambda dt, seed, x0: 5.0 - 4.0 * dt + 0.01 * x0[:, 1]), SMALL)
    assert all(v.startswith("does NOT hold") for v in result["verdicts"]["H3"].values())
    rows = result["policies"]["rows"]
    wrong_e = [r for r in rows if r["belief"] == "wrong" and r["empathy"] == "e_e"]
    assert wrong_e and all(r["trailer_correct"] == 1.0 and r["leader_correct"] == 0.0 for r in wrong_e)
    lead = np.mean(SMALL.x0()[:, 0] >= SMALL.x0()[:, 1])
    assert all(r["car_1_leads"] == pytest.approx(lead) for r in rows)
    claims = result["policies"]["claims"]
    assert claims["empathetic_correct_when_trailing"]["holds"]
    assert claims["nonempathetic_never_correct"]["holds"]
    # the map: every cell's mean difference by hand, and all cells consistent (the effect is positive everywhere)
    m = result["maps"]["a_a/na/integrated"]
    d = np.array(SMALL.d_values)
    np.testing.assert_allclose(m["mean"], np.broadcast_to(5.0 - 4.0 * 0.05 + 0.01 * d[None, :], (4, 4)))
    assert m["share_consistent_positive"] == 1.0


def test_analysis_sees_a_claim_fail():
    data = _synthetic(SMALL, lambda dt, seed, x0: 1.0 + 0 * x0[:, 0])
    data[(1, SMALL.dt, "na_na", "a", "ne_ne")]["correct"][3, 0] = 0.5  # one (ne,ne) car is right once
    claims = analyse(data, SMALL)["policies"]["claims"]
    assert not claims["nonempathetic_never_correct"]["holds"]


# ----------------------------------------------------------------------------- the engine runs
def test_a_study_run_equals_evaluate_on_the_same_scenarios():
    """The study's scenarios, slicing and leader column are evaluate's: same values in both modes, same first car."""
    cfg = dense(seeds=(0,), d_values=(15.0, 17.0, 19.0), speeds=(18.0,), workers=1)
    task = {"kind": "rollout", "index": 3, "config": cfg, "seed": 0, "dt": cfg.dt, "settings": [("na_na", "a")]}
    index, outcome = run_task(task)
    got = outcome["out"]
    assert index == 3
    ev = evaluate(EvalConfig(d_values=cfg.d_values, thetas=("na_na",), priors=("a",), empathy=cfg.empathy), out=None,
                  progress=False)  # fmt: skip
    for emp in cfg.empathy:
        rows = [r for r in ev.rows if r["empathy"] == emp]
        assert [(r["d1"], r["d2"]) for r in rows] == [(d1, d2) for d1, d2, _ in cfg.x0()]
        np.testing.assert_array_equal(got[("na_na", "a", emp)]["sampled"], [r["social_value"] for r in rows])
        np.testing.assert_array_equal(
            got[("na_na", "a", emp)]["integrated"], [r["social_value_integrated"] for r in rows]
        )
        np.testing.assert_array_equal(got[("na_na", "a", emp)]["first"], [r["first"] for r in rows])
        np.testing.assert_array_equal(got[("na_na", "a", emp)]["correct"][:, 0], [r["correct_1"] for r in rows])


def test_config_is_validated():
    for kwargs, match in (
        ({"seeds": ()}, "seeds"),
        ({"h3_dts": (0.05,)}, "h3_dts"),
        ({"h3_dts": (0.07,)}, "multiple of dt"),
        ({"empathy": ("kind",)}, "empathy"),
        ({"workers": 0}, "workers"),
        ({"h3_speeds": (17.0,)}, "h3_speeds"),
        ({"d_values": (15.0, 15.0)}, "duplicates"),
        ({"seeds": (0, 1), "models": "agents/models"}, "single seed"),
    ):
        with pytest.raises(ValueError, match=match):
            dense(**kwargs)
    cfg = dense(speeds=(16.0, 18.0), h3_speeds=(18.0,), d_values=(15.0, 16.0))
    assert len(cfg.x0()) == 8 and len(cfg.x0(0.25)) == 4
    np.testing.assert_array_equal(cfg.x0()[cfg.h3_mask()], cfg.x0(0.25))


# ----------------------------------------------------------------------------- the output directory
TINY = dense(
    seeds=(0,), d_values=(15.0, 19.0), speeds=(18.0,), h3_dts=(1.0,), closed_loop_dts=(), n_boot=100, workers=1
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "out"
    result, timing = study(TINY, out, progress=False)
    return out, result, timing


def test_the_study_writes_its_directory(tiny_run):
    out, result, timing = tiny_run
    meta = json.loads((out / "config.json").read_text())
    assert meta["written_by"] == STUDY and "complete" not in meta
    assert sorted(p.name for p in out.iterdir()) == meta["files"]  # no temporary file or lock left behind
    assert set(STUDY_FIGURE_FILES) <= set(meta["files"])
    assert meta["config"]["seeds"] == [0] and meta["x0"]["n"] == 4
    import hashlib

    from agents.value_net import MODEL_DIR

    shipped = hashlib.sha256((Path(MODEL_DIR) / "na_a.pt").read_bytes()).hexdigest()
    assert meta["networks_sha256"]["0"]["na_a"] == shipped  # the run names the networks that made its numbers
    assert timing["episodes"] == 4 * 2 * 4 + 2 * 2 * 4  # 4 settings × 2 empathy × 4 x0, H3: 2 × 2 × 4 at 1 s
    saved = json.loads((out / "study.json").read_text())
    assert saved["h1_h2"][0]["mean_difference"] == pytest.approx(result["h1_h2"][0]["mean_difference"])
    report = (out / "report.md").read_text()
    assert "## H3" in report and "forest.png" in report


def test_a_rerun_removes_only_the_previous_studys_stale_files(tiny_run, tmp_path):
    out, result, timing = tiny_run
    meta = json.loads((out / "config.json").read_text())
    (out / "stale.png").write_text("x")
    meta["files"].append("stale.png")
    (out / "config.json").write_text(json.dumps(meta))
    with OutputDir(out, STUDY) as directory:
        assert "stale.png" in directory.previous
        write_study(directory, TINY, result, timing, 0.0)
    assert not (out / "stale.png").exists() and directory.removed == ["stale.png"]
    assert sorted(p.name for p in out.iterdir()) == json.loads((out / "config.json").read_text())["files"]


def test_a_directory_no_study_wrote_is_refused_before_any_work(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="does not hold the output of `python -m training study`"):
        study(TINY, other, progress=False)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    with pytest.raises(NotADirectoryError):
        previous_run_files(other / "notes.txt", written_by=STUDY)
    assert previous_run_files(other, force=True, written_by=STUDY) == []
    evaluated = tmp_path / "evaluated"  # an evaluation's directory is not a study's
    evaluated.mkdir()
    (evaluated / "config.json").write_text(json.dumps({"written_by": "python -m training evaluate", "files": []}))
    with pytest.raises(FileExistsError):
        previous_run_files(evaluated, written_by=STUDY)


def test_the_command_line(tmp_path, capsys):
    from training.__main__ import main

    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "a").write_text("a")
    assert main(["study", "--quick", "--out", str(tmp_path / "x")]) == 2
    assert "does not hold the output" in capsys.readouterr().err
    assert main(["study", "--quick", "--seeds", "7", "--out", str(tmp_path / "y")]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["study", "--quick", "--workers", "0", "--out", str(tmp_path / "y")]) == 2
    assert not (tmp_path / "y").exists()


def test_quick_config_is_a_subset_of_the_full_one():
    q, f = EvalConfig.preset("quick"), EvalConfig.preset("dense")
    assert set(q.seeds) <= set(f.seeds) and set(q.d_values) <= set(f.d_values) and set(q.speeds) <= set(f.speeds)
    assert len(f.x0()) == 21 * 21 * 3 and {15.0, 16.0, 17.0, 18.0, 19.0, 20.0} <= set(f.d_values)
    assert replace(q, workers=1).workers == 1


# ----------------------------------------------------------------------------- the closed loop in both reward modes
def test_closed_loop_reports_pay_the_same_episodes_both_ways():
    """One closed-loop run scored both ways: the sampled report is closed_loop_report's, the integrated one pays the
    engine's integrated values, and its replay is the equilibrium replayed with integrated rewards."""
    from intersection_env.nash import replay_return
    from intersection_env.params import DEFAULT_PARAMS, theta_pair
    from training.dataset.format import default_data_dir, load_split
    from training.value_nets.closed_loop import closed_loop_report, closed_loop_reports

    both = closed_loop_reports(thetas=("na_a",))
    assert both["sampled"]["na_a"].to_dict() == closed_loop_report(thetas=("na_a",))["na_a"].to_dict()
    integ = both["integrated"]["na_a"]
    test = load_split(default_data_dir(), "na_a", "test")
    k = 5
    p = test.case_points(k)
    ret, _ = replay_return(
        p["t"], p["costate"], p["x"][0], theta_pair("na_a"), DEFAULT_PARAMS, reward_mode="integrated"
    )
    assert integ.cases[k].replay_social_value == pytest.approx(ret.sum(), rel=1e-12)
    assert integ.cases[k].closed_loop_first == both["sampled"]["na_a"].cases[k].closed_loop_first
    gaps = [c.closed_loop_social_value - s.closed_loop_social_value
            for c, s in zip(integ.cases, both["sampled"]["na_a"].cases, strict=True)]  # fmt: skip
    assert max(abs(g) for g in gaps) > 1e-3  # the two modes really pay differently
    with pytest.raises(ValueError, match="reward"):
        closed_loop_reports(thetas=("na_a",), reward_modes=("trapezoid",))


# ----------------------------------------------------------------------------- one seed: no "pooled" duplicate
def test_a_single_seed_is_not_pooled_again():
    """With one seed, "pooled" would repeat every comparison and double the Holm family: it is left out, and the
    per-speed comparisons hang on the seed itself."""
    cfg = dense(seeds=(0,), d_values=(15.0, 16.0, 17.0), speeds=(16.0, 18.0), h3_speeds=(18.0,), n_boot=50)
    result = analyse(_synthetic(cfg, lambda dt, seed, x0: 1.0 + 0.01 * x0[:, 0]), cfg)
    assert {c["seed"] for c in result["h1_h2"] + result["h3_levels"] + result["h3_trend"]} == {0}
    per_speed = [c for c in result["h1_h2"] if c["speed"] != "all"]
    assert len(per_speed) == 4 * 2 * 2  # settings × modes × speeds
    n_h3 = 2 * 2 * (4 + 3)  # wrong settings × modes × (levels at 4 ΔT + 3 adjacent pairs)
    assert result["family"]["tests"] == 2 * (4 * 2 + len(per_speed) + n_h3)
    assert list(result["verdicts"]["H1"]) == [f"{th}/{p}/{m}/0" for th, p in WRONG for m in ("integrated", "sampled")]


# ----------------------------------------------------------------------------- an unwritable --out, a killed study
def _refuse_writes_under(directory: Path, monkeypatch) -> None:
    """Make writes under ``directory`` fail with EACCES (root writes anywhere: refuse them at os.open)."""
    if os.geteuid() != 0:
        directory.chmod(0o555)
        return
    real_open = os.open

    def refusing_open(path, flags, *rest, **kw):
        if str(path).startswith(str(directory)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, *rest, **kw)

    monkeypatch.setattr(os, "open", refusing_open)


@pytest.mark.parametrize("command", ["study", "evaluate"])
def test_an_unwritable_out_is_one_error_line_before_any_work(command, tmp_path, capsys, monkeypatch):
    import training.evaluation.engine as engine
    from training.__main__ import main

    def no_work(*args, **kwargs):
        raise AssertionError("the engine started")

    monkeypatch.setattr(engine, "run", no_work)
    ro = tmp_path / "read_only"
    ro.mkdir()
    _refuse_writes_under(ro, monkeypatch)
    args = ["--quick", "--no-progress", "--out", str(ro / "out")]
    try:
        assert main([command, *args]) == 2
    finally:
        ro.chmod(0o755)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(ro) in err[0], err
    assert list(ro.iterdir()) == []


KILLED = {"seeds": (0,), "d_values": (15.0, 17.0, 19.0), "h3_dts": (0.25, 1.0), "n_boot": 50, "closed_loop_dts": ()}
"""A small two-worker study (8 rollout tasks) for the kill test: its workers take seconds to start."""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_study_killed_at_a_random_moment_leaves_no_worker_and_reruns(sig, tmp_path):
    """SIGKILL / SIGTERM of a two-worker study's parent at a seeded random moment while its workers run: the
    workers and the resource tracker end within seconds, and a rerun into the same directory succeeds."""
    out = tmp_path / "study"
    code = (
        "import sys; from training.evaluation.config import EvalConfig; from training.evaluation.study import study; "
        f"study(EvalConfig.preset('quick', **{KILLED!r}), sys.argv[1], progress=False)"
    )
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], env=env, stderr=subprocess.DEVNULL)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and len(kids) < 3:
            kids = children(proc.pid)  # the resource tracker and the two workers
            time.sleep(0.05)
        time.sleep(np.random.default_rng(int(sig)).uniform(0.2, 1.5))  # a seeded random moment of the run
        kids = sorted(set(kids) | set(children(proc.pid)))
        assert proc.poll() is None and len(kids) >= 2, "the kill should land while the workers run"
        os.kill(proc.pid, sig)
        proc.wait()
        deadline = time.monotonic() + 5
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = [k for k in kids if alive(k)]
    finally:
        for k in kids:  # processes this test started: never leave them running
            if alive(k):
                os.kill(k, signal.SIGKILL)
    assert survivors == [], f"processes outlived the killed study: {survivors}"
    if sig != signal.SIGKILL:
        return  # the directory a SIGTERM leaves is the one a SIGKILL leaves: rerun once
    result, _ = study(EvalConfig.preset("quick", **KILLED, workers=1), out, progress=False)
    meta = json.loads((out / "config.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == meta["files"]  # no lock, no temporary file
    assert meta["config"]["seeds"] == [0] and len(result["h1_h2"]) == 4 * 2 and len(result["h3_trend"]) == 2 * 2 * 2
