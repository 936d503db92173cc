"""The main job end to end on a tiny synthetic problem: report, interruption, resume, reuse; and
its brief evaluation, which is contactjax.eval's, against the public API."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "train"))
from _train_helpers import StopAfter, tiny_model_config, tiny_pools  # noqa: E402

import contactjax as cj  # noqa: E402
from contactjax import main_job  # noqa: E402
from contactjax.data.windows import gather_windows, spread_windows  # noqa: E402
from contactjax.eval import evaluate as ev  # noqa: E402
from contactjax.eval.metrics import latent_scale, pooled_spread  # noqa: E402
from contactjax.eval.runs import LoadedRun  # noqa: E402
from contactjax.eval.splits import HELD_OUT  # noqa: E402
from contactjax.eval.windows import pool_windows  # noqa: E402
from contactjax.model import api  # noqa: E402
from contactjax.train import checkpoint as ckpt  # noqa: E402
from contactjax.train import staged  # noqa: E402


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_model_config(steps=4, steps_per_call=2, eval_every=2, checkpoint_every=2)
    return cfg, tuple(jax.device_put(p) for p in tiny_pools(cfg))


def params_of(run_dir):
    state, _ = ckpt.load_checkpoint(run_dir)
    return jax.tree_util.tree_leaves(state)


def segments_seconds(run_dir):
    """Sum over the run's processes of compile time + the last train record's loop time."""
    total, last_wall = 0.0, 0.0
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("event") == "compiled":  # a process starts
            total += last_wall + r["compile_s"]
            last_wall = 0.0
        elif r["kind"] == "train":
            last_wall = r["wall_s"]
    return total + last_wall


@pytest.fixture(scope="module")
def uninterrupted(setup, tmp_path_factory):
    cfg, pools = setup
    out = tmp_path_factory.mktemp("main_job")
    return out, main_job.run(cfg, out, progress=False, pools=pools)


def test_the_job_writes_its_report(uninterrupted):
    out, summary = uninterrupted
    assert summary["status"] == "finished"
    assert (out / "report.md").is_file() and (out / "loss_curves.png").stat().st_size > 0
    assert (out / "videos" / "rollout_residual.gif").stat().st_size > 0
    on_disk = json.loads((out / "summary.json").read_text())
    assert set(on_disk["models"]) == set(main_job.MODEL_KINDS)
    results = json.loads((out / "results.json").read_text())
    for kind in main_job.MODEL_KINDS:
        ev_ = on_disk["models"][kind]["evaluation"]
        assert len(ev_["relative_rollout_error"]) == on_disk["config"]["data"]["H"] + 1
        assert ev_["relative_rollout_error"][0] == pytest.approx(0.0, abs=1e-6)  # x̂(t_0) = x(t_0)
        assert ckpt.checkpoint_path(out / kind).is_file()
        # results.json's row of the model is what the summary quotes
        row = next(r for r in results["aggregate"]["rows"]
                   if r["model"] == kind and r["gate"] == "soft" and r["baseline"] is None)
        assert row["split"] == "held_out"
        np.testing.assert_allclose(row["per_horizon"]["iou_e"]["mean"], ev_["iou_e"])
    text = (out / "report.md").read_text()
    assert all(kind in text for kind in main_job.MODEL_KINDS)
    assert "## Final losses" in text and "## Held out" in text


def test_a_small_runs_report_says_what_it_can_and_cannot_show(uninterrupted):
    out, _ = uninterrupted
    text = (out / "report.md").read_text()
    models = json.loads((out / "summary.json").read_text())["models"]
    res, bb = (models[k]["evaluation"]["relative_rollout_error"][-1] for k in ("residual",
                                                                             "blackbox"))
    assert "## What this run can and cannot show" in text
    assert f"is {bb / res:.3f}x the residual model's" in text
    assert main_job.scale_note(cj.preset("paper"), {}) is None  # the paper preset's size


def test_the_scale_note_states_only_what_the_run_computed_or_cites(uninterrupted):
    # issue 32: the note wrote a fixed "about 40 minutes on one GPU" into every report
    import re

    out, _ = uninterrupted
    note = (out / "report.md").read_text().split("## What this run can and cannot show")[1]
    note = note.split("\n\nCells are the mean over seeds")[0]  # the evaluation's text follows
    on_disk = json.loads((out / "summary.json").read_text())
    cfg, models = on_disk["config"], on_disk["models"]
    res, bb = models["residual"]["evaluation"], models["blackbox"]["evaluation"]
    computed = {str(cfg["train"]["steps"]), str(cfg["data"]["n_traj"]),
                str(cfg["data"]["batch_size"]),
                str(cfg["render"]["height"]), str(cfg["render"]["width"]),
                f"{res['iou_m'][0]:.2f}", f"{res['iou_e'][0]:.2f}", f"{res['horizon_s'][-1]:.2f}",
                f"{bb['relative_rollout_error'][-1] / res['relative_rollout_error'][-1]:.3f}"}
    # a cited result is named by its file, section and date, and that section exists
    cites = re.findall(r"benchmarks/RESULTS\.md \(\"([^\"]+)\", (\d{4}-\d\d-\d\d)\)", note)
    assert cites
    results = (Path(__file__).resolve().parents[1] / "benchmarks" / "RESULTS.md").read_text()
    for title, date in cites:
        assert any(title in h and date in h for h in re.findall(r"^#+ .*$", results, re.M)), title
    rest = re.sub(r"\(\"[^\"]+\", \d{4}-\d\d-\d\d\)|t_0", "", note)
    numbers = set(re.findall(r"\d+(?:\.\d+)?", rest))
    assert numbers <= computed, numbers - computed


def test_shipped_models_are_evaluated_at_their_own_image_size(setup, tmp_path, monkeypatch):
    cfg, _ = setup
    big = cfg.replace(render=dataclasses.replace(cfg.render, width=24, height=24))
    model = cj.init_model(jax.random.key(5), big)
    monkeypatch.setattr(api, "SHIPPED_DIR", tmp_path / "shipped")
    cj.save(model, tmp_path / "shipped" / "tiny-24", big)
    other = big.replace(sim=dataclasses.replace(big.sim, yaw_torque=0.5))  # another scene
    cj.save(cj.init_model(jax.random.key(6), other), tmp_path / "shipped" / "other", other)
    made = []

    def make_pool(c):
        made.append((c.render.height, c.data.K))
        return jax.device_put(tiny_pools(c)[1])

    evals = main_job.evaluate_shipped(cfg, tmp_path / "job", make_pool=make_pool)
    assert [e.run for e in evals] == ["tiny-24"] and made == [(24, cfg.data.K)]
    assert (tmp_path / "job" / "shipped" / "report.md").is_file()
    pool = make_pool(big)
    direct = main_job.curves(main_job.evaluate_model(model.params, big, pool, tmp_path, 0))
    for k in ("rollout_error", "iou_m", "iou_e"):
        np.testing.assert_allclose(main_job.curves(evals[0])[k], direct[k], rtol=1e-6, err_msg=k)


def test_an_interrupted_job_resumes_to_the_same_models(setup, uninterrupted, tmp_path):
    cfg, pools = setup
    ref_out, ref = uninterrupted
    # Stops after the residual model's first call: its checkpoint is written, nothing else runs.
    first = main_job.run(cfg, tmp_path, progress=False, pools=pools, stop=StopAfter(1))
    assert first["status"] == "interrupted" and first["message"].startswith("residual:")
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "interrupted"
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "blackbox").exists()
    again = main_job.run(cfg, tmp_path, progress=False, pools=pools)
    assert again["status"] == "finished"
    # One CPU resumes bitwise; float32 parameters after a few AdamW steps may move by a few
    # ulps where XLA compiles the stopped and the whole run's calls differently (rtol 1e-5)
    for kind in main_job.MODEL_KINDS:
        for a, b in zip(params_of(tmp_path / kind), params_of(ref_out / kind), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(again["models"][kind]["evaluation"]["rollout_error"],
                                   ref["models"][kind]["evaluation"]["rollout_error"],
                                   rtol=1e-6)
    # The report's training time spans both processes of the interrupted model.
    assert again["models"]["residual"]["segments"] == 2
    assert again["models"]["blackbox"]["segments"] == 1
    for kind in main_job.MODEL_KINDS:
        assert again["models"][kind]["train_wall_s"] == pytest.approx(
            segments_seconds(tmp_path / kind))
    report = (tmp_path / "report.md").read_text().splitlines()
    assert f"| residual | 2 | {again['models']['residual']['train_wall_s']:.1f} |" in report


def test_a_finished_run_in_the_output_is_not_trained_again(setup, uninterrupted, tmp_path):
    cfg, pools = setup
    ref_out, _ = uninterrupted
    seeded = tmp_path / "residual"
    seeded.mkdir()
    for name in (ckpt.CHECKPOINT_FILE, ckpt.CONFIG_FILE, "metrics.jsonl"):
        (seeded / name).write_bytes((ref_out / "residual" / name).read_bytes())
    before = (seeded / ckpt.CHECKPOINT_FILE).read_bytes()
    summary = main_job.run(cfg, tmp_path, progress=False, pools=pools)
    assert summary["status"] == "finished"
    assert (seeded / ckpt.CHECKPOINT_FILE).read_bytes() == before
    trains = [json.loads(ln) for ln in (seeded / "metrics.jsonl").read_text().splitlines()]
    ref_trains = (ref_out / "residual" / "metrics.jsonl").read_text().splitlines()
    assert len(trains) >= len(ref_trains)
    assert not [r for r in trains[len(ref_trains):] if r.get("kind") == "train"]
    # Its report keeps the seeded run's training time, not this process's few seconds.
    assert summary["models"]["residual"]["segments"] == 1
    assert summary["models"]["residual"]["train_wall_s"] == pytest.approx(
        segments_seconds(ref_out / "residual"))


# ---------------------------------------------------------------------------- brief evaluation


@pytest.fixture(scope="module")
def brief(setup, uninterrupted):
    cfg, (_, eval_pool) = setup
    out, _ = uninterrupted
    model = cj.load(out / "residual")
    res = main_job.evaluate_model(model.params, cfg, eval_pool, out / "residual", 4)
    return cfg, eval_pool, model, res


def test_brief_evaluation_matches_the_public_api(brief):
    cfg, eval_pool, model, res = brief
    curves = main_job.curves(res)
    H = cfg.data.H
    n = main_job.held_out_windows(cfg, eval_pool)
    assert len(curves["rollout_error"]) == len(curves["iou_e"]) == H + 1
    assert curves["n_windows"] == n and n % cfg.data.batch_size == 0
    assert curves["rollout_error"][0] == 0.0  # x̂(t_0) = x(t_0)
    assert curves["horizon_s"][1] == pytest.approx(cfg.data.stride * 0.025)
    np.testing.assert_allclose(np.asarray(curves["relative_rollout_error"])
                               * curves["latent_spread"], curves["rollout_error"], rtol=1e-5)
    # Independently through contactjax.load / encode / rollout / decode on the same windows.
    traj, t0 = spread_windows(np.asarray(eval_pool.ok), eval_pool.n_frames, cfg.data, n)
    batch = gather_windows(eval_pool, traj, t0, cfg.data)
    K, S = cfg.data.K, cfg.data.stride
    x = np.stack([np.asarray(cj.encode(model, batch.frames[:, i:i + K])) for i in range(H + 1)],
                 axis=1)  # [n, H+1, 2d]
    ts = np.arange(H * S + 1) * cfg.sim.frame_dt
    x_hat = np.asarray(cj.rollout(model, x[:, 0], batch.u, ts).x)[:, ::S]
    err = np.sum((x - x_hat) ** 2, axis=-1).mean(axis=0)
    np.testing.assert_allclose(curves["rollout_error"], err, rtol=2e-4, atol=1e-9)
    spread = np.mean(np.sum((x - x.reshape(-1, x.shape[-1]).mean(0)) ** 2, axis=-1))
    assert curves["latent_spread"] == pytest.approx(float(spread), rel=1e-4)
    dec = cj.decode(model, x_hat)
    for name, prob, truth in (("iou_m", dec.mask_m, batch.mask_m),
                              ("iou_e", dec.mask_e, batch.mask_e)):
        pred, gt = np.asarray(prob) > 0.5, np.asarray(truth) > 0.5  # Decoded holds probabilities
        inter, union = (pred & gt).sum((2, 3)), (pred | gt).sum((2, 3))
        iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0).mean(axis=0)
        np.testing.assert_allclose(curves[name], iou, atol=1e-6, err_msg=name)


def test_brief_evaluation_does_not_depend_on_the_windows_per_call(brief, tmp_path):
    cfg, eval_pool, model, res = brief
    run = LoadedRun(name="residual", path=tmp_path, config=cfg, spec=model.spec,
                       params=model.params, step=4)
    ws = pool_windows(eval_pool, cfg.data, main_job.held_out_windows(cfg, eval_pool))
    ecfg = dataclasses.replace(main_job.BRIEF_EVAL, batch_size=3, video=False)  # pads the last
    three = main_job.curves(ev.evaluate_run(run, ecfg, {HELD_OUT: ws}))
    whole = main_job.curves(res)
    assert three["n_windows"] == whole["n_windows"]
    for k in ("rollout_error", "iou_m", "iou_e", "latent_spread"):
        np.testing.assert_allclose(three[k], whole[k], rtol=1e-5, atol=1e-7, err_msg=k)


def test_pooled_spread_of_groups_is_the_whole_sets_latent_scale():
    rng = np.random.default_rng(3)
    sizes = [7, 3, 11, 1, 7, 5]  # unequal groups, offset far from 0, unequal spreads
    groups = [(5.0 + rng.normal(size=(n, 4)) * rng.uniform(0.1, 2.0)).astype(np.float32)
              for n in sizes]
    means = np.stack([g.mean(axis=0) for g in groups])
    m2 = np.asarray([np.square(g - g.mean(axis=0)).sum() for g in groups])
    pooled = pooled_spread(means, m2, np.asarray(sizes, np.float64))
    whole = float(latent_scale(np.concatenate(groups).astype(np.float64)))
    assert pooled == pytest.approx(whole, rel=1e-5)
    assert pooled_spread(means[:1], m2[:1], np.asarray([7.0])) == pytest.approx(
        float(latent_scale(groups[0])), rel=1e-5)
    with pytest.raises(ValueError, match="total weight 0"):
        pooled_spread(means[:1], m2[:1], np.zeros(1))


# ---------------------------------------------------------------------------- staged schedule


def test_a_staged_job_trains_one_autoencoder_for_both_models(setup, tmp_path):
    cfg, pools = setup
    cfg = cfg.replace(train=dataclasses.replace(
        cfg.train, schedule="staged", staged=cj.config.StagedConfig(
            ae_steps=4, ae_batch_size=4, dyn_steps=4, dyn_batch_size=8)))
    summary = main_job.run(cfg, tmp_path, progress=False, pools=pools)
    assert summary["status"] == "finished"
    ae = tmp_path / main_job.AE_DIR
    assert ckpt.checkpoint_path(ae).is_file()
    ae_params = ckpt.load_checkpoint(ae)[0]["params"]["autoencoder"]
    for kind in main_job.MODEL_KINDS:
        assert not (tmp_path / kind / "stages" / "autoencoder").exists()  # the shared one
        assert ckpt.checkpoint_path(tmp_path / kind / "stages" / "dynamics").is_file()
        assert {f"train {kind}: {s}" for s in ("cache latents", "dynamics", "joint")
                } <= set(summary["timings_s"])
        # the joint stage started from the shared autoencoder: same tree, moved by 4 steps
        final = ckpt.load_checkpoint(tmp_path / kind)[0]["params"]["autoencoder"]
        assert jax.tree.structure(final) == jax.tree.structure(ae_params)
    assert "train autoencoder (both kinds)" in summary["timings_s"]
    text = (tmp_path / "report.md").read_text()
    assert "train residual: dynamics" in text and "train blackbox: joint" in text
    # the kinds' later stages ran side by side: each as it would have alone
    alone = tmp_path / "alone"
    staged_cfg = cfg.replace(model=dataclasses.replace(cfg.model, kind="blackbox"))
    staged.train_staged(staged_cfg, alone, pools=pools, ae_dir=ae, progress=False)
    for a, b in zip(params_of(alone), params_of(tmp_path / "blackbox"), strict=True):
        np.testing.assert_array_equal(a, b)


def _evaluation(kind, rel_err, hold_err=None):
    from contactjax.eval.results import Row, RunEvaluation, Variant

    ph = {"latent_err": [0.0, 2 * rel_err], "latent_err_rel": [0.0, rel_err],
          "iou_m": [0.61, 0.5], "iou_e": [0.83, 0.6]}
    rows = [Row("in_distribution", Variant(kind), ph,
                {"latent_scale": 2.0, "n_windows": 8, "ode_failed_batches": 0})]
    if hold_err is not None:
        rows.append(Row("in_distribution", Variant(kind, gate=None, baseline="hold"),
                        {"latent_err_rel": [0.0, hold_err]}))
    return RunEvaluation(run=kind, kind=kind, seed=0, step=1, checkpoint="latest", path="p",
                         horizons_s=[0.0, 1.0], rows=rows, video=None)


def test_a_staged_runs_note_names_its_stages_and_its_own_hold_baseline():
    """The cpu preset's note (issue 31): its stages' steps and batches, and the hold baseline
    it measured, instead of the quick preset's recorded result."""
    cfg = cj.preset("cpu")
    st = cfg.train.staged
    evals = {"residual": _evaluation("residual", 0.125, hold_err=1.25),
             "blackbox": _evaluation("blackbox", 0.25)}
    note = main_job.scale_note(cfg, evals)
    assert (f"the autoencoder {st.ae_steps} steps of batch {st.ae_batch_size} (once, for both "
            f"models), then per model the latent dynamics {st.dyn_steps} steps of batch "
            f"{st.dyn_batch_size} and a joint fine-tune of {cfg.train.steps} steps") in note
    assert "is 2.000x the residual model's" in note
    assert "reaches 1.250 at the same horizon against its 0.125" in note
    assert "quick preset's size" not in note
    # without the baseline in the evaluation, the recorded result is cited instead
    evals["residual"] = _evaluation("residual", 0.125)
    assert "at the quick preset's size" in main_job.scale_note(cfg, evals)
