"""Evaluation arithmetic and reports (the runs themselves are exercised end to end elsewhere)."""

import json

import pytest

from ofa.evaluate import markdown, summarize, wilson_interval, write_report


@pytest.mark.parametrize("k, n, low, high", [
    (0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (5, 10, 0.2366, 0.7634), (18, 20, 0.6990, 0.9721), (1, 20, 0.0089, 0.2361),
])
def test_wilson_interval_for_known_counts(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-4) and hi == pytest.approx(high, abs=5e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def records():
    base = {"supervisor_success": True, "error": None, "lift_height": 0.08, "held_for_s": 3.0, "wall_s": 20.0,
            "stages": {"LOCATE": 100.0, "MANIPULATE": 9000.0}}
    return [dict(base, seed=0, success=True, failed_stage=None),
            dict(base, seed=1, success=False, failed_stage="MANIPULATE", supervisor_success=False, error="x"),
            dict(base, seed=2, success=True, failed_stage=None),
            dict(base, seed=3, success=False, failed_stage="VERIFY", supervisor_success=True)]


def test_summary_and_report_are_well_formed(tmp_path):
    report = summarize(records(), policy="ckpt", task="grasp_cup", split="in", seed=0, twin_revision=2, seconds=80.0)
    assert report["successes"] == 2 and report["success_rate"] == 0.5
    assert report["failures_by_stage"] == {"MANIPULATE": 1, "VERIFY": 1}
    assert report["verify_agreement"] == 0.75 and report["stage_ms_median"]["LOCATE"] == 100.0
    text = markdown(report)
    assert "success 2/4 = 50 %" in text and "| MANIPULATE | 1 |" in text and "twin revision 2" in text
    write_report(report, tmp_path / "r")
    assert json.loads((tmp_path / "r.json").read_text())["episodes"] == 4 and (tmp_path / "r.md").exists()
