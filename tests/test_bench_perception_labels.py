"""benchmarks/bench_perception_labels.py (what `python -m contactjax.perception.validate` was):
its command line, one row per noise preset against the goals, and the JSON it writes. The
validation itself is stubbed; tests/perception checks what it measures."""

import json

import pytest

from benchmarks import bench_perception_labels as B
from contactjax.perception import validate as V


def _metrics(iou: float) -> dict:
    stats = {"mean": 0.5, "median": 0.4, "p95": 1.5}
    return {"mask_iou": {"pooled": iou, "frame_mean": iou}, "manip_iou": {"pooled": 0.99},
            "flow_epe_px": 0.05, "flow_epe_common_px": 0.04, "pose_mm": stats,
            "pose_deg": stats, "icp_iters_mean": 3.0, "flow_epe_fd_truth_px": 0.02,
            "contact_agree": {"contact_model": 0.97, "contact": 0.99}}


def test_one_row_per_noise_preset_and_the_json(tmp_path, monkeypatch):
    calls = []

    def fake(config, pcfg, noise, n_traj, seed):
        calls.append((n_traj, seed, noise))
        return _metrics(0.99 if not calls[1:] else 0.5)

    monkeypatch.setattr(V, "validate", fake)
    out = tmp_path / "v.json"
    res = B.main(["--size", "small", "--noise", "none,kinect", "--seed", "3", "--out", str(out)])
    assert [c[:2] for c in calls] == [(V.SIZES["small"]["n_traj"], 3)] * 2
    assert [r["noise"] for r in res["rows"]] == ["none", "kinect"]
    assert [r["goals_met"] for r in res["rows"]] == [True, False]  # IoU 0.5 misses kinect's 0.9
    saved = json.loads(out.read_text())
    assert saved["benchmark"] == "perception_labels" and saved["size"] == "small"
    assert saved["goals"] == V.GOALS and saved["results"]["kinect"]["mask_iou"]["pooled"] == 0.5


def test_unknown_noise_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        B.main(["--noise", "none,fog"])
    assert e.value.code == 2 and "--noise 'none,fog'" in capsys.readouterr().err
