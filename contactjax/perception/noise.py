"""A depth-sensor noise model for simulated depth, keyed by an explicit `jax.random` key.

Applied in this order to a clean z-depth image (0 = no return), with DepthNoiseConfig's terms:
1. Lateral jitter at edges: a pixel next to a depth discontinuity (a 4-neighbour whose depth
   differs by more than edge_threshold_m, or has no return) takes the depth of the pixel at a
   Gaussian offset of std sigma_L = lateral_native_px * fy / native_fy_px pixels, rounded
   (Nguyen, Izadi & Lovell, "Modeling Kinect sensor noise for improved 3D reconstruction and
   tracking", 3DIMPVT 2012, measure ~0.8 native pixels; a coarser image moves edges less).
2. Axial noise: z + N(0, sigma_z(z)^2), sigma_z = a + b (z - z0)^2 (Nguyen et al. 2012:
   0.0012 + 0.0019 (z - 0.4)^2 metres for the Kinect).
3. Quantisation: of disparity (a structured-light sensor resolves disparity in fixed steps, so
   depth comes in steps of disparity_step_per_m * z^2; Khoshelham & Elberink, "Accuracy and
   resolution of Kinect depth data", Sensors 2012), then to quant_step_m (a uint16 depth map in
   millimetres).
4. Dropout and holes: each pixel is lost with probability `dropout`, an edge pixel with
   `edge_dropout`, and `n_holes` discs of radius hole_radius_px * H / ref_height_px pixels (the
   radius follows the image size) at uniform positions are lost.
Everything is elementwise or a fixed-size gather, so it is jit/vmap-able with static shapes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from contactjax._types import Array, PRNGKey
from contactjax.config import DepthNoiseConfig
from contactjax.perception.pointcloud import grid_neighbour


def axial_sigma(cfg: DepthNoiseConfig, depth_m: Array) -> Array:
    """sigma_z(z) = a + b (z - z0)^2 in metres (elementwise)."""
    return cfg.axial_a_m + cfg.axial_b_per_m * (depth_m - cfg.axial_z0_m) ** 2


def depth_edges(depth_m: Array, threshold_m: float) -> Array:
    """[H, W] bool: pixels with a return next to a 4-neighbour that differs by more than
    `threshold_m` or has none."""
    ret = depth_m > 0
    edge = jnp.zeros(depth_m.shape, bool)
    for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        q = grid_neighbour(depth_m, di, dj, 0.0)
        edge = edge | (q <= 0) | (jnp.abs(q - depth_m) > threshold_m)
    return ret & edge


def quantise(cfg: DepthNoiseConfig, depth_m: Array) -> Array:
    """Disparity steps (step s z^2), then uniform steps of quant_step_m (0 turns either off)."""
    z = depth_m
    if cfg.disparity_step_per_m > 0:
        # disparity ~ 1 / z in units where one step is s: z = 1 / (s * round(1 / (s z)))
        s = cfg.disparity_step_per_m
        z = jnp.where(z > 0, 1.0 / (s * jnp.round(1.0 / (s * jnp.maximum(z, 1e-6)))), 0.0)
    if cfg.quant_step_m > 0:
        z = jnp.round(z / cfg.quant_step_m) * cfg.quant_step_m
    return z


def _lateral(key: PRNGKey, cfg: DepthNoiseConfig, depth: Array, edge: Array, fy: Array
             ) -> Array:
    h, w = depth.shape
    sigma = cfg.lateral_native_px * fy / cfg.native_fy_px
    off = jnp.round(sigma * jax.random.normal(key, (h, w, 2))).astype(jnp.int32)
    rows = jnp.clip(jnp.arange(h)[:, None] + off[..., 1], 0, h - 1)
    cols = jnp.clip(jnp.arange(w)[None, :] + off[..., 0], 0, w - 1)
    return jnp.where(edge, depth[rows, cols], depth)


def _holes(key: PRNGKey, cfg: DepthNoiseConfig, shape: tuple[int, int]) -> Array:
    h, w = shape
    if cfg.n_holes == 0:
        return jnp.zeros(shape, bool)
    radius = cfg.hole_radius_px * h / cfg.ref_height_px  # follows the image size
    centres = jax.random.uniform(key, (cfg.n_holes, 2)) * jnp.array([h, w], jnp.float32)
    ii = jnp.arange(h, dtype=jnp.float32)[:, None] + 0.5
    jj = jnp.arange(w, dtype=jnp.float32)[None, :] + 0.5
    d2 = (ii[None] - centres[:, 0, None, None]) ** 2 + (jj[None] - centres[:, 1, None, None]) ** 2
    return jnp.any(d2 <= radius ** 2, axis=0)


def add_depth_noise(key: PRNGKey, cfg: DepthNoiseConfig, depth_m: Array, fy: Array) -> Array:
    """One noisy depth frame (returns `depth_m` unchanged when cfg.enabled is False).

    Args:
      key: the frame's PRNG key (same key, same noise).
      cfg: the noise model.
      depth_m: [H, W] clean z-depth in metres, 0 for no return.
      fy: [] the camera's vertical focal length in pixels (scales the lateral jitter).

    Returns:
      [H, W] float32 noisy depth, 0 where the return was lost.
    """
    depth = jnp.asarray(depth_m, jnp.float32)
    if not cfg.enabled:
        return depth
    k_lat, k_ax, k_drop, k_hole = jax.random.split(key, 4)
    edge = depth_edges(depth, cfg.edge_threshold_m)
    z = _lateral(k_lat, cfg, depth, edge, fy) if cfg.lateral_native_px > 0 else depth
    ret = z > 0
    z = z + axial_sigma(cfg, z) * jax.random.normal(k_ax, z.shape)
    z = quantise(cfg, jnp.maximum(z, 0.0))
    p_lost = jnp.where(edge, jnp.maximum(cfg.dropout, cfg.edge_dropout), cfg.dropout)
    lost = (jax.random.uniform(k_drop, z.shape) < p_lost) | _holes(k_hole, cfg, z.shape)
    return jnp.where(ret & ~lost, z, 0.0)


def noisy_depths(key: PRNGKey, cfg: DepthNoiseConfig, depth_m: Array, fy: Array) -> Array:
    """`add_depth_noise` over frames [..., H, W], one key per frame split from `key`."""
    depth = jnp.asarray(depth_m, jnp.float32)
    if not cfg.enabled:
        return depth
    lead = depth.shape[:-2]
    flat = depth.reshape(-1, *depth.shape[-2:])
    keys = jax.random.split(key, flat.shape[0])
    out = jax.vmap(lambda k, d: add_depth_noise(k, cfg, d, fy))(keys, flat)
    return out.reshape(*lead, *depth.shape[-2:])


__all__ = ["add_depth_noise", "axial_sigma", "depth_edges", "noisy_depths", "quantise"]
