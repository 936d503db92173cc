"""`contactjax control` end to end on a tiny untrained model and the do-nothing baseline:
results, report, GIFs, resume, and one-line errors. (Random weights: plumbing only.)"""

import json

import jax
import pytest

import contactjax as cj
from contactjax import cli
from contactjax.config import ModelConfig


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, cfg):
    mc = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                     mlp_depth=1, classifier_width=8)
    c = cfg.replace(model=mc)
    d = tmp_path_factory.mktemp("runs") / "tiny"
    cj.save(cj.init_model(jax.random.key(0), c), d, c)
    return d


def _argv(run_dir, out, **over):
    opts = {"--task": "push", "--planner": "cem", "--episodes": "2", "--batch": "2",
            "--gifs": "1", "--horizon": "2", "--action-repeat": "2", "--samples": "8",
            "--elites": "2", "--iterations": "1", "--time-limit": "6", "--goal-frames": "24",
            **over}
    argv = ["control", "--run", str(run_dir), "--model", "none", "--out", str(out),
            "--no-progress"]
    for k, v in opts.items():
        argv += [k, v]
    return argv


@pytest.fixture(scope="module")
def controlled(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("control")
    assert cli.main(_argv(run_dir, out)) == 0
    return out


def test_control_writes_results_report_and_gifs(controlled):
    out = controlled
    res = {(r["model"], r["planner"]): r
           for r in json.loads((out / "results.json").read_text())["results"]}
    assert set(res) == {("tiny", "cem"), ("none", "-")}
    for r in res.values():
        assert r["episodes"] == 2 and r["task"] == "push" and r["complete"]
        lo, hi = r["success_rate_ci95"]
        assert 0.0 <= lo <= r["success_rate"] <= hi <= 1.0
        assert r["time_limit_s"] == pytest.approx(6 * 0.025)
    assert res[("tiny", "cem")]["plan_ms_per_step"]["n"] >= 1
    assert res[("tiny", "cem")]["pred_err"]["n"] == 2
    assert res[("none", "-")]["pred_err"]["n"] == 0
    text = (out / "report.md").read_text()
    assert "| tiny | cem | push | 2 |" in text and "success_vs_time.png" in text
    for name in ("tiny__cem__push", "none__none__push"):
        assert (out / "gifs" / name / "ep_00000.gif").stat().st_size > 0
        assert not (out / "gifs" / name / "ep_00001.gif").exists()
        assert sorted(p.name for p in (out / "episodes" / name).glob("ep_*.json")) == [
            "ep_00000.json", "ep_00001.json"]


def test_control_resumes_and_refuses_other_settings(controlled, run_dir, capsys):
    out = controlled
    files = {p: p.read_bytes() for p in (out / "episodes").rglob("*.json")}
    assert cli.main(_argv(run_dir, out)) == 0  # everything done: nothing runs again
    assert {p: p.read_bytes() for p in (out / "episodes").rglob("*.json")} == files
    capsys.readouterr()
    rc = cli.main(_argv(run_dir, out, **{"--samples": "16"}))
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE and "\n" not in err
    assert "holds episodes of other settings" in err


@pytest.mark.parametrize("argv, match", [
    (["control", "--out", "x"], "give --run RUN"),
    (["control", "--model", "none", "--task", "stack"], "unknown task(s) ['stack']"),
    (["control", "--model", "none", "--planner", "lqr"], "unknown planner(s) ['lqr']"),
    (["control", "--model", "god"], "invalid choice: 'god'"),
    (["control", "--run", "/nonexistent/run"], "neither a run directory nor a shipped model"),
    (["control", "--model", "none", "--episodes", "0"], "expected a positive integer"),
    (["control", "--model", "oracle", "--planner", "grad"], "sampling planners only"),
    (["control", "--model", "none", "--coverage", "0.9"], "expected 0 unless name='push_pose'"),
    (["control", "--run", "x", "--set", "sim.yaw_torque=0.5"], "--set changes the environment"),
])
def test_bad_control_arguments_give_one_line_errors(capsys, argv, match):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE
    assert err.startswith("contactjax: error:") and "\n" not in err, err
    assert match in err
