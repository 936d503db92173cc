"""The model's rollout with ODEConfig.stepping="fixed": against today's adaptive solve at
rtol 1e-4 and a float64 reference at rtol 1e-10, values and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from contactjax.config import ModelConfig, ODEConfig
from contactjax.model import dynamics
from contactjax.model import model as model_lib

CFG = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                  mlp_depth=2, classifier_width=16)
N, B, DT = 11, 3, 0.2


def _spec(**ode):
    return model_lib.ModelSpec(model=CFG, ode=ODEConfig(**ode), K=3, height=8, width=8,
                               channels=("rgb", "depth"))


def _inputs():
    """Dynamics 30x faster than at init (the last layers scaled up) and intervals of 0.2 s, so
    the adaptive solve's steps differ from one per interval (its first interval takes two);
    x0 [B, 2d], u [B, N-1, control_dim], ts [N]."""
    p = dynamics.init_dynamics(jax.random.PRNGKey(0), CFG)
    for name in ("f_m", "f_e", "r_m", "r_e"):
        p[name]["out"] = {**p[name]["out"], "w": p[name]["out"]["w"] * 30.0}
    rng = np.random.default_rng(2)
    x0 = rng.normal(size=(B, 2 * CFG.latent_dim))
    u = rng.uniform(-1, 1, size=(B, N - 1, CFG.control_dim))
    return {"dynamics": p}, x0, u, np.arange(N) * DT


def _loss_and_grad(spec, params, x0, u, ts):
    wts = jnp.arange(1.0, N + 1)[None, :, None]

    def loss(args):
        r = model_lib.rollout(args[0], spec, args[1], args[2], jnp.asarray(ts))
        return jnp.sum(wts * r.x ** 2), r

    return jax.jit(jax.value_and_grad(loss, has_aux=True))((params, x0, u))


def _rel(a, b):
    fa = np.concatenate([np.ravel(x) for x in jax.tree.leaves(a)])
    fb = np.concatenate([np.ravel(x) for x in jax.tree.leaves(b)])
    return np.linalg.norm(fa - fb) / np.linalg.norm(fb)


@pytest.fixture(scope="module")
def solves():
    """{name: ((loss, Rollout), grads)} in float64."""
    out = {}
    with enable_x64():
        params, x0, u, ts = _inputs()
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        args = (params, jnp.asarray(x0), jnp.asarray(u), ts)
        out["ref"] = _loss_and_grad(_spec(rtol=1e-10, atol=1e-10, max_steps=4096), *args)
        out["adaptive"] = _loss_and_grad(_spec(), *args)
        for n in (1, 2):
            out[f"fixed{n}"] = _loss_and_grad(
                _spec(stepping="fixed", steps_per_interval=n, fixed_fallback=False), *args)
    return out


def test_fixed_rollout_against_the_adaptive_solve_and_a_float64_reference(solves):
    (_, ref), g_ref = solves["ref"]
    (_, ada), g_ada = solves["adaptive"]
    assert int(ada.status) == 0
    for n in (1, 2):
        (_, fx), g_fx = solves[f"fixed{n}"]
        assert int(fx.status) == 0 and float(fx.max_error) <= 1.0
        assert int(fx.num_steps) == n * (N - 1)
        scale = float(np.max(np.abs(ref.x)))
        # within the tolerance (rtol 1e-4) of the reference, as the adaptive solve is
        assert np.max(np.abs(fx.x - ref.x)) < 1e-4 * scale
        assert np.max(np.abs(fx.x - ada.x)) < 1e-4 * scale
        assert _rel(g_fx, g_ref) < 1e-4 and _rel(g_fx, g_ada) < 1e-4
    # halving the steps brings the rollout ~2^5 closer to the reference
    e1 = np.max(np.abs(solves["fixed1"][0][1].x - ref.x))
    e2 = np.max(np.abs(solves["fixed2"][0][1].x - ref.x))
    assert e2 < e1 / 12


def test_fixed_rollout_in_float32_is_close_to_the_reference(solves):
    params, x0, u, ts = _inputs()
    (_, r32), g32 = _loss_and_grad(_spec(stepping="fixed"), params, jnp.asarray(x0, jnp.float32),
                                   jnp.asarray(u, jnp.float32), ts.astype(np.float32))
    (_, ref), g_ref = solves["ref"]
    assert r32.x.dtype == jnp.float32 and int(r32.status) == 0
    ref_x = np.asarray(ref.x)  # float64, compared in numpy (x64 is off here)
    assert np.max(np.abs(np.asarray(r32.x, np.float64) - ref_x)) < 1e-3 * np.max(np.abs(ref_x))
    assert _rel(g32, g_ref) < 3e-3


def test_public_rollout_raises_when_the_fixed_solve_exceeds_its_tolerance():
    """Outside jit a flagged fixed solve raises with its advice; inside jit it is a status;
    with the fallback the same call succeeds (redone adaptively)."""
    import contactjax as cj
    from contactjax import ode

    params, x0, u, ts = _inputs()
    for name in ("f_m", "f_e"):  # dynamics far too fast for one step per 0.2 s
        out = params["dynamics"][name]["out"]
        params["dynamics"][name]["out"] = {**out, "w": out["w"] * 30.0}
    x0, u, ts = (jnp.asarray(a, jnp.float32) for a in (x0, u, ts))
    flagged = cj.Model(params=params, spec=_spec(stepping="fixed", fixed_fallback=False))
    with pytest.raises(ode.ODESolveError, match="exceeded the tolerance.*steps_per_interval"):
        cj.rollout(flagged, x0, u, ts)
    r = jax.jit(cj.rollout)(flagged, x0, u, ts)
    assert int(r.status) == ode.TOLERANCE_EXCEEDED and np.all(np.isfinite(np.asarray(r.x)))
    redone = cj.rollout(cj.Model(params=params, spec=_spec(stepping="fixed")), x0, u, ts)
    assert int(redone.status) == ode.SUCCESS and int(redone.num_steps) > N - 1
