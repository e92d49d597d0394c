"""The empathy map: its cells are the paired comparisons of the engine's own episodes, its files are written."""

import json

import numpy as np
import pytest
from analytic_values import AnalyticCostateSet

from agents.rollout import Scenario, run_scenarios
from training.evaluation.empathy_map import MapConfig, empathy_map, map_table, write_map

CONFIG = MapConfig(types=(1.0, 5.0), d_values=(16.0, 18.0), n_boot=200)


@pytest.fixture(scope="module")
def result():
    return empathy_map(CONFIG, AnalyticCostateSet(CONFIG.hypotheses.theta_pairs), progress=False)


def test_a_cell_is_the_papers_setting_compared_by_hand(result):
    """On the types {1, 5} the map's set is the paper's, and cell (θ* = a, θ̄ = na) is the paper's setting
    (θ* a_a, prior na): its mean difference is that of the paper's scenarios, run and differenced here."""
    cs = AnalyticCostateSet()
    x0 = CONFIG.x0()
    runs = {
        emp: run_scenarios([Scenario(x, "na", ("a", "a"), empathy=(emp, emp)) for x in x0], costate_set=cs)
        for emp in ("e", "ne")
    }
    diff = runs["e"].social_value_integrated - runs["ne"].social_value_integrated
    cell = next(c for c in result["cells"] if (c["true"], c["believed"]) == (1.0, 5.0))
    assert cell["integrated"]["mean_difference"] == pytest.approx(diff.mean(), rel=1e-12, abs=1e-9)
    assert cell["integrated"]["wins"] == int((diff > 1e-6).sum())
    assert cell["collisions"]["e_e"] == int(runs["e"].collision.sum())
    assert cell["integrated"]["ci_low"] <= cell["integrated"]["mean_difference"] <= cell["integrated"]["ci_high"]
    assert result["episodes"] == 4 * 2 * len(x0)
    assert [(c["true"], c["believed"]) for c in result["cells"]] == [(1, 1), (1, 5), (5, 1), (5, 5)]
    assert result["paper_cases"] == [{"true": 1.0, "believed": 5.0}, {"true": 5.0, "believed": 1.0}]


def test_the_map_is_written_and_a_foreign_directory_refused(result, tmp_path):
    out = tmp_path / "map"
    files = write_map(out, result)
    assert files == ["config.json", "empathy_map.png", "map.json", "map.md"]
    assert (out / "empathy_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = json.loads((out / "map.json").read_text())
    assert stored["cells"][1]["integrated"]["mean_difference"] == result["cells"][1]["integrated"]["mean_difference"]
    assert "| 1 | 5 (paper) |" in map_table(result)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="non-empty directory"):
        write_map(foreign, result)
    assert (foreign / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"types": (1.0, 1.0)}, "distinct"),
        ({"types": (0.0,)}, "θ must be in"),
        ({"speed": -1.0}, "speed"),
        ({"d_values": ()}, "d_values"),
    ],
)
def test_bad_map_configs_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MapConfig(**kwargs)


def test_the_trend_is_spearman_of_the_cells(result):
    from scipy import stats

    err = np.abs([c["error"] for c in result["cells"]])
    mean = [c["integrated"]["mean_difference"] for c in result["cells"]]
    rho = stats.spearmanr(err, mean)[0] if np.ptp(mean) > 0 else float("nan")
    got = result["trend"]["integrated"]["absolute"]["rho"]
    assert (np.isnan(rho) and np.isnan(got)) or got == pytest.approx(rho)
