"""The training machinery on a small regression problem: resume, signals, NaN stop, metrics."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from _train_helpers import config, eval_data, fit_task, host_stream, make_data, make_task

from contactjax.nn import serialize
from contactjax.train import checkpoint as ckpt
from contactjax.train.metrics_log import read_metrics
from contactjax.train.signals import StopFlag
from contactjax.train.step import Task
from contactjax.train.trainer import TrainingDiverged, raise_if_diverged

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def data():
    return make_data(jax.random.PRNGKey(1))


@pytest.fixture(scope="module")
def task():
    return make_task()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, task, data):
    d = tmp_path_factory.mktemp("full")
    state, res = fit_task(task, [config()], [d], data=data, eval_data=eval_data(),
                            progress=False)
    return d, jax.device_get(state), res


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_training_lowers_both_terms_and_logs_every_call(uninterrupted):
    d, state, res = uninterrupted
    assert res[0].status == "finished" and res[0].step == 60
    train = read_metrics(d / "metrics.jsonl")
    assert [r["step"] for r in train] == list(range(10, 70, 10))
    for k in ("mask_m", "dynamics", "loss", "lr", "grad_norm", "skipped", "windows_per_s"):
        assert all(k in r for r in train), k
    for term in ("mask_m", "dynamics"):
        assert train[-1][term] < 0.2 * train[0][term], term
    evals = read_metrics(d / "metrics.jsonl", "eval")
    assert [r["step"] for r in evals] == [30, 60]
    assert evals[-1]["mask_m"] < evals[0]["mask_m"]
    # The logged total is the weighted sum of the logged terms (weights are all 1).
    assert train[-1]["loss"] == pytest.approx(train[-1]["mask_m"] + train[-1]["dynamics"],
                                              rel=1e-5)
    # lr follows warm-up then cosine decay: peaks near the start, ends near zero.
    lrs = [r["lr"] for r in train]
    assert lrs[0] == pytest.approx(0.1 * (0.5 * (1 + np.cos(np.pi * 4 / 55))), rel=1e-4)
    assert lrs[-1] < 3e-3


def test_checkpoint_holds_the_final_state_and_config(uninterrupted, task):
    d, state, _ = uninterrupted
    tree, meta = ckpt.load_checkpoint(d)
    assert meta["step"] == 60 and meta["status"] == "finished"
    assert ckpt.read_config(d) == config()
    for a, b in zip(_leaves(tree["params"]), _leaves(state.params), strict=True):
        np.testing.assert_array_equal(a, b)


class _Crash(Exception):
    pass


def test_resume_after_a_crash_is_bitwise_equal(tmp_path, task, data, uninterrupted):
    _, full_state, _ = uninterrupted
    calls = []

    def crash_after_three(rec):
        calls.append(rec["step"])
        if len(calls) == 3:
            raise _Crash  # dies at step 30, after the step-20 checkpoint, before step 30's

    with pytest.raises(_Crash):
        fit_task(task, [config()], [tmp_path], data=data, eval_data=eval_data(),
                   progress=False, callback=crash_after_three)
    assert serialize.load_metadata(ckpt.checkpoint_path(tmp_path))["step"] == 20
    state, res = fit_task(task, [config()], [tmp_path], data=data, eval_data=eval_data(),
                            progress=False)
    assert res[0].status == "finished"
    for a, b in zip(_leaves(jax.device_get(state)), _leaves(full_state), strict=True):
        np.testing.assert_array_equal(a, b)
    # metrics.jsonl reads as one run: the lines past the checkpoint were dropped on resume.
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == list(range(10, 70, 10))


def test_host_streamed_batches_train_and_resume_bitwise(tmp_path, data):
    task = make_task()
    streamed = Task(task.init_params, task.loss_terms, None, task.batch_size, task.term_names)
    cfg = config(steps=45, checkpoint_every=10)  # the last call is partial (5 of 10 steps)
    full, res = fit_task(streamed, [cfg], [tmp_path / "full"], stream=host_stream(data),
                           progress=False)
    assert res[0].status == "finished" and res[0].step == 45
    recs = read_metrics(tmp_path / "full" / "metrics.jsonl")
    assert recs[0]["mask_m"] > 5 * recs[-1]["mask_m"]

    def crash(rec):
        if rec["step"] == 30:
            raise _Crash

    with pytest.raises(_Crash):
        fit_task(streamed, [cfg], [tmp_path / "part"], stream=host_stream(data),
                   progress=False, callback=crash)
    resumed, _ = fit_task(streamed, [cfg], [tmp_path / "part"], stream=host_stream(data),
                            progress=False)
    for a, b in zip(_leaves(jax.device_get(resumed)), _leaves(jax.device_get(full)),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="batches must be streamed"):
        fit_task(streamed, [cfg], [tmp_path / "none"], progress=False)


def test_stop_flag_checkpoints_and_resume_matches(tmp_path, task, data, uninterrupted):
    _, full_state, _ = uninterrupted
    stop = StopFlag()

    def stop_at_40(rec):
        if rec["step"] == 40:
            stop.request(signal.SIGTERM)  # what the SIGTERM handler does

    _, res = fit_task(task, [config(checkpoint_every=1000)], [tmp_path], data=data,
                        progress=False, callback=stop_at_40, stop=stop)
    assert res[0].status == "interrupted" and "SIGTERM" in res[0].message
    assert serialize.load_metadata(ckpt.checkpoint_path(tmp_path))["step"] == 40
    state, res = fit_task(task, [config(checkpoint_every=1000)], [tmp_path], data=data,
                            progress=False)
    for a, b in zip(_leaves(jax.device_get(state).params), _leaves(full_state.params),
                    strict=True):
        np.testing.assert_array_equal(a, b)


def test_sigterm_to_a_training_process_checkpoints_and_exits_cleanly(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parents[1])]))
    proc = subprocess.Popen([sys.executable, str(HERE / "_sigterm_child.py"), str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    # the child prints READY after its first call (after whatever its imports print)
    seen = [proc.stdout.readline()]
    while seen[-1] and seen[-1].strip() != "READY" and len(seen) < 20:
        seen.append(proc.stdout.readline())
    if seen[-1].strip() != "READY":
        proc.kill()
        pytest.fail("the child never printed READY: " + "".join(seen) + proc.stderr.read())
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["status"] == "interrupted"
    meta = serialize.load_metadata(ckpt.checkpoint_path(tmp_path))
    last = read_metrics(tmp_path / "metrics.jsonl")[-1]
    assert meta["step"] == last["step"] == result["step"] < 10**6


def test_nan_stops_and_keeps_the_last_good_checkpoint(tmp_path, data):
    task = make_task(nan_above=0.5)
    with pytest.raises(TrainingDiverged, match="diverged at step .* non-finite"):
        _, res = fit_task(task, [config(steps=200, steps_per_call=5, checkpoint_every=5)],
                            [tmp_path], data=data, progress=False)
        raise_if_diverged(res)
    train = read_metrics(tmp_path / "metrics.jsonl")
    first_bad = next(r for r in train if r["skipped"] > 0)
    assert train[-1]["step"] < 200  # stopped early
    assert train[-1]["skipped_total"] >= config().train.nan_patience
    tree, meta = ckpt.load_checkpoint(tmp_path)
    # The kept checkpoint is the last one before the first skipped step, and it is finite.
    assert meta["step"] == (first_bad["step"] - 5)
    assert all(np.all(np.isfinite(x)) for x in _leaves(tree))
    assert float(np.sum(tree["params"]["b"])) < 0.5
    events = read_metrics(tmp_path / "metrics.jsonl", "event")
    assert events[-1]["event"] == "diverged"


def test_refuses_to_write_a_non_finite_checkpoint(tmp_path, uninterrupted):
    _, state, _ = uninterrupted
    bad = state._replace(params=jax.tree_util.tree_map(lambda x: x * np.nan, state.params))
    with pytest.raises(ValueError, match="refusing to write a non-finite state"):
        ckpt.save_checkpoint(tmp_path, bad, config())
    assert not ckpt.checkpoint_path(tmp_path).exists()


def test_resume_with_another_configuration_is_refused(uninterrupted, task, data):
    d, _, _ = uninterrupted
    cfg = config()
    other = cfg.replace(model=cfg.model.__class__(latent_dim=3))
    with pytest.raises(ValueError, match="different configuration .*model"):
        fit_task(task, [other], [d], data=data, progress=False)
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        fit_task(task, [cfg], [d], data=data, progress=False, resume=False)


def test_resume_may_change_the_heldout_set_and_logs_it(uninterrupted, task, data, tmp_path):
    """eval_traj / eval_batches (what is evaluated, not what is trained) may change on resume;
    the change is logged as an event and the new config is written."""
    d = tmp_path / "run"
    shutil.copytree(uninterrupted[0], d)
    cfg = config()
    new = cfg.replace(data=dataclasses.replace(cfg.data, eval_traj=cfg.data.eval_traj + 5),
                      train=dataclasses.replace(cfg.train, eval_batches=3))
    assert ckpt.shapes_differ(cfg, new) == []
    assert ckpt.heldout_changes(cfg, new) == {
        "data.eval_traj": [cfg.data.eval_traj, cfg.data.eval_traj + 5],
        "train.eval_batches": [cfg.train.eval_batches, 3]}
    assert ckpt.shapes_differ(cfg, new.replace(data=dataclasses.replace(new.data, K=4))) == [
        "data"]
    assert ckpt.shapes_differ(cfg, new.replace(train=dataclasses.replace(new.train,
                                                                          lr=0.5))) == ["train"]
    fit_task(task, [new], [d], data=data, progress=False)
    ev = [r for r in read_metrics(d / ckpt.METRICS_FILE, "event")
          if r["event"] == "heldout_changed"]
    assert len(ev) == 1 and ev[0]["changes"] == ckpt.heldout_changes(cfg, new)
    assert ev[0]["step"] == cfg.train.steps
    assert ckpt.read_config(d) == new
    # resuming again with the same settings logs nothing more
    fit_task(task, [new], [d], data=data, progress=False)
    assert sum(r["event"] == "heldout_changed"
               for r in read_metrics(d / ckpt.METRICS_FILE, "event")) == 1


# ---------------------------------------------------------------------------- best.ckpt


def _shifted_eval():
    """Held-out targets at 0.8x the training ones: the held-out loss falls, then wobbles as
    the fit converges to the training target, so the best evaluation is not the first."""
    ev = eval_data()
    return {"x": ev["x"], "y": 0.8 * ev["y"]}


def _best_cfg():
    return config(eval_every=10, checkpoint_every=30)


@pytest.fixture(scope="module")
def overfit(tmp_path_factory, task, data):
    d = tmp_path_factory.mktemp("best")
    fit_task(task, [_best_cfg()], [d], data=data, eval_data=_shifted_eval(), progress=False)
    return d


def test_best_checkpoint_is_the_state_at_the_lowest_heldout_loss(overfit, task):
    evals = read_metrics(overfit / ckpt.METRICS_FILE, "eval")
    losses = [r["loss"] for r in evals]
    # A best event exactly where the running minimum strictly fell.
    running = np.minimum.accumulate(losses)
    expect = [r["step"] for i, r in enumerate(evals) if i == 0 or running[i] < running[i - 1]]
    events = [r for r in read_metrics(overfit / ckpt.METRICS_FILE, "event")
              if r["event"] == "best"]
    assert [r["step"] for r in events] == expect and len(expect) > 1
    tree, meta = ckpt.load_checkpoint(overfit, which="best")
    i = int(np.argmin(losses))
    assert meta["step"] == evals[i]["step"] and meta["eval_loss"] == losses[i]
    assert meta["heldout"] == ckpt.heldout_settings(_best_cfg())
    # Evaluating the kept parameters again gives the logged held-out loss (weights all 1).
    ev = _shifted_eval()
    again = [task.loss_terms(tree["params"], jax.tree_util.tree_map(lambda a, j=j: a[j], ev))
             for j in range(ev["x"].shape[0])]
    total = np.mean([float(t["mask_m"]) + float(t["dynamics"]) for t in again])
    assert total == pytest.approx(losses[i], rel=1e-5)


def test_best_checkpoint_survives_a_crash_and_resume_bitwise(tmp_path, task, data, overfit):
    def crash_at_60(rec):
        if rec["step"] == 60:
            raise _Crash  # after the step-30 checkpoint and the evaluations up to step 50

    with pytest.raises(_Crash):
        fit_task(task, [_best_cfg()], [tmp_path], data=data, eval_data=_shifted_eval(),
                   progress=False, callback=crash_at_60)
    crashed = serialize.load_metadata(ckpt.checkpoint_path(tmp_path, "best"))
    assert crashed["step"] > 30  # written after the checkpoint the run resumes from
    assert ckpt.best_loss_to_beat(tmp_path, 30, _best_cfg()) == np.inf
    fit_task(task, [_best_cfg()], [tmp_path], data=data, eval_data=_shifted_eval(),
               progress=False)
    a, ma = ckpt.load_checkpoint(tmp_path, which="best")
    b, mb = ckpt.load_checkpoint(overfit, which="best")
    assert ma["step"] == mb["step"] and ma["eval_loss"] == mb["eval_loss"]
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_best_loss_to_beat(overfit, tmp_path):
    meta = serialize.load_metadata(ckpt.checkpoint_path(overfit, "best"))
    cfg = _best_cfg()
    assert ckpt.best_loss_to_beat(overfit, 60, cfg) == meta["eval_loss"]
    assert ckpt.best_loss_to_beat(overfit, meta["step"] - 1, cfg) == np.inf
    other = cfg.replace(train=dataclasses.replace(cfg.train, eval_batches=3))
    assert ckpt.best_loss_to_beat(overfit, 60, other) == np.inf  # another held-out set
    assert ckpt.best_loss_to_beat(tmp_path, 60, cfg) == np.inf  # no best.ckpt
    with pytest.raises(ValueError, match="which: expected one of"):
        ckpt.checkpoint_path(tmp_path, "last")
