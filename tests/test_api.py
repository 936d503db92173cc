"""The public API: shapes, jit / vmap / grad, errors, ODE failure, save/load round trip."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import contactjax as cj
from contactjax.config import Config, DataConfig, ModelConfig, ODEConfig, RenderConfig
from contactjax.model import model as model_lib
from contactjax.nn import serialize

K, HW, C, D = 3, 16, 4, 8


def _config(**model_changes) -> Config:
    return Config(
        render=RenderConfig(width=HW, height=HW),
        data=DataConfig(n_traj=2, n_frames=12, K=K, H=4),
        ode=ODEConfig(method="rk4", rk4_substeps=2),
        model=ModelConfig(latent_dim=D // 2, enc_channels=(4, 8), dec_channels=(8, 4),
                          mlp_width=16, mlp_depth=2, classifier_width=8, **model_changes),
    )


@pytest.fixture(scope="module")
def setup():
    cfg = _config()
    model = cj.init_model(jax.random.PRNGKey(0), cfg)
    rng = np.random.default_rng(0)
    frames = np.concatenate([rng.uniform(0, 1, (2, K, HW, HW, 3)),
                             rng.uniform(0.5, 1.2, (2, K, HW, HW, 1))], -1).astype(np.float32)
    controls = rng.uniform(-1, 1, (2, 5, 5)).astype(np.float32)
    ts = np.arange(6, dtype=np.float32) * 0.05
    return cfg, model, jnp.asarray(frames), jnp.asarray(controls), jnp.asarray(ts)


def test_model_is_a_pytree_with_static_spec(setup):
    _, model, *_ = setup
    leaves, treedef = jax.tree_util.tree_flatten(model)
    assert all(isinstance(x, jax.Array) for x in leaves)
    again = jax.tree_util.tree_unflatten(treedef, leaves)
    assert isinstance(again, cj.Model) and again.spec == model.spec
    hash(model.spec)  # static aux data must be hashable


def test_shapes_batched_and_unbatched(setup):
    _, model, frames, controls, ts = setup
    x = cj.encode(model, frames)
    assert x.shape == (2, D)
    np.testing.assert_allclose(cj.encode(model, frames[1]), x[1], rtol=1e-5, atol=1e-6)
    x_m, x_e = cj.split_state(model, x)
    assert x_m.shape == x_e.shape == (2, D // 2)
    dec = cj.decode(model, x)
    assert dec.mask_m.shape == dec.mask_e.shape == (2, HW, HW)
    assert dec.flow_m.shape == dec.flow_e.shape == (2, HW, HW, 2)
    assert float(jnp.min(dec.mask_m)) > 0 and float(jnp.max(dec.mask_m)) < 1
    assert cj.contact_probability(model, x).shape == (2,)
    pred = cj.predict(model, frames, controls, ts)
    assert pred.x.shape == (2, 6, D) and pred.contact.shape == (2, 6)
    assert pred.mask_e.shape == (2, 6, HW, HW) and pred.flow_m.shape == (2, 6, HW, HW, 2)
    assert int(pred.status) == 0
    np.testing.assert_allclose(pred.x[:, 0], x, rtol=1e-6)
    one = cj.predict(model, frames[0], controls[0], ts)
    assert one.x.shape == (6, D)


def test_rollout_matches_scipy_with_piecewise_constant_controls(setup):
    # Independent integrator: scipy's RK45 in float64, interval by interval, the vector field
    # evaluated through the model with u held on [ts[j], ts[j+1]).
    _, model, frames, controls, ts = setup
    x0 = cj.encode(model, frames)
    got = cj.rollout(model, x0, controls, ts).x
    spec = model.spec
    vf = jax.jit(lambda x, u: model_lib.vector_field(model.params, spec, x, u))
    for b in range(2):
        y = np.asarray(x0[b], np.float64)
        ys = [y]
        for j in range(len(ts) - 1):
            u = controls[b, j]
            sol = solve_ivp(lambda t, y, u=u: np.asarray(vf(jnp.asarray(y, jnp.float32), u),
                                                         np.float64),
                            (float(ts[j]), float(ts[j + 1])), y, rtol=1e-9, atol=1e-10)
            y = sol.y[:, -1]
            ys.append(y)
        np.testing.assert_allclose(got[b], np.stack(ys), rtol=1e-4, atol=1e-5)
    # the controls really matter
    other = cj.rollout(model, x0, -controls, ts).x
    assert float(jnp.max(jnp.abs(other[:, -1] - got[:, -1]))) > 1e-5


def test_jit_vmap_grad(setup):
    _, model, frames, controls, ts = setup
    eager = cj.predict(model, frames, controls, ts)
    jitted = jax.jit(cj.predict)(model, frames, controls, ts)
    np.testing.assert_allclose(jitted.x, eager.x, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jitted.mask_m, eager.mask_m, rtol=1e-5, atol=1e-6)
    vm = jax.vmap(cj.encode, in_axes=(None, 0))(model, frames)
    np.testing.assert_allclose(vm, cj.encode(model, frames), rtol=1e-5, atol=1e-6)
    vr = jax.vmap(lambda x0, u: cj.rollout(model, x0, u, ts).x)(eager.x[:, 0], controls)
    np.testing.assert_allclose(vr, eager.x, rtol=1e-4, atol=1e-5)

    def loss(m, u):
        p = cj.predict(m, frames, u, ts)
        return jnp.sum(p.x[:, -1] ** 2) + jnp.mean(p.contact)

    g_model, g_u = jax.jit(jax.grad(loss, argnums=(0, 1)))(model, controls)
    assert isinstance(g_model, cj.Model)
    for leaf in jax.tree_util.tree_leaves((g_model, g_u)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(jnp.sum(jnp.abs(g_u))) > 0
    enc_g = g_model.params["autoencoder"]["encoder"]["out"]["w"]
    assert float(jnp.sum(jnp.abs(enc_g))) > 0
    # directional derivative with respect to the controls (float32 central difference)
    v = jnp.asarray(np.random.default_rng(1).normal(size=controls.shape), jnp.float32)
    eps = 1e-2
    fd = (loss(model, controls + eps * v) - loss(model, controls - eps * v)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.vdot(g_u, v)), float(fd), rtol=2e-2, atol=1e-4)


def test_bad_inputs_raise_clear_errors(setup):
    _, model, frames, controls, ts = setup
    with pytest.raises(ValueError, match=r"wrong K \(frames per input\), 2 instead of 3"):
        cj.encode(model, frames[:, :2])
    with pytest.raises(ValueError, match=r"wrong C \(channels\), 3 instead of 4"):
        cj.encode(model, frames[..., :3])
    with pytest.raises(ValueError, match=r"wrong H \(image height\), 8 instead of 16"):
        cj.encode(model, frames[:, :, :8])
    with pytest.raises(ValueError, match=r"frames must have shape"):
        cj.encode(model, frames[0, 0])
    with pytest.raises(TypeError, match="frames must be a floating-point array.*uint8"):
        cj.encode(model, (np.asarray(frames) * 255).astype(np.uint8))
    with pytest.raises(TypeError, match="model must be a contactjax.Model"):
        cj.encode(model.params, frames)
    x0 = cj.encode(model, frames)
    with pytest.raises(ValueError, match="controls has 4 intervals but ts has 6 times"):
        cj.rollout(model, x0, controls[:, :4], ts)
    with pytest.raises(ValueError, match=r"controls must have shape \[B=2, N-1=5, 5\]"):
        cj.rollout(model, x0, controls[:1], ts)
    with pytest.raises(ValueError, match=r"x0 must have shape \[\.\.\., 8\]"):
        cj.rollout(model, x0[:, :5], controls, ts)
    with pytest.raises(ValueError, match=r"ts must have shape \[N\]"):
        cj.rollout(model, x0, controls, ts[:1])
    with pytest.raises(ValueError, match="ts must be strictly increasing"):
        cj.rollout(model, x0, controls, ts.at[2].set(1.0))
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 8\]"):
        cj.decode(model, x0[:, :4])
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 8\]"):
        cj.contact_probability(model, x0[:, :3])
    # the same checks run at trace time inside jit
    with pytest.raises(ValueError, match=r"wrong K \(frames per input\)"):
        jax.jit(cj.predict)(model, frames[:, :2], controls, ts)
    with pytest.raises(ValueError, match="controls has 4 intervals"):
        jax.jit(cj.rollout)(model, x0, controls[:, :4], ts)


def test_ode_failure_raises_outside_jit_and_is_status_inside(setup):
    # A vector field that returns inf: the solve fails with a non-finite state. (Same shapes
    # and spec as the fixture, so the compiled programs of the other tests are reused.)
    _, model, frames, controls, ts = setup
    params = jax.tree_util.tree_map(lambda a: a, model.params)
    out = params["dynamics"]["f_m"]["out"]
    params["dynamics"]["f_m"]["out"] = {**out, "b": jnp.full_like(out["b"], jnp.inf)}
    bad = cj.Model(params=params, spec=model.spec)
    x0 = cj.encode(bad, frames)
    with pytest.raises(cj.ODESolveError, match="latent ODE solve failed: .*status"):
        cj.rollout(bad, x0, controls, ts)
    with pytest.raises(cj.ODESolveError, match="latent ODE solve failed"):
        cj.predict(bad, frames, controls, ts)
    r = jax.jit(cj.predict)(bad, frames, controls, ts)
    assert int(r.status) != 0
    assert not np.all(np.isfinite(np.asarray(r.x[:, -1])))


def test_save_load_round_trip_and_train_state_layout(setup, tmp_path):
    cfg, model, frames, controls, ts = setup
    cj.save(model, tmp_path / "a", cfg)
    loaded = cj.load(tmp_path / "a")
    assert loaded.spec == model.spec
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(model),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    # The trainer's layout: a TrainState-like tree with "params" among other entries.
    run = tmp_path / "b"
    run.mkdir()
    (run / "config.json").write_text(cfg.to_json())
    serialize.save(run / "checkpoint.ckpt",
                   {"params": jax.tree_util.tree_map(np.asarray, model.params),
                    "opt_state": {"mu": np.zeros(3, np.float32)}, "step": np.int32(7)},
                   {"step": 7})
    loaded_b = cj.load(run)
    np.testing.assert_allclose(cj.encode(loaded_b, frames), cj.encode(model, frames))
    # mismatching config: another latent size
    other = dataclasses.replace(cfg.model, latent_dim=3)
    (run / "config.json").write_text(cfg.replace(model=other).to_json())
    with pytest.raises(ValueError, match=r"has shape .* the config's model expects"):
        cj.load(run)
    (run / "config.json").write_text(cfg.replace(
        model=dataclasses.replace(cfg.model, kind="blackbox")).to_json())
    with pytest.raises(ValueError, match=r"has no parameter params\['dynamics'\]\['f'\]"):
        cj.load(run)
    with pytest.raises(FileNotFoundError, match="missing is neither a run directory nor a "
                                                "shipped model"):
        cj.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="config.json does not exist"):
        cj.load(tmp_path / "empty")
    with pytest.raises(ValueError, match="config does not match model.spec"):
        cj.save(model, tmp_path / "c", cfg.replace(model=other))


def test_param_counts(setup):
    cfg, model, *_ = setup
    counts = cj.param_counts(model)
    assert counts == cj.param_counts(cfg)
    n = sum(int(np.size(a)) for a in jax.tree_util.tree_leaves(model.params))
    assert counts["total"] == n
    assert counts["total"] == counts["autoencoder"] + counts["residual_vector_field"]
