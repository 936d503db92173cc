"""experiments/record.py: the targets measured from evaluation files of every layout, against
numbers computed here (numpy, scipy's t distribution), the `met` rule, merging, and errors."""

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
RUN3 = ROOT / "experiments/results/2026-12-13-h100-1000steps-eval2/results.json.gz"
MAIN_JOB = ROOT / "benchmarks/results/2026-12-13-h100-s12/main_eval_summary.json"
HS = [0.0, 0.5, 1.0, 1.5, 2.0]


def _load():
    spec = importlib.util.spec_from_file_location("record", ROOT / "experiments/record.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["record"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


record = _load()


def _t95(values):
    v = np.asarray(values, np.float64)
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return v.mean(), v.mean() - half, v.mean() + half


# Three residual seeds (learned + hold, DMDc, eDMDc) and three black-box seeds.
IOU_E0 = [0.97, 0.975, 0.98]        # every seed >= 0.95, and so is the interval: met
IOU_M0 = [0.5, 0.6, 0.7]            # misses 0.9: not met
F1_ENC = [0.97, 0.91, 0.99]         # the mean meets 0.95, the interval does not: null
REL_2S_RES, REL_2S_BB = [0.30, 0.31, 0.32], [0.50, 0.52, 0.54]  # ratio 0.596, apart: met
LEARNED = [[0, 1.0, 1.0, 1.0, 1.0], [0, 1.0, 1.0, 1.0, 1.0], [0, 1.0, 1.0, 1.0, 1.0]]
BASE = {"hold": [0, 2.0, 2.0, 2.0, 2.0], "dmdc": [0, 1.25, 2.0, 2.0, 2.0],
        "edmdc": [0, 4.0, 4.0, 2.5, 2.0]}  # worst ratio 1 / 1.25 = 0.8 (DMDc at 0.5 s)


def _runs():
    runs = []
    for s in range(3):
        ph = {"iou_e": [IOU_E0[s], 0.8, 0.7, 0.6, 0.5], "iou_m": [IOU_M0[s]] + [0.3] * 4,
              "latent_err": LEARNED[s], "latent_err_rel": [0, 0.2, 0.25, 0.3, REL_2S_RES[s]],
              "object_pos_cm": [0.5 + 0.1 * s] * 5}
        rows = [Row("in_distribution", Variant("residual"), ph,
                    {"contact_f1_encoded": F1_ENC[s]})]
        rows += [Row("in_distribution", Variant("residual", None, b), {"latent_err": v})
                 for b, v in BASE.items()]
        runs.append(RunEvaluation(f"residual/run_{s:03d}", "residual", s, 100, "latest",
                                  "runs/r", HS, rows))
    for s in range(3):
        ph = {"latent_err_rel": [0, 0.3, 0.35, 0.4, REL_2S_BB[s]]}
        runs.append(RunEvaluation(f"blackbox/run_{s:03d}", "blackbox", s, 100, "latest",
                                  "runs/b", HS, [Row("in_distribution", Variant("blackbox"),
                                                     ph)]))
    return runs


@pytest.fixture(scope="module")
def today(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    write_report(out, _runs(), meta={"command": "python make.py", "date": "2026-12-18"},
                 plot_metrics=())
    return out / "results.json"


def _targets(path):
    return {t["id"]: t for t in json.loads(path.read_text())["targets"]}


def test_targets_from_todays_schema(today, tmp_path):
    rec = tmp_path / "RESULTS.json"
    assert record.main([str(today), "--scale", "gpu", "--record", str(rec)]) == 0
    t = _targets(rec)
    m, lo, hi = _t95(IOU_E0)
    e = t["object_iou_t0"]
    assert e["measured"] == pytest.approx(m) and e["interval"] == pytest.approx([lo, hi])
    assert e["met"] is True and e["n_seeds"] == 3 and e["scale"] == "gpu"
    assert e["command"] == "python make.py" and e["date"] == "2026-12-18"
    assert e["goal"] == {"op": ">=", "value": 0.95, "unit": ""}
    assert t["object_iou_1s"]["measured"] == pytest.approx(0.7)
    assert t["object_iou_1s"]["met"] is False  # 0.7 < 0.85
    assert t["pusher_iou_t0"]["met"] is False
    assert t["pusher_iou_t0"]["why"] == "the mean misses the goal"
    f1 = t["contact_f1_encoded"]
    assert f1["measured"] == pytest.approx(np.mean(F1_ENC)) and f1["met"] is None
    assert "interval reaches past" in f1["why"]
    assert t["probe_object_pos_t0"]["measured"] == pytest.approx(0.6)
    assert t["probe_object_pos_t0"]["met"] is True  # 0.5, 0.6, 0.7 cm: interval <= 1 cm
    vs = t["learned_vs_baselines"]
    assert vs["measured"] == pytest.approx(0.8) and vs["interval"] == pytest.approx([0.8, 0.8])
    assert vs["met"] is True and "DMDc at 0.5 s" in vs["records"][0]["note"]
    rb = t["residual_vs_blackbox_2s"]
    assert rb["measured"] == pytest.approx(np.mean(REL_2S_RES) / np.mean(REL_2S_BB))
    assert rb["met"] is True and rb["interval"] is None
    for missing in ("contact_f1_1s", "probe_object_yaw_t0", "push_success"):  # not in the rows
        assert t[missing]["measured"] is None and t[missing]["met"] is None
        assert t[missing]["why"] == "not measured" and t[missing]["records"] == []
    assert t["object_iou_2s"]["measured"] == pytest.approx(0.5)


def test_the_2026_12_13_schema_run_3(tmp_path):
    import gzip

    raw = json.load(gzip.open(RUN3))
    rec = tmp_path / "R.json"
    record.main([str(RUN3), "--scale", "gpu", "--command", "x", "--date", "2026-12-13",
                 "--record", str(rec)])
    t = _targets(rec)
    res = raw["aggregate"]["splits"]["in_distribution"]["residual"]
    assert t["contact_f1_encoded"]["measured"] == pytest.approx(
        np.mean(res["scalars"]["contact_f1_encoded"]["values"]))
    bb = raw["aggregate"]["splits"]["in_distribution"]["blackbox"]
    i2 = raw["aggregate"]["horizons_s"].index(2.0)
    ratio = (res["per_horizon"]["latent_err_rel"]["mean"][i2]
             / bb["per_horizon"]["latent_err_rel"]["mean"][i2])
    assert t["residual_vs_blackbox_2s"]["measured"] == pytest.approx(ratio)
    assert t["residual_vs_blackbox_2s"]["met"] is False
    assert t["probe_object_yaw_t0"]["measured"] == pytest.approx(
        res["per_horizon"]["object_yaw_deg"]["mean"][0])
    vs = t["learned_vs_baselines"]["records"][0]
    assert "not evaluated: hold" in vs["note"] and vs["met"] is False


def test_a_2026_12_13_main_job_summary(tmp_path):
    raw = json.loads(MAIN_JOB.read_text())
    rec = tmp_path / "R.json"
    record.main([str(MAIN_JOB), "--scale", "gpu", "--command", "contactjax run --preset paper",
                 "--record", str(rec)])
    t = _targets(rec)
    ev = raw["models"]["residual"]["evaluation"]
    assert t["object_iou_t0"]["measured"] == pytest.approx(ev["iou_e"][0])
    assert t["pusher_iou_1s"]["measured"] == pytest.approx(ev["iou_m"][ev["horizon_s"].index(
        min(ev["horizon_s"], key=lambda h: abs(h - 1.0)))])
    assert t["object_iou_t0"]["n_seeds"] == 1 and t["object_iou_t0"]["interval"] is None
    assert t["object_iou_t0"]["date"] == raw["date"][:10]
    measured = {k for k, v in t.items() if v["measured"] is not None}
    assert measured == {"object_iou_t0", "object_iou_1s", "pusher_iou_t0", "pusher_iou_1s"}


def test_records_merge_replace_and_rank(today, tmp_path):
    rec = tmp_path / "R.json"
    record.main([str(today), "--scale", "cpu", "--label", "cpu-run", "--record", str(rec)])
    record.main([str(MAIN_JOB), "--scale", "gpu", "--command", "c", "--record", str(rec)])
    e = _targets(rec)["object_iou_t0"]
    # the GPU record (1 seed) is of record over the CPU one (3 seeds); both are kept
    assert e["scale"] == "gpu" and e["n_seeds"] == 1
    assert [r["source"] for r in e["records"]] == ["2026-12-13-h100-s12/main_eval_summary",
                                                   "cpu-run"]
    # recording the same label again replaces its records, the others stay
    record.main([str(today), "--scale", "cpu", "--label", "cpu-run", "--date", "2027-01-01",
                 "--record", str(rec)])
    e = _targets(rec)["object_iou_t0"]
    assert len(e["records"]) == 2 and e["records"][1]["date"] == "2027-01-01"
    assert json.loads(rec.read_text())["about"].startswith("A SOURCE is")


@pytest.mark.parametrize("args, why", [
    ((">=", 0.9, math.nan, math.nan, math.nan, 0), "not measured"),
    ((">=", 0.9, 0.8, 0.7, 0.9, 3), "the mean misses the goal"),
    (("<=", 1.0, 0.5, math.nan, math.nan, 1), "the mean meets the goal, but on 1 seed"),
    (("<=", 1.0, 0.5, 0.2, 1.1, 3), "the 95% interval reaches past it"),
    (("<", 1.0, 0.5, 0.2, 0.8, 3), "the 95% interval of 3 seeds meets the goal"),
])
def test_judge(args, why):
    met, text = record.judge(*args)
    assert why in text
    assert met is {"not measured": None, "the mean misses the goal": False,
                   "the 95% interval of 3 seeds meets the goal": True}.get(why, None)


def test_errors(tmp_path, today, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"hello": 1}))
    cases = [
        ([str(bad), "--scale", "gpu", "--command", "c", "--date", "2026-12-18"],
         "neither an evaluation's results.json"),
        ([str(MAIN_JOB), "--scale", "gpu"], "give --command and --date"),
        ([str(today), str(today), "--scale", "gpu", "--label", "x"], "--label names one source"),
        ([str(tmp_path / "missing.json"), "--scale", "gpu"], "no such file"),
        ([str(today), "--scale", "tpu"], "invalid choice: 'tpu'"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            record.main(argv + ["--record", str(tmp_path / "R.json")])
        assert e.value.code == 2
        assert message in capsys.readouterr().err
    with pytest.raises(ValueError, match="neither an evaluation's results.json"):
        record.read_source(bad)


def test_the_cpu_preset_targets_beside_the_representation_ones(today, tmp_path):
    rec = tmp_path / "RESULTS.json"
    assert record.main([str(today), "--scale", "gpu", "--record", str(rec)]) == 0
    assert record.main([str(today), "--scale", "cpu", "--targets", "cpu_preset",
                        "--record", str(rec)]) == 0
    t = _targets(rec)
    assert t["object_iou_t0"]["scale"] == "gpu"  # the other group's entries stay
    assert t["cpu_object_iou_t0"]["met"] is True  # 0.97-0.98 >= 0.9
    assert t["cpu_object_iou_1s"]["met"] is False  # 0.7 < 0.75
    # hold and DMDc at every horizon: the worst is DMDc at 0.5 s, 1 / 1.25
    hd = t["cpu_learned_vs_hold_dmdc"]
    assert hd["measured"] == pytest.approx(0.8) and "DMDc at 0.5 s" in hd["records"][0]["note"]
    # eDMDc from 0.2 s on (here every horizon after t_0): 1 / 2 at 2 s is the worst
    ed = t["cpu_learned_vs_edmdc_0.2s"]
    assert ed["measured"] == pytest.approx(0.5) and "eDMDc at 2 s" in ed["records"][0]["note"]
    rb = t["cpu_residual_vs_blackbox_1s"]  # at 1 s: 0.25 vs 0.35 in every seed, goal 0.8
    assert rb["measured"] == pytest.approx(0.25 / 0.35) and rb["met"] is True
    assert rb["why"] == "the ratio meets 0.8 and the 95% intervals do not overlap"
    assert record.main([str(today), "--scale", "cpu", "--targets", "cpu_preset",
                        "--record", str(rec)]) == 0  # again: replaced, not duplicated
    assert len(_targets(rec)["cpu_object_iou_t0"]["records"]) == 1
