"""Staged training: the latent cache, its windows, the stage configs, exact resume, errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
from _train_helpers import StopAfter, tiny_model_config, tiny_pools

from contactjax.config import Config, StagedConfig, with_overrides
from contactjax.data.windows import gather_windows, rest_labels
from contactjax.model import losses, model
from contactjax.nn import serialize
from contactjax.train import staged
from contactjax.train.latents import encode_pool, gather_latent_windows


def staged_config(**staged_kw) -> Config:
    kw = dict(ae_steps=6, ae_batch_size=4, dyn_steps=6, dyn_batch_size=8, dyn_H=4)
    kw.update(staged_kw)
    cfg = tiny_model_config(steps=4, steps_per_call=2, eval_every=4, checkpoint_every=2,
                            warmup_steps=1)
    return cfg.replace(train=dataclasses.replace(cfg.train, schedule="staged",
                                                 staged=StagedConfig(**kw)))


@pytest.fixture(scope="module")
def setup():
    cfg = staged_config()
    pools = tiny_pools(cfg)
    spec = model.ModelSpec.from_config(cfg)
    params = model.init_params(jax.random.PRNGKey(3), spec)
    return cfg, pools, spec, params


def test_the_latent_cache_equals_the_encoder_on_the_same_frames(setup):
    cfg, pools, spec, params = setup
    lat = jax.jit(encode_pool, static_argnums=(1, 3, 4))(params, spec, pools[0], cfg.data, 0.05)
    lo = (cfg.data.K - 1) * cfg.data.stride
    traj = np.array([0, 3, 5, 7])
    t0 = np.array([lo, lo + 1, lo + 2, lo + 3])
    frames = gather_windows(pools[0], traj, t0, cfg.data).frames  # the training path's frames
    x = np.asarray(model.encode_times(params, spec, frames))  # [B, H+1, 2d]
    times = t0[:, None] + np.arange(cfg.data.H + 1) * cfg.data.stride
    # Same frames, same weights; only the batch the convolutions see differs, which float32
    # reassociation can change by a few ulps of the latents' size.
    np.testing.assert_allclose(np.asarray(lat.x)[traj[:, None], times], x, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(lat.x)[:, :lo] == 0)


def test_rest_labels_are_untouched_frames_without_object_flow(setup):
    cfg, pools, _, _ = setup
    pool = pools[0]
    flow = np.asarray(pool.flow_e, np.float64)
    speed = np.sqrt((flow ** 2).sum(-1)).reshape(*flow.shape[:2], -1).max(-1)
    want = (speed < 0.3) & (np.asarray(pool.contact) == 0)
    got = np.asarray(rest_labels(pool, 0.3))
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert 0 < want.sum() < want.size  # the synthetic scene has both


def test_latent_windows_hold_the_frames_of_the_image_windows(setup):
    cfg, pools, spec, params = setup
    data = dataclasses.replace(cfg.data, H=3, stride=2)
    lat = encode_pool(params, spec, pools[0], data, 0.05)
    traj, t0 = np.array([1, 2, 6]), np.array([4, 5, 4])
    lb = gather_latent_windows(lat, traj, t0, data)
    b = gather_windows(pools[0], traj, t0, data)
    np.testing.assert_array_equal(lb.u, b.u)
    np.testing.assert_array_equal(lb.contact, b.contact)
    times = t0[:, None] + np.arange(data.H + 1) * data.stride
    np.testing.assert_array_equal(lb.x, np.asarray(lat.x)[traj[:, None], times])
    assert lb.x.shape == (3, data.H + 1, spec.state_dim)


def test_the_rest_prior_is_the_object_drift_over_one_interval(setup):
    cfg, pools, spec, params = setup
    data = dataclasses.replace(cfg.data, H=3)
    lat = encode_pool(params, spec, pools[0], data, 5.0)  # every untouched frame "rests"
    lb = gather_latent_windows(lat, np.arange(8), np.full(8, 2), data)
    terms = losses.latent_terms(params, spec, lb.x, lb.u, lb.contact, lb.rest, lb.dt)
    f = np.asarray(model.vector_field(params, spec, lb.x[:, :3], lb.u[:, ::1]), np.float64)
    d = spec.latent_dim
    drift = ((float(lb.dt) * f[..., d:]) ** 2).mean(-1)
    w = np.asarray(lb.rest[:, :3], np.float64)
    assert w.sum() > 0
    np.testing.assert_allclose(float(terms["rest"]), (w * drift).sum() / w.sum(), rtol=1e-5)


def test_stage_configs_depend_only_on_what_each_stage_reads():
    cfg = staged_config()
    other = with_overrides(cfg, ["train.staged.dyn_steps=9", "model.kind=blackbox",
                                 "train.steps=7", "train.staged.dyn_lr=0.1",
                                 "model.rollout_target=stop", "model.mlp_width=8"])
    assert staged.autoencoder_config(cfg) == staged.autoencoder_config(other)
    assert staged.dynamics_config(cfg) != staged.dynamics_config(other)
    ae = staged.autoencoder_config(cfg)
    assert (ae.data.H, ae.data.batch_size, ae.train.steps) == (1, 4, 6)
    dyn = staged.dynamics_config(cfg)
    assert (dyn.data.H, dyn.data.batch_size, dyn.train.steps) == (4, 8, 6)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cfg = staged_config()
    pools = tiny_pools(cfg)
    out = tmp_path_factory.mktemp("staged")
    res = staged.train_staged(cfg, out, pools=pools, progress=False)
    return cfg, pools, out, res


def _params(run_dir):
    tree, _ = serialize.load(run_dir / "checkpoint.ckpt")
    return jax.tree_util.tree_leaves(tree["params"])


def test_a_staged_run_trains_every_stage_into_its_directory(uninterrupted):
    cfg, _, out, res = uninterrupted
    assert res.results[0].status == "finished" and res.results[0].step == cfg.train.steps
    ae = serialize.load(out / "stages" / "autoencoder" / "checkpoint.ckpt")[0]["params"]
    assert set(ae) == {"autoencoder", "dynamics"} and set(ae["dynamics"]) == {"classifier"}
    dyn = serialize.load(out / "stages" / "dynamics" / "checkpoint.ckpt")[0]["params"]
    assert set(dyn["dynamics"]) == {"classifier", "f_m", "f_e", "r_m", "r_e"}
    recs = [json.loads(ln) for ln in (out / "stages" / "dynamics" / "metrics.jsonl")
            .read_text().splitlines()]
    assert {"dynamics", "contact", "rest"} <= set(next(r for r in recs if r["kind"] == "train"))
    import contactjax as cj

    m = cj.load(out)  # the model directory loads as a joint run's
    assert m.spec.model.kind == "residual"


@pytest.mark.parametrize("calls", [2, 5, 9])  # inside stage 1, stage 2 and the joint stage
def test_an_interrupted_staged_run_resumes_to_the_same_parameters(uninterrupted, tmp_path,
                                                                  calls):
    cfg, pools, ref, _ = uninterrupted
    first = staged.train_staged(cfg, tmp_path, pools=pools, progress=False,
                                stop=StopAfter(calls))
    assert first.results[0].status == "interrupted"
    again = staged.train_staged(cfg, tmp_path, pools=pools, progress=False)
    assert again.results[0].status == "finished"
    for a, b in zip(_params(tmp_path), _params(ref), strict=True):
        np.testing.assert_array_equal(a, b)  # one program on one CPU: bitwise


def test_a_later_stage_refuses_another_autoencoder(uninterrupted, tmp_path):
    import shutil

    from _train_helpers import synthetic_record

    from contactjax.data.shards import pool_from_record

    cfg, pools, ref, _ = uninterrupted
    staged.train_staged(cfg, tmp_path, pools=pools, progress=False)
    # the autoencoder trained again, with the same configuration, on other trajectories
    shutil.rmtree(tmp_path / "stages" / "autoencoder")
    d = cfg.data
    other = pool_from_record(synthetic_record(7, d.n_traj, d.n_frames, cfg.render.height),
                             cfg.render.channels, 0.025)
    with pytest.raises(ValueError, match="trained from another autoencoder checkpoint"):
        staged.train_staged(cfg, tmp_path, pools=(other, pools[1]), progress=False)


def test_no_joint_stage_saves_the_stages_parameters(tmp_path):
    cfg = staged_config()
    cfg = cfg.replace(train=dataclasses.replace(cfg.train, steps=0))
    pools = tiny_pools(cfg)
    res = staged.train_staged(cfg, tmp_path, pools=pools, progress=False)
    assert res.results[0].status == "finished"
    # the dynamics stage hands on its lowest held-out loss's parameters
    dyn = serialize.load(tmp_path / "stages" / "dynamics" / "best.ckpt")[0]["params"]
    final = serialize.load(tmp_path / "checkpoint.ckpt")[0]["params"]
    for a, b in zip(jax.tree_util.tree_leaves(dyn["dynamics"]),
                    jax.tree_util.tree_leaves(final["dynamics"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=0)  # a copy: float32 rounding at most
    ev = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert ev[0]["kind"] == "eval" and np.isfinite(ev[0]["loss"])


def test_bad_staged_settings_name_the_field():
    with pytest.raises(ValueError, match=r"StagedConfig.ae_steps=0 is invalid"):
        StagedConfig(ae_steps=0)
    with pytest.raises(ValueError, match=r"TrainConfig.schedule='stagd' is invalid"):
        with_overrides(staged_config(), ["train.schedule=stagd"])
    with pytest.raises(ValueError, match=r"TrainConfig.steps=0 is invalid"):
        with_overrides(staged_config(), ["train.schedule=joint", "train.steps=0"])
    with pytest.raises(ValueError, match="needs 'staged'"):
        staged.train_staged(tiny_model_config(), "unused", progress=False)


def test_the_encoder_rest_prior_is_scale_free_and_counts_resting_steps_only():
    rng = np.random.default_rng(0)
    d = 3
    x = rng.normal(size=(5, 4, 2 * d)).astype(np.float32)
    rest = (rng.uniform(size=(5, 4)) < 0.6).astype(np.float32)
    w = rest[:, 1:] * rest[:, :-1]
    xe = x[..., d:].astype(np.float64)
    step = ((xe[:, 1:] - xe[:, :-1]) ** 2).mean(-1)
    var = xe.reshape(-1, d).var(0).mean()
    want = (w * step).sum() / w.sum() / var
    got = float(losses.latent_rest_term(x, rest, d))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    np.testing.assert_allclose(float(losses.latent_rest_term(10 * x, rest, d)), want, rtol=1e-4)
    assert float(losses.latent_rest_term(x, np.zeros_like(rest), d)) == 0.0
