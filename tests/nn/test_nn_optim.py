"""Adam / AdamW against a float64 numpy implementation of the published update, schedules,
clipping, the decay mask, the non-finite guard, convergence, vmap over learning rates, jit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.nn import layers as L
from contactjax.nn import optim as O

RNG = np.random.default_rng(0)
STEPS = 100


def _params0():
    return {"layer": {"w": RNG.normal(size=(3, 4)).astype(np.float32),
                      "b": RNG.normal(size=(4,)).astype(np.float32)},
            "norm": {"scale": np.ones(4, np.float32)}}


PARAMS0 = _params0()
GRADS = {"layer": {"w": RNG.normal(size=(STEPS, 3, 4)), "b": RNG.normal(size=(STEPS, 4))},
         "norm": {"scale": RNG.normal(size=(STEPS, 4))}}


def _cosine_ref(step, warmup, total, final):
    """Warm-up + cosine written out from the definition (Loshchilov & Hutter 2017)."""
    if step < warmup:
        return step / warmup
    p = min((step - warmup) / (total - warmup), 1.0)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * p))


def ref_adamw(lr, b1, b2, eps, wd, clip, factor, decay):
    """Kingma & Ba 2015 Alg. 1 with Loshchilov & Hutter 2019 decoupled decay, in float64."""
    p = {k: np.asarray(v, np.float64) for k, v in _flat(PARAMS0).items()}
    g_seq = _flat(GRADS)
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    for t in range(1, STEPS + 1):
        g = {k: g_seq[k][t - 1] for k in p}
        norm = math.sqrt(sum(float((x ** 2).sum()) for x in g.values()))
        if clip is not None and norm > clip:
            g = {k: x * clip / norm for k, x in g.items()}
        lr_t = lr * factor(t - 1)
        for k in p:
            m[k] = b1 * m[k] + (1 - b1) * g[k]
            v[k] = b2 * v[k] + (1 - b2) * g[k] ** 2
            m_hat, v_hat = m[k] / (1 - b1 ** t), v[k] / (1 - b2 ** t)
            p[k] = p[k] - lr_t * (m_hat / (np.sqrt(v_hat) + eps) + (wd * p[k] if decay[k] else 0))
    return p


def _flat(tree):
    return {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(tree)}


def _run(opt):
    """Our optimizer over the same gradient sequence, in one jitted scan (float32)."""

    @jax.jit
    def run(params, grads):
        def body(carry, g):
            p, s = carry
            p, s, info = opt.update(g, s, p)
            return (p, s), info.lr

        (p, s), lrs = jax.lax.scan(body, (params, opt.init(params)), grads)
        return p, s, lrs

    grads = jax.tree_util.tree_map(lambda g: jnp.asarray(g, jnp.float32), GRADS)
    return run(jax.tree_util.tree_map(jnp.asarray, PARAMS0), grads)


@pytest.mark.parametrize("kind", ["adam", "adamw"])
def test_matches_float64_reference_over_100_steps(kind):
    if kind == "adam":
        opt = O.adam(3e-2, b1=0.8, b2=0.99, eps=1e-6)
        ref = ref_adamw(3e-2, 0.8, 0.99, 1e-6, 0.0, None, lambda s: 1.0,
                        {k: False for k in _flat(PARAMS0)})
    else:
        opt = O.adamw(5e-2, weight_decay=0.1, clip_norm=3.5,
                      schedule=O.warmup_cosine(10, 80, final_fraction=0.1))
        decay = {"['layer']['w']": True, "['layer']['b']": False, "['norm']['scale']": False}
        ref = ref_adamw(5e-2, 0.9, 0.999, 1e-8, 0.1, 3.5,
                        lambda s: _cosine_ref(s, 10, 80, 0.1), decay)
    p, state, _ = _run(opt)
    assert int(state.step) == STEPS and int(state.n_skipped) == 0
    for k, v in _flat(p).items():
        np.testing.assert_allclose(v, ref[k], rtol=2e-5, atol=2e-5, err_msg=k)
    moved = max(np.abs(ref[k] - np.asarray(v)).max() for k, v in _flat(PARAMS0).items())
    assert moved > 0.1  # the comparison is not trivially between two unchanged trees


def test_schedules_are_exact():
    steps = jnp.arange(0, 130)
    lr = 0.3
    wc = O.warmup_cosine(20, 100, final_fraction=0.05)
    got = np.asarray(jax.vmap(lambda s: wc(s, lr))(steps))
    ref = [lr * _cosine_ref(s, 20, 100, 0.05) for s in range(130)]
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-8)
    nowarm = np.asarray(jax.vmap(lambda s: O.warmup_cosine(0, 50)(s, lr))(steps))
    np.testing.assert_allclose(nowarm, [lr * _cosine_ref(s, 0, 50, 0.0) if s else lr
                                        for s in range(130)], rtol=1e-6, atol=1e-8)
    ex = np.asarray(jax.vmap(lambda s: O.exponential(0.5, 10)(s, lr))(steps))
    np.testing.assert_allclose(ex, [lr * 0.5 ** (s / 10) for s in range(130)], rtol=1e-6)
    st = np.asarray(jax.vmap(lambda s: O.exponential(0.5, 10, staircase=True)(s, lr))(steps))
    np.testing.assert_allclose(st, [lr * 0.5 ** (s // 10) for s in range(130)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(O.constant()(jnp.int32(7), lr)), lr, rtol=1e-7)


def test_clipping_is_exact():
    tree = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([[4.0]])}
    clipped, norm = O.clip_by_global_norm(tree, 1.0)
    assert float(norm) == 5.0
    np.testing.assert_allclose(clipped["a"], [0.6, 0.0], rtol=1e-7)
    np.testing.assert_allclose(clipped["b"], [[0.8]], rtol=1e-7)
    for c in (5.0, 10.0, math.inf):
        same, _ = O.clip_by_global_norm(tree, c)
        np.testing.assert_array_equal(same["a"], tree["a"])
    zero, n0 = O.clip_by_global_norm({"a": jnp.zeros(3)}, 1.0)
    assert float(n0) == 0.0 and not np.isnan(np.asarray(zero["a"])).any()


def test_decay_mask_default_and_exact_effect():
    params = {"dense": {"w": jnp.full((2, 3), 2.0), "b": jnp.full((3,), 2.0)},
              "gn": {"scale": jnp.full((3,), 2.0), "bias": jnp.full((3,), 2.0)},
              "conv": {"w": jnp.full((3, 3, 1, 2), 2.0)}, "vec": jnp.full((4,), 2.0)}
    mask = O.default_decay_mask(params)
    assert mask == {"dense": {"w": True, "b": False}, "gn": {"scale": False, "bias": False},
                    "conv": {"w": True}, "vec": False}
    lr, wd = 0.1, 0.3
    opt = O.adamw(lr, weight_decay=wd)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    new, _, _ = jax.jit(opt.update)(zeros, opt.init(params), params)
    decayed = np.float32(2.0) - np.float32(lr) * (np.float32(wd) * np.float32(2.0))
    for path, leaf in _flat(new).items():
        expect = decayed if path in ("['dense']['w']", "['conv']['w']") else 2.0
        np.testing.assert_allclose(leaf, expect, rtol=1e-7, err_msg=path)
    custom = O.adamw(lr, weight_decay=wd, mask=lambda p: jax.tree_util.tree_map(lambda _: True, p))
    new, _, _ = jax.jit(custom.update)(zeros, custom.init(params), params)
    np.testing.assert_allclose(new["gn"]["bias"], decayed, rtol=1e-7)


def test_nonfinite_gradient_is_skipped_and_counted():
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(2)}
    opt = O.adamw(0.1, clip_norm=1.0)
    update = jax.jit(opt.update)
    good = {"w": jnp.full((2, 2), 0.5), "b": jnp.ones(2)}
    # from a state with non-zero moments, so "unchanged" is not just "still zero"
    params, s0, _ = update({"w": jnp.full((2, 2), -0.3), "b": jnp.full(2, 0.2)},
                           opt.init(params), params)
    for bad_value in (jnp.nan, jnp.inf):
        bad = {"w": jnp.ones((2, 2)).at[0, 1].set(bad_value), "b": jnp.ones(2)}
        p1, s1, info = update(bad, s0, params)
        assert bool(info.skipped) and int(s1.n_skipped) == 1 and int(s1.step) == 1
        for a, b in zip(jax.tree_util.tree_leaves((p1, s1.mu, s1.nu)),
                        jax.tree_util.tree_leaves((params, s0.mu, s0.nu)), strict=True):
            np.testing.assert_array_equal(a, b)
        p2, s2, _ = update(good, s1, p1)
        p_ref, s_ref, _ = update(good, s0, params)
        np.testing.assert_array_equal(p2["w"], p_ref["w"])
        assert int(s2.step) == 2 and int(s2.n_skipped) == 1
    unguarded = O.adamw(0.1, skip_nonfinite=False)
    p3, s3, _ = unguarded.update(bad, unguarded.init(params), params)
    assert np.isnan(np.asarray(p3["w"])).any() and int(s3.step) == 1


def _quadratic():
    q, _ = np.linalg.qr(RNG.normal(size=(5, 5)))
    a = jnp.asarray(q @ np.diag(np.linspace(1, 10, 5)) @ q.T, jnp.float32)
    c = jnp.asarray(RNG.normal(size=5), jnp.float32)
    return a, c


A, C = _quadratic()


def _train_quadratic(opt, steps, lr):
    """Minimises 0.5 (x - c)^T A (x - c) from 0; returns final x."""

    def loss(p):
        d = p["x"] - C
        return 0.5 * d @ A @ d

    params = {"x": jnp.zeros(5)}
    state = opt.init(params, lr=lr)

    def body(carry, _):
        p, s = carry
        p, s, _ = opt.update(jax.grad(loss)(p), s, p)
        return (p, s), None

    (p, _), _ = jax.lax.scan(body, (params, state), None, length=steps)
    return p["x"]


def test_converges_on_convex_quadratic():
    opt = O.adam(0.1, schedule=O.warmup_cosine(10, 600))
    x = jax.jit(lambda lr: _train_quadratic(opt, 600, lr))(0.1)
    np.testing.assert_allclose(x, C, atol=1e-3)


def test_vmap_over_four_learning_rates_equals_separate_runs():
    opt = O.adamw(1e-2, weight_decay=0.0, clip_norm=2.0, schedule=O.warmup_cosine(3, 40))
    lrs = jnp.array([1e-3, 1e-2, 3e-2, 1e-1])
    batched = jax.jit(jax.vmap(lambda lr: _train_quadratic(opt, 40, lr)))(lrs)
    single = jax.jit(lambda lr: _train_quadratic(opt, 40, lr))
    for i, lr in enumerate(lrs):
        np.testing.assert_allclose(batched[i], single(lr), rtol=1e-6, atol=1e-7)
    assert float(jnp.abs(batched[0] - batched[3]).max()) > 1e-2  # the runs really differ
    states = jax.vmap(lambda lr: opt.init({"x": jnp.zeros(5)}, lr=lr))(lrs)
    assert states.hparams.lr.shape == (4,) and states.mu["x"].shape == (4, 5)


def test_jit_equals_no_jit():
    params = jax.tree_util.tree_map(jnp.asarray, PARAMS0)
    opt = O.adamw(0.05, weight_decay=0.1, clip_norm=2.0, schedule=O.warmup_cosine(1, 5))
    p_e, s_e = params, opt.init(params)
    p_j, s_j = params, opt.init(params)
    update = jax.jit(opt.update)
    for t in range(3):
        g = jax.tree_util.tree_map(lambda x, t=t: jnp.asarray(x[t], jnp.float32), GRADS)
        p_e, s_e, _ = opt.update(g, s_e, p_e)
        p_j, s_j, _ = update(g, s_j, p_j)
    for a, b in zip(jax.tree_util.tree_leaves((p_e, s_e)), jax.tree_util.tree_leaves((p_j, s_j)),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_fits_small_mlp_regression():
    x = jnp.linspace(-2, 2, 64)[:, None]
    y = jnp.sin(2 * x)
    net = L.MLP(1, 32, 2, activation="tanh")
    _, params = net.init(jax.random.key(0), (-1, 1))
    opt = O.adamw(1e-2, weight_decay=1e-4, schedule=O.warmup_cosine(20, 500))

    def loss(p):
        return jnp.mean((net.apply(p, x) - y) ** 2)

    @jax.jit
    def train(params):
        def body(carry, _):
            p, s = carry
            p, s, _ = opt.update(jax.grad(loss)(p), s, p)
            return (p, s), None

        (p, s), _ = jax.lax.scan(body, (params, opt.init(params)), None, length=500)
        return loss(params), loss(p)

    before, after = train(params)
    assert float(before) > 0.1 and float(after) < 2e-3


def test_optimizer_errors():
    with pytest.raises(ValueError, match="lr"):
        O.adamw(-1.0)
    with pytest.raises(ValueError, match="b1"):
        O.adamw(b1=1.0)
    with pytest.raises(ValueError, match="eps"):
        O.adam(eps=0.0)
    with pytest.raises(ValueError, match="clip_norm"):
        O.adamw(clip_norm=0.0)
    with pytest.raises(ValueError, match="weight_decay"):
        O.adamw(weight_decay=float("nan"))
    with pytest.raises(TypeError, match="schedule"):
        O.adamw(schedule=0.1)
    opt = O.adamw()
    with pytest.raises(ValueError, match="unknown hyper-parameters"):
        opt.init({"w": jnp.ones(2)}, learning_rate=0.1)
    with pytest.raises(ValueError, match="lr"):
        opt.init({"w": jnp.ones(2)}, lr=jnp.array([0.1, -0.1]))
    with pytest.raises(ValueError, match="total_steps"):
        O.warmup_cosine(10, 10)
    with pytest.raises(ValueError, match="final_fraction"):
        O.warmup_cosine(1, 10, final_fraction=2.0)
    with pytest.raises(ValueError, match="decay_rate"):
        O.exponential(0.0, 10)
    with pytest.raises(ValueError, match="transition_steps"):
        O.exponential(0.5, 0)
    bad_mask = O.adamw(mask={"other": True})
    p = {"w": jnp.ones(2)}
    with pytest.raises(ValueError, match="mask must have the structure"):
        bad_mask.update(p, bad_mask.init(p), p)
