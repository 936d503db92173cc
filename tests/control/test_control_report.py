"""Control summaries: the Wilson interval against scipy, the summary's numbers against hand
computation, the report's files."""

import json

import numpy as np
import pytest

from contactjax.control import report

scipy_stats = pytest.importorskip("scipy.stats")


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (95, 100), (50, 100), (1, 1)])
def test_wilson_interval_matches_scipy(k, n):
    ci = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(report.wilson_interval(k, n), (ci.low, ci.high), atol=1e-12)


def test_wilson_interval_rejects_bad_counts():
    with pytest.raises(ValueError, match="successes=5, n=4"):
        report.wilson_interval(5, 4)
    with pytest.raises(ValueError, match="n=0"):
        report.wilson_interval(0, 0)


def _record(i, ok, t=None, pos=0.03, yaw=20.0, pred=None):
    return {"index": i, "success": ok, "time_to_success_s": t, "frames": 10, "status": 0,
            "final_pos_err_m": pos, "final_yaw_err_deg": yaw, "final_pusher_pos_err_m": 0.1,
            "final_pusher_yaw_err_deg": 5.0, "final_finger_err_deg": 1.0, "goal_dist_m": 0.05,
            "pred_err": pred}


def test_summary_numbers(tmp_path):
    recs = [_record(0, True, 0.5, 0.01, 3.0, 0.2), _record(1, False, None, 0.05, 40.0, 0.4),
            _record(2, True, 1.0, 0.015, 8.0, 0.3)]
    timings = [{"batch": 2, "plan_ms": [10.0, 20.0, 30.0], "compile_s": 4.0},
               {"batch": 1, "plan_ms": [40.0], "compile_s": 3.0}]
    setup = {"model": "m", "model_kind": "residual", "planner": "cem", "task": "push",
             "time_limit_s": 3.0, "frames_per_replan": 3}
    s = report.summarize(recs, timings, setup)
    assert (s["successes"], s["episodes"]) == (2, 3)
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["final_pos_err_cm"]["median"] == pytest.approx(1.5)
    assert s["time_to_success_s"] == {"mean": 0.75, "median": 0.75, "n": 2}
    assert s["plan_ms_per_step"]["median"] == pytest.approx(25.0)
    assert s["plan_hz"] == pytest.approx(40.0)
    assert s["pred_err"]["mean"] == pytest.approx(0.3)
    np.testing.assert_allclose(report.success_curve(s, np.array([0.0, 0.5, 0.9, 2.0])),
                               [0, 1 / 3, 1 / 3, 2 / 3])
    path = report.write_report(tmp_path, [s])
    text = path.read_text()
    assert "| m | cem | push | 3 | 0.67 [" in text and "success_vs_time.png" in text
    assert (tmp_path / "success_vs_time.png").stat().st_size > 0
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["successes"] == 2
    with pytest.raises(ValueError, match="no episode records"):
        report.summarize([], timings, setup)


def test_outline_and_episode_frames():
    m = np.zeros((6, 6), bool)
    m[1:5, 1:5] = True
    edge = report.outline(m)
    assert edge.sum() == 12 and not edge[2:4, 2:4].any()
    steps = [{"rgb": np.full((1, 6, 6, 3), 60 * k, np.uint8), "mask_m": m[None],
              "mask_e": m[None], "pred": np.zeros((1, 2, 6, 6))} for k in range(3)]
    frames = report.episode_frames(steps, 0, m, m, "push")
    assert frames.shape == (3, 6, 18, 3)
    assert (frames[0, 1, 1] == report.GOAL_RGB).all()  # the goal's outline on the camera view
