"""The whole model as pure functions of (params, spec): encode, decode, classify, roll out.

`ModelSpec` is the static description (hashable: a jit static argument or pytree aux data): the
ModelConfig, the ODEConfig of the latent solver, and the input geometry (K frames of Hh x Wh with
RenderConfig.channels). Params are one nested dict:

    {"autoencoder": {"encoder": ..., "decoder": ...},
     "dynamics": {"classifier": ..., "f_m", "f_e", "r_m", "r_e"}   (kind "residual")
                 {"classifier": ..., "f"}                            (kind "blackbox")}

Rollout (eq. 18): the latent ODE dx/dt = f(x, u) is integrated with `contactjax.ode.
solve_controls`, which holds u_j constant on [ts[j], ts[j+1]) and restarts the solver at every
control switch (no Runge-Kutta step straddles a discontinuity of u). ODEConfig.stepping="fixed"
takes ODEConfig.steps_per_interval steps per control interval in one scan instead of the
adaptive while loop, its error estimate checked (and, with fixed_fallback, redone adaptively
when it exceeds the tolerance). A batch x0: [B, D] is
integrated as one system (one shared adaptive step size; JAX-native, cheapest on an accelerator,
shared/GPU.md); vmap over `rollout` for per-sample steps.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax import ode
from contactjax._types import Array, PRNGKey, PyTree
from contactjax.config import Config, ModelConfig, ODEConfig
from contactjax.model import autoencoder, dynamics


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Static description of a model (hashable).

    Fields:
      model: the ModelConfig.
      ode: the ODEConfig of the latent rollout.
      K: frames per encoder input (DataConfig.K).
      height, width: image size (RenderConfig.height, .width).
      channels: RenderConfig.channels ("rgb" = 3 channels, "depth" = 1).
    """

    model: ModelConfig
    ode: ODEConfig
    K: int
    height: int
    width: int
    channels: tuple[str, ...]

    @classmethod
    def from_config(cls, cfg: Config) -> ModelSpec:
        """The spec of a run's Config."""
        return cls(model=cfg.model, ode=cfg.ode, K=cfg.data.K, height=cfg.render.height,
                   width=cfg.render.width, channels=tuple(cfg.render.channels))

    @property
    def n_channels(self) -> int:
        return autoencoder.channel_count(self.channels)

    @property
    def frame_shape(self) -> tuple[int, int, int, int]:
        """(K, Hh, Wh, C) of one encoder input."""
        return (self.K, self.height, self.width, self.n_channels)

    @property
    def latent_dim(self) -> int:
        """Size of each of x_m and x_e."""
        return self.model.latent_dim

    @property
    def state_dim(self) -> int:
        """Size of x = [x_m, x_e]."""
        return 2 * self.model.latent_dim

    @property
    def control_dim(self) -> int:
        return self.model.control_dim


def init_params(key: PRNGKey, spec: ModelSpec) -> PyTree:
    """Fresh parameters {"autoencoder", "dynamics"} (float32)."""
    k_ae, k_dyn = jax.random.split(key)
    return {"autoencoder": autoencoder.init_autoencoder(k_ae, spec.model, spec.frame_shape),
            "dynamics": dynamics.init_dynamics(k_dyn, spec.model)}


def encode(params: PyTree, spec: ModelSpec, frames: Array) -> Array:
    """ψ: frames [B, K, Hh, Wh, C] -> x [B, 2d] (x_m first). No shape checks (internal)."""
    with jax.named_scope("encoder"):  # profiles attribute the ops by scope (benchmarks/_hlo.py)
        return autoencoder.encode(params["autoencoder"], spec.model, spec.channels, frames)


def encode_times(params: PyTree, spec: ModelSpec, frames: Array) -> Array:
    """ψ at every time of a window: frames [B, K+H, Hh, Wh, C] -> x [B, H+1, 2d].

    The encoder input of time i is the K frames frames[:, i:i+K] (data.windows.Batch).
    """
    B, n_frames = frames.shape[:2]
    n_times = n_frames - spec.K + 1
    idx = jnp.arange(n_times)[:, None] + jnp.arange(spec.K)[None, :]  # [H+1, K]
    stacked = frames[:, idx]  # [B, H+1, K, Hh, Wh, C]
    x = encode(params, spec, stacked.reshape((B * n_times,) + stacked.shape[2:]))
    return x.reshape(B, n_times, spec.state_dim)


def decode(params: PyTree, spec: ModelSpec, x: Array) -> dict[str, Array]:
    """φ applied to x_m and x_e with shared weights (eq. 13), any leading axes.

    Args:
      x: [..., 2d].

    Returns:
      {"mask_m", "mask_e"}: [..., Hh, Wh] mask *logits*; {"flow_m", "flow_e"}: [..., Hh, Wh, 2].
    """
    d = spec.latent_dim
    lead = x.shape[:-1]
    z = x.reshape(-1, 2, d)  # [n, (m, e), d]
    n = z.shape[0]
    # one decoder call on both halves at once: [2n, d], m rows first
    zz = jnp.concatenate([z[:, 0], z[:, 1]], axis=0)
    with jax.named_scope("decoder"):
        logits, flow = autoencoder.decode(params["autoencoder"], spec.model,
                                          (spec.height, spec.width), zz)
    hw = (spec.height, spec.width)
    return {"mask_m": logits[:n].reshape(lead + hw), "mask_e": logits[n:].reshape(lead + hw),
            "flow_m": flow[:n].reshape(lead + hw + (2,)),
            "flow_e": flow[n:].reshape(lead + hw + (2,))}


def contact_logits(params: PyTree, spec: ModelSpec, x: Array) -> Array:
    """Logit of ĉ(x_m, x_e): x [..., 2d] -> [...]."""
    with jax.named_scope("classifier"):
        return dynamics.contact_logits(params["dynamics"], spec.model, x)


def vector_field(params: PyTree, spec: ModelSpec, x: Array, u: Array,
                 hard_gate: bool = False) -> Array:
    """dx/dt = f(x, u) of the configured kind: x [..., 2d], u [..., control_dim]."""
    return dynamics.vector_field(params["dynamics"], spec.model, x, u, hard_gate)


class Rollout(NamedTuple):
    """A latent rollout.

    Fields:
      x: [B, N, 2d] (or [N, 2d] from the public API's unbatched form) latents at the N save
        times (x[..., 0, :] = x0). When the solve failed inside jit, times the solver did not
        reach are NaN.
      status: [] int32, contactjax.ode status (0 = success; see ode.STATUS_MESSAGES).
      num_steps: [] int32, attempted solver steps.
      max_error: [] float, the largest step's scaled error norm (ode.Stats.max_error; > 1 flags
        ode.TOLERANCE_EXCEEDED with ODEConfig.stepping="fixed" and no fallback).
    """

    x: Array
    status: Array
    num_steps: Array
    max_error: Array


def rollout(params: PyTree, spec: ModelSpec, x0: Array, u: Array, ts: Array,
            hard_gate: bool = False) -> Rollout:
    """Eq. 18: integrates the latent ODE from x0 under piecewise-constant controls.

    Args:
      x0: [B, 2d] latents at ts[0].
      u: [B, N-1, control_dim], u[:, j] held on [ts[j], ts[j+1]).
      ts: [N] increasing times (seconds).
      hard_gate: see `dynamics.vector_field`.

    Returns:
      Rollout (never raises on numerical failure: read .status).
    """
    def func(x, t, u_j, p):
        return dynamics.packed_field(p, spec.model, x, u_j, hard_gate)

    with jax.named_scope("ode"):
        # packed once per solve, outside the solver's loop (and its adjoint's)
        packed = dynamics.pack(params["dynamics"], spec.model)
        sol = ode.solve_controls(func, x0, ts, jnp.swapaxes(u, 0, 1), packed,
                                 **ode.config_kwargs(spec.ode))
    return Rollout(x=jnp.swapaxes(sol.ys, 0, 1), status=sol.status,
                   num_steps=sol.stats.num_steps, max_error=sol.stats.max_error)


__all__ = ["ModelSpec", "Rollout", "contact_logits", "decode", "encode", "encode_times",
           "init_params", "rollout", "vector_field"]
