"""The report from synthetic model outputs: aggregation, targets, files."""

import json
import math

import imageio.v3 as iio
import numpy as np
import pytest
import scipy.stats as st

from contactjax.eval import report as R
from contactjax.eval import video as V
from contactjax.eval.results import Row, RunEvaluation, Variant

HS = [0.0, 0.5, 1.0, 1.5, 2.0]


def _run(kind, seed, scale, iou=0.8, f1=0.97, pos=0.5, free_scale=None):
    rng = np.random.default_rng(seed)
    h = np.asarray(HS)
    free = scale if free_scale is None else free_scale
    ph = {"latent_err": (scale * h * (1 + 0.05 * rng.standard_normal())).tolist(),
          "latent_err_rel": (0.1 * scale * h).tolist(),
          "latent_err_rel_contact": (0.1 * scale * h * (1 + 0.01 * seed)).tolist(),
          "latent_err_rel_free": (0.1 * free * h * (1 + 0.01 * seed)).tolist(),
          "iou_e": np.full(len(HS), iou + 0.01 * seed).tolist(),
          "object_pos_cm": np.full(len(HS), pos).tolist(),
          "epe_e": (h + 0.1).tolist()}
    sc = {"contact_f1_encoded": f1, "diverged_fraction": 0.0, "n_windows": 8}
    rows = [Row("in_distribution", Variant(kind), ph, sc),
            Row("in_distribution", Variant(kind, None, "dmdc"), ph, sc),
            Row("ood", Variant(kind), ph, sc)]
    return RunEvaluation(run=f"{kind}_{seed}", kind=kind, seed=seed, step=1, checkpoint="latest",
                         path=".", horizons_s=HS, rows=rows)


def _runs(res_scale=1.0, bb_scale=3.0):
    return ([_run("residual", s, res_scale) for s in range(3)] +
            [_run("blackbox", 10 + s, bb_scale) for s in range(3)])


def test_aggregate_matches_scipy_t_interval():
    runs = _runs()
    agg = R.aggregate(runs)
    row = agg.row("in_distribution", Variant("residual"))
    e = row.per_horizon["latent_err"]
    vals = [r.row("in_distribution", Variant("residual")).per_horizon["latent_err"][4]
            for r in runs[:3]]
    lo, hi = st.t.interval(0.95, 2, loc=np.mean(vals), scale=st.sem(vals))
    assert e["mean"][4] == pytest.approx(np.mean(vals))
    assert (e["lo"][4], e["hi"][4]) == (pytest.approx(lo), pytest.approx(hi))
    assert e["n"] == 3
    assert row.scalars["n_windows"]["mean"] == 8 and row.runs == ["residual_0", "residual_1",
                                                                 "residual_2"]
    # one row per (split, variant), the baseline apart from the model it was fitted under
    keys = [(r.split, r.variant.label) for r in agg.rows]
    assert keys == [("in_distribution", "residual"), ("in_distribution", "DMDc @ residual"),
                    ("ood", "residual"), ("in_distribution", "blackbox"),
                    ("in_distribution", "DMDc @ blackbox"), ("ood", "blackbox")]


def test_targets_pass_and_fail():
    statuses = [r["status"] for r in R.check_targets(R.aggregate(_runs()))]
    assert statuses == ["pass"] * 7
    bad = R.check_targets(R.aggregate(_runs(res_scale=1.0, bb_scale=1.1)))
    assert [r["status"] for r in bad][1:5] == ["fail"] * 4  # ratio ~0.9
    low = [_run("residual", s, 1.0, iou=0.5, f1=0.9, pos=2.0) for s in range(3)]
    rows = R.check_targets(R.aggregate(low + [_run("blackbox", 9, 3.0)]))
    assert [r["status"] for r in rows] == ["fail"] + ["n/a"] * 4 + ["fail", "fail"]
    assert "1 seed" in rows[1]["note"]
    # better than the black box in contact only: the contact row passes, the free-motion row not
    where = R.check_targets(R.aggregate([_run("residual", s, 1.0, free_scale=3.0)
                                         for s in range(3)] + _runs()[3:]))
    assert "in contact" in where[3]["target"] and "free motion" in where[4]["target"]
    assert (where[3]["status"], where[4]["status"]) == ("pass", "fail")


def test_single_seed_has_no_interval():
    agg = R.aggregate([_run("residual", 0, 1.0)])
    e = agg.row("in_distribution", Variant("residual")).per_horizon["latent_err"]
    assert math.isnan(e["lo"][2]) and math.isnan(e["hi"][2])
    assert "[" not in R._cell(e["mean"][2], e["lo"][2], e["hi"][2])


def test_write_report_files(tmp_path):
    t, hh, ww = 5, 8, 8
    rng = np.random.default_rng(0)
    gt = {"mask_m": rng.random((t, hh, ww)) > 0.5, "mask_e": rng.random((t, hh, ww)) > 0.5,
          "flow_m": rng.normal(size=(t, hh, ww, 2)), "flow_e": rng.normal(size=(t, hh, ww, 2))}
    frames = V.rollout_frames(rng.random((t, hh, ww, 3)), gt, gt, scale=2, times_s=HS)
    assert frames.shape == (t, 2 * hh * 2, 5 * ww * 2, 3) and frames.dtype == np.uint8
    runs = _runs()
    runs[0].video = {"rgb": rng.random((t, hh, ww, 3)), "gt": gt, "pred": gt}
    paths = R.write_report(tmp_path, runs, meta={"preset": "synthetic"},
                           plot_metrics=("latent_err", "iou_e"), sections=["## Training\n\nx"])
    text = paths["report"].read_text()
    assert "## Targets" in text and "videos/rollout_residual.gif" in text
    assert "Out of distribution" in text and text.index("## Training") < text.index("## Targets")
    assert iio.imread(paths["videos"][0], index=None).shape[0] == t
    data = json.loads(paths["json"].read_text())
    assert len(data["runs"]) == 6 and data["targets"][0]["status"] == "pass"
    assert data["runs"][0]["rows"][1]["label"] == "DMDc @ residual"
    assert all(p.exists() and p.stat().st_size > 1000 for p in paths["plots"])


def test_flow_colours():
    # +u is red, +v (down in the image) is hue 1/4: yellow-green; zero flow is black
    rgb = V.flow_to_rgb(np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), 1.0)
    np.testing.assert_array_equal(rgb[0], [255, 0, 0])
    np.testing.assert_array_equal(rgb[1], [128, 255, 0])
    np.testing.assert_array_equal(rgb[2], [0, 0, 0])


def test_errors():
    with pytest.raises(ValueError, match="at least one"):
        R.aggregate([])
    r = _run("residual", 0, 1.0)
    other = _run("blackbox", 1, 1.0)
    other.horizons_s = [0.0, 1.0]
    with pytest.raises(ValueError, match="other horizons"):
        R.aggregate([r, other])


def test_run_evaluation_round_trips_through_json():
    r = _run("residual", 0, 1.0)
    back = RunEvaluation.from_json(json.loads(json.dumps(r.to_json())))
    assert back == r
