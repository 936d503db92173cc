"""The object's mask by change detection against the pre-scan, with cluster filtering.

Method (Finman et al., "Toward lifelong object segmentation from change detection in dense
RGB-D maps", ECMR 2013): the points present in the current cloud and not in the pre-scan of the
empty workspace are new; new points that lie in the pre-scan's free space (between the camera and
the pre-scan's surface) are added matter. Both clouds come from one fixed camera, so a point's
nearest pre-scan points are those of the pixels around it: the 3-D distance is taken to every
pre-scan point in a (2 w + 1)^2 pixel window, a static amount of work per pixel.

The manipulator is not an object: its geometry is rendered from proprioception
(perception/manipulator.py), and a measured point within `manip_tol_m` of a rendered manipulator
point in its window belongs to it. That also handles occlusion by the pusher: occluded object
pixels show the pusher and are not in the mask, exactly like the analytic mask, and an object in
front of the pusher hides it from the manipulator's mask (manipulator.py).

Small clusters: connected components on the image grid, where 4-neighbours join when both are
new and their points are closer than `continuity_m` (depth continuity). Labels are found by
iterative min-label propagation with pointer jumping inside a `lax.while_loop` (every pixel
takes the smallest label among itself and its joined neighbours, then the label of its label);
the fixed point labels each component with its smallest flat pixel index. Components smaller
than `min_cluster_px` are dropped. Pixels without a depth return next to the mask (sensor
dropout at edges, small holes) are added back (`fill_missing`). An object that left the view
leaves an empty mask.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array
from contactjax.config import PerceptionConfig
from contactjax.perception.pointcloud import Cloud, Prescan, grid_neighbour


class Segmentation(NamedTuple):
    """The object segmentation of one frame.

    Fields:
      mask_e: [H, W] bool, the object's pixels (after cluster filtering).
      changed: [H, W] bool, new points in the pre-scan's free space, not the manipulator.
      labels: [H, W] int32 component label (smallest flat pixel index), H * W off the mask.
      cc_iters: [] int32 propagation rounds the components took.
    """

    mask_e: Array
    changed: Array
    labels: Array
    cc_iters: Array


def window_min_dist2(points: Array, ref_points: Array, ref_valid: Array, window_px: int
                     ) -> Array:
    """Squared 3-D distance from each pixel's point to the nearest valid reference point in
    its (2 window_px + 1)^2 pixel window; inf where the window has none.

    Args:
      points: [H, W, 3]; ref_points: [H, W, 3]; ref_valid: [H, W] bool.

    Returns:
      [H, W] float32.
    """
    best = jnp.full(points.shape[:2], jnp.inf, points.dtype)
    for di in range(-window_px, window_px + 1):
        for dj in range(-window_px, window_px + 1):
            q = grid_neighbour(ref_points, di, dj, 0.0)
            qv = grid_neighbour(ref_valid, di, dj, False)
            d2 = jnp.sum((points - q) ** 2, axis=-1)
            best = jnp.minimum(best, jnp.where(qv, d2, jnp.inf))
    return best


def change_mask(cloud: Cloud, depth_m: Array, prescan: Prescan, manip_points: Array,
                manip_valid: Array, cfg: PerceptionConfig) -> Array:
    """New points in the pre-scan's free space that are not the manipulator (one frame).

    Args:
      cloud: the frame's `Cloud` ([H, W] fields); depth_m: [H, W] its depth.
      prescan: the `Prescan`.
      manip_points: [H, W, 3] the rendered manipulator's points; manip_valid: [H, W] bool.
      cfg: thresholds (change_threshold_m, window_px, manip_tol_m).

    Returns:
      [H, W] bool.
    """
    thr = cfg.change_threshold_m
    far = window_min_dist2(cloud.points, prescan.points, prescan.valid, cfg.window_px) > thr ** 2
    in_front = ~prescan.valid | (depth_m < prescan.depth_m - thr)
    manip = window_min_dist2(cloud.points, manip_points, manip_valid,
                             cfg.window_px) <= cfg.manip_tol_m ** 2
    return cloud.valid & far & in_front & ~manip


def connected_components(mask: Array, points: Array, continuity_m: float
                         ) -> tuple[Array, Array]:
    """4-connected components of `mask` whose neighbours are closer than `continuity_m`.

    Args:
      mask: [H, W] bool; points: [H, W, 3] world points.
      continuity_m: joined neighbours' points are closer than this (metres).

    Returns:
      labels: [H, W] int32, the smallest flat index of each pixel's component, H * W off the
        mask; rounds: [] int32 propagation rounds until nothing changed.
    """
    h, w = mask.shape
    n = h * w
    off = jnp.int32(n)

    def joined(di, dj):
        q = grid_neighbour(points, di, dj, 0.0)
        qm = grid_neighbour(mask, di, dj, False)
        return mask & qm & (jnp.sum((points - q) ** 2, axis=-1) < continuity_m ** 2)

    links = [((di, dj), joined(di, dj)) for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0))]
    lab0 = jnp.where(mask, jnp.arange(n, dtype=jnp.int32).reshape(h, w), off)

    def body(state):
        lab, _, k = state
        new = lab
        for (di, dj), ok in links:
            new = jnp.minimum(new, jnp.where(ok, grid_neighbour(lab, di, dj, off), off))
        flat = new.reshape(-1)
        # pointer jumping: a label is a pixel of the same component whose label is no larger
        for _ in range(2):
            flat = jnp.where(flat < off, flat[jnp.minimum(flat, n - 1)], off)
        new = flat.reshape(h, w)
        return new, jnp.any(new != lab), k + 1

    lab, _, rounds = jax.lax.while_loop(lambda s: s[1] & (s[2] < n), body,
                                        (lab0, jnp.asarray(True), jnp.int32(0)))
    return lab, rounds


def filter_clusters(labels: Array, min_px: int, keep_largest: bool) -> Array:
    """The pixels of components with at least `min_px` pixels (only the largest one if
    `keep_largest`; ties go to the smallest label).

    Args:
      labels: [H, W] int32 from `connected_components` (H * W = off).

    Returns:
      [H, W] bool.
    """
    n = labels.size
    on = labels < n
    flat = jnp.where(on, labels, 0).reshape(-1)
    sizes = jax.ops.segment_sum(on.reshape(-1).astype(jnp.int32), flat, num_segments=n)
    keep = on & (sizes[flat].reshape(labels.shape) >= min_px)
    if keep_largest:
        keep = keep & (labels == jnp.argmax(sizes))
    return keep


def segment_object(cloud: Cloud, depth_m: Array, prescan: Prescan, manip_points: Array,
                   manip_valid: Array, cfg: PerceptionConfig) -> Segmentation:
    """The object's mask of one frame: change detection, then cluster filtering.

    Args:
      cloud: the frame's `Cloud` ([H, W] fields); depth_m: [H, W] its depth (0 = no return).
      prescan: the workspace pre-scan.
      manip_points: [H, W, 3] rendered manipulator points; manip_valid: [H, W] bool.
      cfg: the perception settings.

    Returns:
      The `Segmentation`.
    """
    changed = change_mask(cloud, depth_m, prescan, manip_points, manip_valid, cfg)
    labels, rounds = connected_components(changed, cloud.points, cfg.continuity_m)
    mask = filter_clusters(labels, cfg.min_cluster_px, cfg.keep_largest)
    if cfg.fill_missing:
        mask = fill_missing(mask, cloud.valid)
    return Segmentation(mask_e=mask, changed=changed, labels=labels, cc_iters=rounds)


def fill_missing(mask: Array, valid: Array) -> Array:
    """Adds pixels without a depth return that have at least two 4-neighbours in `mask`.

    A sensor loses returns on an object's edges and in small holes; those pixels still show
    the object. Pixels with a return are never added, so the mask cannot grow onto the table.

    Args:
      mask: [H, W] bool; valid: [H, W] bool, the pixel has a depth return.
    """
    n = sum(grid_neighbour(mask, di, dj, False).astype(jnp.int32)
            for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)))
    return mask | (~valid & (n >= 2))


def mask_iou(pred: Array, truth: Array) -> Array:
    """Intersection over union of boolean masks over the last two axes ([...]; 1 if both are
    empty)."""
    inter = jnp.sum(pred & truth, axis=(-2, -1))
    union = jnp.sum(pred | truth, axis=(-2, -1))
    return jnp.where(union > 0, inter / jnp.maximum(union, 1), 1.0)


__all__ = ["Segmentation", "change_mask", "connected_components", "fill_missing", "filter_clusters",
           "mask_iou", "segment_object", "window_min_dist2"]
