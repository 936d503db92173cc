"""Latent dynamics: the contact classifier ĉ, the gated residual model (eq. 11), the black box.

The latent state is x = [x_m, x_e], each of size d = ModelConfig.latent_dim, stored as one
vector [..., 2d] (x_m first). The control u has ModelConfig.control_dim entries.

Residual model (proposal eq. 11):
    dx_m/dt = f_m(x_m, u) + ĉ(x_m, x_e) r_m(x_m, x_e, u)
    dx_e/dt = f_e(x_e)    + ĉ(x_m, x_e) r_e(x_m, x_e, u)
with f_m, f_e, r_m, r_e and ĉ's logit each an MLP of `mlp_depth` hidden layers (`mlp_width`
wide; the classifier `classifier_width` wide), ĉ = sigmoid(logit). Arguments are concatenated
in the order written.

Black-box baseline (eq. 17 without structure): dx/dt = f(x, u), one MLP of `mlp_depth` hidden
layers whose width (`blackbox_width`, or automatically when 0) is chosen so that its parameter
count matches the residual model's vector field *including the classifier* (f_m + f_e + r_m +
r_e + ĉ): the two vector fields have the same capacity. The black-box model still owns a
classifier head of the same architecture, trained by L^c and served by `contact_probability`,
but unused by its vector field, so the encoder receives the same supervision in both models and
only the vector field differs. `param_counts` reports every count.

Design decisions:
- Activations are tanh in every dynamics MLP and in the classifier: a smooth vector field (C^inf
  in x) keeps an adaptive Runge-Kutta solver's error estimates meaningful (ReLU kinks force tiny
  steps), and bounded features keep early rollouts from blowing up. The last layer of each
  vector-field MLP is initialised 10x smaller than LeCun-normal so the untrained dynamics are
  slow and the first rollouts are cheap and stable.
- Gradient of L^d through the gate (ModelConfig.gate_grad): "full" (the proposal: everything is
  trained jointly, so L^d also moves the classifier and, through ĉ's dependence on x, the encoder)
  or "stop" (stop_gradient on ĉ inside the vector field: the rollout treats ĉ(x(t)) as a given
  gate, so the classifier is trained by L^c alone and cannot be bent into a second dynamics
  network; the gradients of L^d are then exactly those of the rollout with ĉ frozen along the
  path, which is consistent for every adjoint mode). Default "full": on a toy with known
  latents, letting L^d shape the gate lowered the error where the gate matters, in contact
  (experiments/RESULTS.md, "gate gradient toy").
- Hard gating 1{ĉ > 0.5} (the `hard_gate` argument) is an evaluation ablation: it makes the
  vector field discontinuous (the proposal's eq. 10), has zero gradient with respect to the
  classifier, and made the soft-trained toy's rollouts worse, not better.
- The residual field's MLPs are evaluated as ONE stacked MLP (`pack` / `packed_field`; the
  parameters keep their per-MLP layout): each reads its inputs from [x_m, x_e, u] through a
  first-layer weight that is zero on the entries it does not see, and the layers after the first
  are batched matmuls over the MLPs (the classifier joins them when classifier_width ==
  mlp_width, its 1 output padded with zero columns). Same maths, but 3 matmul kernels per
  evaluation instead of 15: inside the ODE solver these tiny matmuls are launch-bound
  (experiments/RESULTS.md). `rollout` packs once per solve, outside the solver's loop.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PRNGKey, PyTree
from contactjax.config import ModelConfig
from contactjax.nn import layers as nnl

# ------------------------------------------------------------------------------- MLP helpers


def mlp_param_count(n_in: int, width: int, depth: int, n_out: int) -> int:
    """Weights and biases of an MLP with `depth` hidden layers of `width`."""
    sizes = [n_in] + [width] * depth + [n_out]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def _mlp(width: int, depth: int, n_out: int) -> nnl.Layer:
    return nnl.MLP(n_out, width, depth, activation="tanh", w_init=nnl.lecun_normal)


def init_mlp(key: PRNGKey, n_in: int, width: int, depth: int, n_out: int,
             out_scale: float = 1.0) -> PyTree:
    """Params of a tanh `nn.layers.MLP` (LeCun-normal weights, LeCun et al. 1998; zero biases):
    {"dense0": {"w", "b"}, "tanh0": {}, ..., "out": {"w", "b"}}; the output layer's weights are
    multiplied by `out_scale`."""
    _, params = _mlp(width, depth, n_out).init(key, (-1, n_in))
    params["out"] = {**params["out"], "w": params["out"]["w"] * out_scale}
    return params


def apply_mlp(params: PyTree, x: Array, width: int, depth: int, n_out: int) -> Array:
    """The tanh MLP on the last axis of x: [..., n_in] -> [..., n_out] (linear output)."""
    return _mlp(width, depth, n_out).apply(params, x)


# ------------------------------------------------------------------------------- sizes

_VF_OUT_SCALE = 0.1


def _residual_sizes(cfg: ModelConfig) -> dict[str, tuple[int, int]]:
    """(n_in, n_out) of every residual-model MLP."""
    d, nu = cfg.latent_dim, cfg.control_dim
    return {"f_m": (d + nu, d), "f_e": (d, d), "r_m": (2 * d + nu, d), "r_e": (2 * d + nu, d)}


def classifier_param_count(cfg: ModelConfig) -> int:
    """Parameters of the contact classifier ĉ (2d -> classifier_width x mlp_depth -> 1)."""
    return mlp_param_count(2 * cfg.latent_dim, cfg.classifier_width, cfg.mlp_depth, 1)


def residual_param_count(cfg: ModelConfig) -> int:
    """Parameters of the residual vector field f_m + f_e + r_m + r_e + ĉ."""
    n = sum(mlp_param_count(a, cfg.mlp_width, cfg.mlp_depth, b)
            for a, b in _residual_sizes(cfg).values())
    return n + classifier_param_count(cfg)


def blackbox_width(cfg: ModelConfig) -> int:
    """Hidden width of the black-box f: cfg.blackbox_width, or (when 0) the width whose
    parameter count is closest to `residual_param_count(cfg)`."""
    if cfg.blackbox_width > 0:
        return cfg.blackbox_width
    n_in, n_out, L = 2 * cfg.latent_dim + cfg.control_dim, 2 * cfg.latent_dim, cfg.mlp_depth
    target = residual_param_count(cfg)
    # count(W) = (L-1) W^2 + (n_in + n_out + L) W + n_out; solve count(W) = target for W.
    a, b, c = L - 1, n_in + n_out + L, n_out - target
    w = -c / b if a == 0 else (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    cands = {max(1, math.floor(w)), max(1, math.ceil(w))}
    return min(cands, key=lambda k: (abs(mlp_param_count(n_in, k, L, n_out) - target), k))


def param_counts(cfg: ModelConfig) -> dict[str, int]:
    """Parameter counts of the dynamics: residual vector field (incl. classifier), black box.

    Returns:
      {"classifier", "residual_vector_field" (f_m+f_e+r_m+r_e+ĉ), "blackbox_vector_field" (f),
       "blackbox_width"}.
    """
    n_in, n_out = 2 * cfg.latent_dim + cfg.control_dim, 2 * cfg.latent_dim
    w = blackbox_width(cfg)
    return {
        "classifier": classifier_param_count(cfg),
        "residual_vector_field": residual_param_count(cfg),
        "blackbox_vector_field": mlp_param_count(n_in, w, cfg.mlp_depth, n_out),
        "blackbox_width": w,
    }


# ------------------------------------------------------------------------------- init / apply


def init_dynamics(key: PRNGKey, cfg: ModelConfig) -> PyTree:
    """Parameters of the classifier and of the vector field of kind cfg.kind.

    Returns:
      residual: {"classifier", "f_m", "f_e", "r_m", "r_e"}; blackbox: {"classifier", "f"}.
    """
    d = cfg.latent_dim
    k_cls, k_dyn = jax.random.split(key)
    params = {"classifier": init_mlp(k_cls, 2 * d, cfg.classifier_width, cfg.mlp_depth, 1)}
    if cfg.kind == "residual":
        sizes = _residual_sizes(cfg)
        for k, (name, (a, b)) in zip(jax.random.split(k_dyn, len(sizes)), sizes.items(),
                                     strict=True):
            params[name] = init_mlp(k, a, cfg.mlp_width, cfg.mlp_depth, b, _VF_OUT_SCALE)
    else:
        params["f"] = init_mlp(k_dyn, 2 * d + cfg.control_dim, blackbox_width(cfg),
                               cfg.mlp_depth, 2 * d, _VF_OUT_SCALE)
    return params


def contact_logits(params: PyTree, cfg: ModelConfig, x: Array) -> Array:
    """Logit of ĉ(x_m, x_e).

    Args:
      params: `init_dynamics` params (only "classifier" is used).
      x: [..., 2d] latent [x_m, x_e].

    Returns:
      [...] float logits; ĉ = sigmoid(logits).
    """
    return apply_mlp(params["classifier"], x, cfg.classifier_width, cfg.mlp_depth, 1)[..., 0]


_VF_NAMES = ("f_m", "f_e", "r_m", "r_e")


def _input_index(cfg: ModelConfig, name: str) -> np.ndarray:
    """Positions in [x_m, x_e, u] of an MLP's inputs, in the order it reads them."""
    d, nu = cfg.latent_dim, cfg.control_dim
    x_m, x_e, u = np.arange(d), np.arange(d, 2 * d), np.arange(2 * d, 2 * d + nu)
    return {"f_m": np.concatenate([x_m, u]), "f_e": x_e, "r_m": np.arange(2 * d + nu),
            "r_e": np.arange(2 * d + nu), "classifier": np.arange(2 * d)}[name]


def _packs_classifier(cfg: ModelConfig) -> bool:
    return cfg.classifier_width == cfg.mlp_width


def pack(params: PyTree, cfg: ModelConfig) -> PyTree:
    """The vector field's parameters as one stacked MLP (residual kind; black box: unchanged).

    Differentiable (gradients flow back to `params`' per-MLP layout).

    Returns, for the residual kind with K stacked MLPs (f_m, f_e, r_m, r_e and, when
    classifier_width == mlp_width, the classifier) and L = mlp_depth:
      {"w0": [2d + nu, K, W], "b0": [K, W], "w": L arrays [K, a, b], "b": L arrays [K, b],
       "classifier": the classifier's own params, only when it is not stacked}, with W =
      mlp_width; the last layer's outputs are padded to d (the classifier's logit is column 0).
    """
    if cfg.kind != "residual":
        return params
    d, nu = cfg.latent_dim, cfg.control_dim
    names = _VF_NAMES + (("classifier",) if _packs_classifier(cfg) else ())
    layers = [f"dense{i}" for i in range(cfg.mlp_depth)] + ["out"]

    def weights(name, layer):
        w, b = params[name][layer]["w"], params[name][layer]["b"]
        if layer == "out" and w.shape[1] < d:  # the classifier's logit, padded with zeros
            w = jnp.pad(w, ((0, 0), (0, d - w.shape[1])))
            b = jnp.pad(b, (0, d - b.shape[0]))
        return w, b

    first = [weights(n, layers[0]) for n in names]
    w0 = jnp.stack([jnp.zeros((2 * d + nu, w.shape[1]), w.dtype).at[_input_index(cfg, n)].set(w)
                    for n, (w, _) in zip(names, first, strict=True)], axis=1)
    rest = [[weights(n, layer) for n in names] for layer in layers[1:]]
    out = {"w0": w0, "b0": jnp.stack([b for _, b in first]),
           "w": [jnp.stack([w for w, _ in ws]) for ws in rest],
           "b": [jnp.stack([b for _, b in ws]) for ws in rest]}
    if not _packs_classifier(cfg):
        out["classifier"] = params["classifier"]
    return out


def _apply_packed(packed: PyTree, xu: Array) -> Array:
    """The stacked tanh MLP: [..., 2d + nu] -> [K, ..., d]."""
    lead = tuple(range(1, xu.ndim))  # the batch axes between K and the features
    h = jnp.einsum("...i,ikn->k...n", xu, packed["w0"]) + jnp.expand_dims(packed["b0"], lead)
    for w, b in zip(packed["w"], packed["b"], strict=True):
        h = jnp.einsum("k...a,kab->k...b", jnp.tanh(h), w) + jnp.expand_dims(b, lead)
    return h


def packed_field(packed: PyTree, cfg: ModelConfig, x: Array, u: Array,
                 hard_gate: bool = False) -> Array:
    """`vector_field` from `pack(params, cfg)`: the same values, fewer kernels."""
    d = cfg.latent_dim
    lead = jnp.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    x = jnp.broadcast_to(x, lead + x.shape[-1:])
    u = jnp.broadcast_to(u, lead + u.shape[-1:]).astype(x.dtype)
    xu = jnp.concatenate([x, u], axis=-1)
    if cfg.kind == "blackbox":
        return apply_mlp(packed["f"], xu, blackbox_width(cfg), cfg.mlp_depth, 2 * d)
    o = _apply_packed(packed, xu)  # [K, ..., d]: f_m, f_e, r_m, r_e (, classifier)
    logit = (o[4, ..., :1] if _packs_classifier(cfg)
             else contact_logits(packed, cfg, x)[..., None])
    if hard_gate:
        c = (logit > 0.0).astype(x.dtype)  # 1{sigmoid(logit) > 0.5}
    else:
        c = jax.nn.sigmoid(logit)
        if cfg.gate_grad == "stop":
            c = jax.lax.stop_gradient(c)
    return jnp.concatenate([o[0] + c * o[2], o[1] + c * o[3]], axis=-1)


def vector_field(params: PyTree, cfg: ModelConfig, x: Array, u: Array,
                 hard_gate: bool = False) -> Array:
    """dx/dt of the latent dynamics (eq. 11 for kind "residual", eq. 17's f for "blackbox").

    Args:
      params: `init_dynamics(key, cfg)` params.
      cfg: the model config (kind, gate_grad).
      x: [..., 2d] latent [x_m, x_e].
      u: [..., control_dim] control (broadcast against x's leading axes).
      hard_gate: gate with 1{ĉ > 0.5} instead of ĉ (an evaluation ablation).

    Returns:
      [..., 2d] time derivative.
    """
    return packed_field(pack(params, cfg), cfg, x, u, hard_gate)


__all__ = [
    "apply_mlp", "blackbox_width", "classifier_param_count", "contact_logits", "init_dynamics",
    "init_mlp", "mlp_param_count", "pack", "packed_field", "param_counts",
    "residual_param_count", "vector_field",
]
