"""`contactjax control` end to end on a tiny untrained model and the do-nothing baseline:
results, report, GIFs, resume, and one-line errors. (Random weights: plumbing only.)"""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import pytest

import contactjax as cj
from contactjax import cli
from contactjax.config import PRESETS, ModelConfig, PlannerConfig, TaskConfig
from contactjax.control import commands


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


def test_control_killed_mid_episode_resumes_at_that_episode(run_dir, tmp_path):
    """kill -9 while an episode runs: the rerun runs the missing episodes only, and every
    episode is written and counted once."""
    out = tmp_path / "control"
    argv = _argv(run_dir, out, **{"--episodes": "3", "--batch": "1", "--time-limit": "30",
                                  "--gifs": "0"})
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(Path.home() / ".cache" / "contactjax"
                                                         / "jax-tests"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    env.pop("CONTACTJAX_JAX_CACHE", None)
    proc = subprocess.Popen([sys.executable, "-m", "contactjax", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = out / "episodes" / "tiny__cem__push" / "ep_00000.json"
    deadline = time.monotonic() + 300
    while not first.is_file() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    d = first.parent
    before = {p.name: p.read_bytes() for p in d.glob("ep_*.json")}
    assert "ep_00000.json" in before and len(before) < 3  # killed with episodes to go
    assert cli.main(argv) == 0
    after = {p.name: p.read_bytes() for p in d.glob("ep_*.json")}
    assert sorted(after) == ["ep_00000.json", "ep_00001.json", "ep_00002.json"]
    assert all(after[k] == v for k, v in before.items())  # finished episodes are kept
    ran = [i for b in json.loads((d / "batches.json").read_text()) for i in b["episodes"]]
    assert sorted(ran) == [0, 1, 2]  # each episode ran to completion exactly once
    res = {r["model"]: r for r in json.loads((out / "results.json").read_text())["results"]}
    assert res["tiny"]["episodes"] == 3 and res["tiny"]["complete"]


def test_runs_of_other_frames_are_one_line(run_dir, tmp_path, cfg, capsys):
    c = cfg.replace(render=dataclasses.replace(cfg.render, width=24, height=24),
                    model=ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4),
                                      mlp_width=16, mlp_depth=1, classifier_width=8))
    other = tmp_path / "wide"
    cj.save(cj.init_model(jax.random.key(0), c), other, c)
    argv = _argv(run_dir, tmp_path / "control")
    argv[3:3] = ["--run", str(other)]  # after the first --run
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE and "\n" not in err, err
    assert "--run wide: its frames (3, 24, 24, 4) (K, H, W, C) do not match those of --run " \
           "tiny, (3, 16, 16, 4)" in err


@pytest.mark.parametrize("argv, match", [
    (["control", "--out", "x"], "give --run RUN"),
    (["control", "--model", "none", "--task", "stack"], "unknown task(s) ['stack']"),
    (["control", "--model", "none", "--planner", "lqr"], "unknown planner(s) ['lqr']"),
    (["control", "--model", "god"], "invalid choice: 'god'"),
    (["control", "--run", "/nonexistent/run"], "neither a run directory nor a shipped model"),
    (["control", "--model", "none", "--episodes", "0"], "expected a positive integer"),
    (["control", "--model", "oracle", "--planner", "grad"], "sampling planners only"),
    (["control", "--model", "none", "--coverage", "0.9"], "expected 0 unless name='push_pose'"),
    (["control", "--run", "x", "--set", "sim.yaw_torque=0.5"], "--set and --config change"),
    (["control", "--run", "x", "--config", "c.json"], "--set and --config change"),
    (["control", "--model", "none", "--config", "/nonexistent.json"], "--config: no such file"),
    (["control", "--model", "none", "--set", "sim.nope=1"], "--set:"),
])
def test_bad_control_arguments_give_one_line_errors(capsys, argv, match):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE
    assert err.startswith("contactjax: error:") and "\n" not in err, err
    assert match in err


def _settings(*argv):
    return commands._settings(cli.build_parser().parse_args(["control", "--model", "none",
                                                              *argv]))


def test_control_presets_are_the_config_presets_and_default_to_quick():
    assert set(commands.CONTROL_PRESETS) == set(PRESETS)
    run, task = _settings()  # --preset defaults to quick, as for every command
    quick = commands.CONTROL_PRESETS["quick"]
    assert (run.batch, run.gifs, run.planner) == (quick.batch, quick.gifs, quick.planner)
    assert TaskConfig(**task) == TaskConfig(episodes=4, time_limit_frames=60)
    run, task = _settings("--preset", "paper")
    assert run.planner == PlannerConfig() and (run.batch, run.gifs) == (16, 2)
    assert TaskConfig(**task) == TaskConfig()  # TaskConfig's own defaults
    # each flag replaces one value of the preset's
    run, task = _settings("--samples", "64", "--episodes", "7", "--batch", "3", "--gifs", "0")
    assert run.planner == PlannerConfig(horizon=4, action_repeat=3, samples=64, elites=4,
                                        iterations=3, grad_iterations=5)
    assert (task["episodes"], task["time_limit_frames"], run.batch, run.gifs) == (7, 60, 3, 0)


def test_cpu_preset_plans_learned_models_and_the_oracle_with_their_own_settings():
    from contactjax.control import closed_loop

    run, _ = _settings("--preset", "cpu", "--samples", "48")
    task = TaskConfig()
    setup = lambda kind, planner: commands.Setup("s", "m", kind, kind, planner, task)  # noqa
    assert run.planner_of(setup("latent", "mppi")) == PlannerConfig(
        **{**closed_loop.LATENT_PLANNER.__dict__, "kind": "mppi", "samples": 48})
    assert run.planner_of(setup("oracle", "cem")) == PlannerConfig(
        **{**closed_loop.ORACLE_PLANNER.__dict__, "samples": 48})
    assert run.planner_of(setup("hold", "-")) == run.planner  # only its frames per replan
    assert closed_loop.Controller("latent", task).cost == closed_loop.LATENT_COST
    assert closed_loop.Controller("oracle", task).cost == closed_loop.default_cost("push")
