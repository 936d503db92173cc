"""experiments/representation.py's tables: the per-seed numbers from evaluated runs, the
worst-horizon ratio, the compact JSON, the comparison marks, and its argument errors (the
training itself is the trainer's, tested in tests/train)."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from contactjax.eval.report import write_report
from contactjax.eval.results import Row, RunEvaluation, Variant

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location(
        "representation", ROOT / "experiments/representation.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["representation"] = mod
    spec.loader.exec_module(mod)
    return mod


rep = _load()
HS = [0.0, 0.1, 0.2]


def _run(seed, scale=1.0):
    ph = {"iou_e": [0.8 * scale, 0.5, 0.4], "iou_m": [0.3, 0.2, 0.1 * scale],
          "object_pos_cm": [3.0 + seed, 4.0, 5.0], "object_yaw_deg": [40.0, 41.0, 42.0],
          "pusher_pos_cm": [1.0, 1.0, 1.0], "latent_err": [0.0, 1.0, 3.0],
          "latent_err_rel": [0.0, 0.1, 0.3], "epe_e": [1.0, 1.0, 1.0]}
    rows = [Row("in_distribution", Variant("residual"), ph,
                {"contact_f1_encoded": 0.7 + 0.01 * seed, "latent_scale": 10.0, "other": 1.0}),
            Row("in_distribution", Variant("residual", "hard"), ph),
            Row("in_distribution", Variant("residual", None, "hold"), {"latent_err": [0, 2, 2]}),
            Row("in_distribution", Variant("residual", None, "dmdc"), {"latent_err": [0, 1, 6]}),
            Row("in_distribution", Variant("residual", None, "edmdc"),
                {"latent_err": [0, 0.5, 3]}),
            Row("ood", Variant("residual"), ph)]
    return RunEvaluation(f"run_{seed:03d}", "residual", seed, 10, "latest", "runs/x", HS, rows)


def test_worst_ratio():
    assert rep.worst_ratio([0, 1, 2, 3], [0, 2, 2, 2]) == pytest.approx(1.5)
    assert rep.worst_ratio([0, 1, math.nan, 1], [0, 2, 1, 0]) == pytest.approx(0.5)
    assert math.isnan(rep.worst_ratio([0, math.nan], [0, 1]))


def test_seed_metrics():
    m = rep.seed_metrics(_run(1))
    assert m["iou_e_t0"] == pytest.approx(0.8) and m["iou_e_end"] == pytest.approx(0.4)
    assert m["iou_m_t0"] == pytest.approx(0.3) and m["iou_m_end"] == pytest.approx(0.1)
    assert m["object_pos_cm_t0"] == 4.0 and m["object_yaw_deg_t0"] == 40.0
    assert m["contact_f1_encoded"] == pytest.approx(0.71)
    assert m["latent_err_rel_t1"] == pytest.approx(0.1)
    assert m["latent_err_rel_end"] == pytest.approx(0.3)
    # learned [_, 1, 3] over hold [_, 2, 2], DMDc [_, 1, 6], eDMDc [_, 0.5, 3]
    assert m["vs_hold"] == pytest.approx(1.5) and m["vs_dmdc"] == pytest.approx(1.0)
    assert m["vs_edmdc"] == pytest.approx(2.0)


def test_summarise_against_scipy():
    s = rep.summarise([rep.seed_metrics(_run(k)) for k in range(3)])["object_pos_cm_t0"]
    v = np.array([3.0, 4.0, 5.0])
    half = stats.t.ppf(0.975, 2) * v.std(ddof=1) / math.sqrt(3)
    assert s["mean"] == pytest.approx(4.0) and (s["min"], s["max"]) == (3.0, 5.0)
    assert s["lo"] == pytest.approx(4.0 - half) and s["hi"] == pytest.approx(4.0 + half)
    assert s["values"] == [3.0, 4.0, 5.0]


def test_compact_results_keeps_the_table_rows_and_metrics(tmp_path):
    write_report(tmp_path, [_run(0), _run(1)], meta={"x": 1}, plot_metrics=())
    full = json.loads((tmp_path / "results.json").read_text())
    c = rep.compact_results(full)
    kept = {(r["split"], r["gate"], r["baseline"]) for r in c["aggregate"]["rows"]}
    assert kept == {("in_distribution", "soft", None), ("in_distribution", None, "hold"),
                    ("in_distribution", None, "dmdc"), ("in_distribution", None, "edmdc")}
    learned = next(r for r in c["aggregate"]["rows"] if r["baseline"] is None)
    assert set(learned["per_horizon"]) == set(rep.KEEP_PER_HORIZON) - {"contact_f1"}
    assert set(learned["scalars"]) == {"contact_f1_encoded", "latent_scale"}
    assert len(c["runs"]) == 2 and all(len(r["rows"]) == 4 for r in c["runs"])
    assert c["meta"] == {"x": 1} and c["aggregate"]["horizons_s"] == HS


def test_versus_marks_and_markdown():
    a = rep.summarise([rep.seed_metrics(_run(0, 1.2)), rep.seed_metrics(_run(1, 1.2))])
    b = rep.summarise([rep.seed_metrics(_run(0)), rep.seed_metrics(_run(1))])
    assert rep._versus(a["iou_e_t0"], b["iou_e_t0"], "iou_e_t0") == "+"  # higher IoU, apart
    assert rep._versus(b["iou_e_t0"], a["iou_e_t0"], "iou_e_t0") == "-"
    assert rep._versus(a["object_pos_cm_t0"], b["object_pos_cm_t0"], "object_pos_cm_t0") == "~"
    one = rep.summarise([rep.seed_metrics(_run(0))])
    assert rep._versus(one["iou_e_t0"], b["iou_e_t0"], "iou_e_t0") == "? (1 seed)"
    rec = {"device": "cpu", "jax": "0", "size": "cpu", "steps": 10, "seeds": 2,
           "horizon_s": 0.2, "config": {"data": {"n_traj": 4}},
           "variants": {n: {"summary": s, "train_s": 1.0, "eval_s": 2.0,
                            "params_autoencoder": 5} for n, s in (("conv", b), ("keypoints", a))}}
    text = rep.markdown(rec)
    assert "| conv | 0.8 (0.8, 0.8) |" in text
    assert "| keypoints | + | ~ |" in text


@pytest.mark.parametrize("argv, message", [
    (["--variants", "conv,vit"], "--variants: unknown ['vit']"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--set", "model.encoder=vit"], "ModelConfig.encoder='vit' is invalid"),
])
def test_argument_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        rep.main(["--out", str(tmp_path)] + argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
