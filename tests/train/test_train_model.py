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
from contactjax.train.engine import read_metrics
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


def test_brief_evaluation_matches_the_public_api(trained):
    import contactjax as cj
    from contactjax.data.windows import gather_windows
    from contactjax.train.main_job import evaluate_params

    cfg, (_, eval_pool), run_dir, result = trained
    ev = evaluate_params(result.params[0], cfg, eval_pool, max_batches=2)
    H = cfg.data.H
    assert len(ev["rollout_error"]) == len(ev["iou_e"]) == H + 1 and ev["n_windows"] == 16
    assert ev["rollout_error"][0] == 0.0  # x̂(t_0) = x(t_0)
    # the same windows three at a time (3 does not divide the batch of 8: 2 are used)
    small = evaluate_params(result.params[0], cfg, eval_pool, max_batches=2, windows_per_call=3)
    assert small["n_windows"] == ev["n_windows"]
    for k in ("rollout_error", "iou_m", "iou_e", "latent_spread"):
        np.testing.assert_allclose(small[k], ev[k], rtol=1e-5, atol=1e-7, err_msg=k)
    with pytest.raises(ValueError, match="windows_per_call"):
        evaluate_params(result.params[0], cfg, eval_pool, windows_per_call=0)
    assert ev["horizon_s"][1] == pytest.approx(cfg.data.stride * 0.025)
    np.testing.assert_allclose(np.asarray(ev["relative_rollout_error"]) * ev["latent_spread"],
                               ev["rollout_error"], rtol=1e-5)
    # Horizon 0 independently: the saved run through contactjax.load / encode / decode.
    model = cj.load(run_dir)
    traj, t0 = eval_indices(eval_pool, cfg, 2)
    batch = gather_windows(eval_pool, traj.reshape(-1), t0.reshape(-1), cfg.data)
    x0 = cj.encode(model, batch.frames[:, :cfg.data.K])
    dec = cj.decode(model, x0)
    for name, truth in (("iou_m", batch.mask_m[:, 0]), ("iou_e", batch.mask_e[:, 0])):
        prob = np.asarray(dec.mask_m if name == "iou_m" else dec.mask_e)
        pred, gt = prob > 0.5, np.asarray(truth) > 0.5  # Decoded holds probabilities
        inter, union = (pred & gt).sum((1, 2)), (pred | gt).sum((1, 2))
        iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
        assert ev[name][0] == pytest.approx(iou.mean(), abs=1e-6), name


def test_report_plot_and_markdown(trained, tmp_path):
    from contactjax.train.main_job import evaluate_params, markdown_report, plot_report

    cfg, (_, eval_pool), run_dir, result = trained
    ev = evaluate_params(result.params[0], cfg, eval_pool, max_batches=1)
    recs = read_metrics(run_dir / "metrics.jsonl")
    evals = read_metrics(run_dir / "metrics.jsonl", "eval")
    png = plot_report(tmp_path / "r.png", {"residual": {"train": recs, "eval": evals,
                                                        "evaluation": ev}})
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    import json

    summary = {"name": "tiny", "device": "cpu", "jax": jax.__version__, "date": "today",
               "config": json.loads(cfg.to_json()), "timings_s": {"train residual": 1.5},
               "models": {"residual": {"final_train": recs[-1], "final_eval": evals[-1],
                                       "evaluation": ev}}}
    md = markdown_report(summary)
    row = next(ln for ln in md.splitlines() if ln.startswith("| residual | train |"))
    assert f"{recs[-1]['mask_m']:.4g}" in row and f"{recs[-1]['loss']:.4g}" in row
    roll = next(ln for ln in md.splitlines() if ln.startswith("| residual |")
                and ln.endswith(f"| {ev['n_windows']} |"))
    assert f"{ev['relative_rollout_error'][cfg.data.H]:.4g}" in roll
    assert "report.png" in md
