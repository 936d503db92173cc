"""The real model trained by the real trainer on a tiny synthetic problem (16x16 images)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from _train_helpers import tiny_model_config, tiny_pools

from contactjax.model.losses import TERM_NAMES
from contactjax.train import checkpoint as ckpt
from contactjax.train import trainer
from contactjax.train.curves import wall_clock
from contactjax.train.metrics_log import read_metrics
from contactjax.train.trainer import AUX_NAMES, eval_indices, model_task, train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cfg = tiny_model_config(steps=80, steps_per_call=20)
    # Relative rollout error (ModelConfig.rollout_scale): the unscaled eq. 19 can also fall by
    # shrinking the latents, which would make "the dynamics term falls" say nothing.
    cfg = cfg.replace(model=dataclasses.replace(cfg.model, rollout_scale="variance"))
    pools = tuple(jax.device_put(p) for p in tiny_pools(cfg))
    run_dir = tmp_path_factory.mktemp("model_run")
    # No pools argument, so the trainer makes (here: is handed) and times its own data.
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trainer, "make_pools", lambda config: pools)
        result = train(cfg, run_dir, progress=False)
    return cfg, pools, run_dir, result


def test_training_lowers_every_loss_term(trained):
    cfg, (train_pool, _), _, result = trained
    task = model_task(cfg)
    # The parameters the run started from: init_state draws them with split(seed key)[0].
    p0 = task.init_params(jax.random.split(jax.random.PRNGKey(cfg.train.seed))[0])
    traj, t0 = eval_indices(train_pool, cfg, n_batches=4)
    evaluate = jax.jit(task.eval_terms)
    before = jax.device_get(evaluate(p0, (train_pool, traj, t0)))
    after = jax.device_get(evaluate(result.params[0], (train_pool, traj, t0)))
    for k in TERM_NAMES:
        assert np.isfinite(after[k]) and after[k] < before[k], (k, before[k], after[k])
    assert after["ode_status"] == 0


def test_run_dir_layout_and_metrics(trained):
    cfg, _, run_dir, result = trained
    r = result.results[0]
    assert r.status == "finished" and r.step == 80 and r.checkpoint_step == 80
    assert ckpt.read_config(run_dir) == cfg
    tree, meta = ckpt.load_checkpoint(run_dir)
    assert meta["step"] == 80 and meta["model_kind"] == "residual"
    for a, b in zip(jax.tree_util.tree_leaves(tree["params"]),
                    jax.tree_util.tree_leaves(result.params[0]), strict=True):
        np.testing.assert_array_equal(a, b)
    train_recs = read_metrics(run_dir / "metrics.jsonl")
    assert [x["step"] for x in train_recs] == [20, 40, 60, 80]
    for rec in train_recs:
        for k in (*TERM_NAMES, *AUX_NAMES, "loss", "lr", "grad_norm", "skipped",
                  "windows_per_s"):
            assert k in rec, k
        assert rec["loss"] == pytest.approx(sum(rec[k] for k in TERM_NAMES), rel=1e-4)
    evals = read_metrics(run_dir / "metrics.jsonl", "eval")
    assert [x["step"] for x in evals] == [40, 80]
    assert all(np.isfinite(x[k]) for x in evals for k in TERM_NAMES)
    # best.ckpt: the evaluation with the lowest logged total, loadable through the API
    import contactjax as cj

    best_tree, best_meta = ckpt.load_checkpoint(run_dir, which="best")
    i = int(np.argmin([x["loss"] for x in evals]))
    assert best_meta["step"] == evals[i]["step"] and best_meta["eval_loss"] == evals[i]["loss"]
    best_model = cj.load(run_dir, "best")
    for a, b in zip(jax.tree_util.tree_leaves(best_model.params),
                    jax.tree_util.tree_leaves(best_tree["params"]), strict=True):
        np.testing.assert_array_equal(a, b)
    # the data and compile times come first and count in the run's wall clock
    events = read_metrics(run_dir / "metrics.jsonl", "event")
    assert [e["event"] for e in events[:2]] == ["data", "compiled"]
    assert events[0]["step"] == 0 and events[0]["data_s"] >= 0.0
    _, secs = wall_clock(read_metrics(run_dir / "metrics.jsonl", None))
    assert secs[0] == pytest.approx(events[0]["data_s"] + events[1]["compile_s"]
                                    + train_recs[0]["wall_s"])
