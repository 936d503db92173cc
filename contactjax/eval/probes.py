"""Linear probes: reading a latent state in physical units.

A ridge-regression probe (Hoerl & Kennard 1970; the "linear probe" of Alain & Bengio 2016) is
fitted on the encoder's latents of training windows to the simulator's true physical state, and
then applied to rolled-out latents x_hat(t_i): its error along the horizon says, in centimetres
and degrees, how far the latent prediction has drifted. The targets ([P] = 9) are

  object: x, y (m, world), cos(n yaw), sin(n yaw)    (yaw as a unit vector: no wrap-around)
  pusher: x, y, z (m, slide joints), yaw (rad), finger angle (rad)   (joint positions, qpos)

n is the order of the object's symmetry about the vertical axis (`yaw_symmetry`): an image of a
box (three different half sizes) or a lying capsule looks the same at yaw and yaw + 180 deg, so
only 2 yaw is observable (n = 2) and its error is reported modulo 180 deg; a sphere's yaw is not
observable at all (n = 0: the yaw error is NaN); a mesh or a compound (a T, an L) is taken
as asymmetric (n = 1).

The ridge strength is picked on a held-out fifth of the training latents from a log grid, then
the probe is refitted on all of them. Fitting is float64 numpy on the host; `apply_probe` is jnp.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.eval.metrics import angle_error_deg, position_error_cm, yaw_from_quat

TARGET_NAMES = ("object_x", "object_y", "object_cos_nyaw", "object_sin_nyaw",
                "pusher_x", "pusher_y", "pusher_z", "pusher_yaw", "finger")
RIDGE_GRID = tuple(10.0 ** k for k in range(-6, 3))
_YAW_SYMMETRY = {"box": 2, "capsule": 2, "sphere": 0, "mesh": 1, "compound": 1}


def yaw_symmetry(kind: str) -> int:
    """The order n of an object kind's symmetry about the vertical axis (0: yaw unobservable).

    Raises:
      ValueError: an unknown kind.
    """
    if kind not in _YAW_SYMMETRY:
        raise ValueError(f"kind: expected one of {tuple(_YAW_SYMMETRY)}, got {kind!r}")
    return _YAW_SYMMETRY[kind]


class LinearProbe(NamedTuple):
    """y ~= ((z - mu) / sd) @ w + b.

    Fields:
      w: [D, P]; b: [P]; mu, sd: [D] standardisation of the latents; ridge: [] the chosen
      strength (relative to the standardised Gram matrix's mean diagonal).
    """

    w: Array
    b: Array
    mu: Array
    sd: Array
    ridge: Array


def _ridge_solve(zs: np.ndarray, y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    ym = y.mean(axis=0)
    g = zs.T @ zs
    lam = ridge * max(np.trace(g) / g.shape[0], 1e-12)
    w = np.linalg.solve(g + lam * np.eye(g.shape[0]), zs.T @ (y - ym))
    # zs is centred, so the intercept is the target mean
    return w, ym


def fit_linear_probe(z: Any, y: Any, *, ridge: float | None = None,
                     grid: tuple[float, ...] = RIDGE_GRID, seed: int = 0) -> LinearProbe:
    """Fits a ridge probe from latents to targets.

    Args:
      z: [N, D] latents (training windows, encoded).
      y: [N, P] physical targets.
      ridge: a fixed relative ridge strength; None picks one from `grid` on a held-out 20 %
        (deterministic split from `seed`).

    Returns:
      LinearProbe with float32 arrays.

    Raises:
      ValueError: if the shapes disagree, N < 2, a value is non-finite or ridge < 0.
    """
    z = np.asarray(z, np.float64)
    y = np.asarray(y, np.float64)
    if z.ndim != 2 or y.ndim != 2 or z.shape[0] != y.shape[0]:
        raise ValueError(f"z, y: expected [N, D] and [N, P] with the same N, got {z.shape} "
                         f"and {y.shape}")
    if z.shape[0] < 2:
        raise ValueError(f"z: expected at least 2 samples to fit a probe, got {z.shape[0]}")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
        raise ValueError("z, y: expected finite values")
    if ridge is not None and not ridge >= 0:
        raise ValueError(f"ridge: expected >= 0 or None, got {ridge}")
    mu = z.mean(axis=0)
    sd = z.std(axis=0)
    sd = np.where(sd > 1e-8, sd, 1.0)
    zs = (z - mu) / sd
    if ridge is None:
        n = z.shape[0]
        perm = np.random.default_rng(seed).permutation(n)
        n_val = max(1, n // 5)
        val, tr = perm[:n_val], perm[n_val:]
        if len(tr) < 2:
            tr = perm
        ysd = np.where(y[tr].std(axis=0) > 1e-12, y[tr].std(axis=0), 1.0)
        best, ridge = np.inf, grid[0]
        for lam in grid:
            zm = zs[tr].mean(axis=0)
            w, b = _ridge_solve(zs[tr] - zm, y[tr], lam)
            err = np.mean((((zs[val] - zm) @ w + b - y[val]) / ysd) ** 2)
            if err < best:
                best, ridge = err, lam
    w, b = _ridge_solve(zs, y, ridge)
    f = lambda a: jnp.asarray(a, jnp.float32)
    return LinearProbe(w=f(w), b=f(b), mu=f(mu), sd=f(sd), ridge=f(ridge))


def apply_probe(probe: LinearProbe, z: Array) -> Array:
    """The probe's prediction, [..., D] -> [..., P]."""
    return ((z - probe.mu) / probe.sd) @ probe.w + probe.b


def pose_targets(object_pos: Array, object_quat: Array, pusher_qpos: Array,
                 symmetry: int = 1) -> Array:
    """The probe's 9 targets from simulator fields.

    Args:
      object_pos: [..., 3] object body position (xpos), metres.
      object_quat: [..., 4] object body orientation (xquat, w x y z).
      pusher_qpos: [..., 5] pusher joint positions: x, y, z slides (m), yaw, finger (rad).
      symmetry: n of `yaw_symmetry` (the targets hold cos(n yaw), sin(n yaw); 0 is read as 1).

    Returns:
      [..., 9] in `TARGET_NAMES` order.
    """
    n_yaw = max(symmetry, 1) * yaw_from_quat(object_quat)
    return jnp.concatenate([object_pos[..., :2], jnp.cos(n_yaw)[..., None],
                            jnp.sin(n_yaw)[..., None], pusher_qpos], axis=-1)


def pose_errors(y_hat: Array, y: Array, symmetry: int = 1) -> dict[str, Array]:
    """Physical errors between probe predictions and true targets.

    Args:
      y_hat, y: [..., 9] in `TARGET_NAMES` order, made with the same `symmetry`.
      symmetry: n of `yaw_symmetry`: the object yaw error is the error of n yaw divided by n
        (in [0, 180 / n] deg); n = 0 gives NaN.

    Returns:
      {"object_pos_cm": planar distance (cm), "object_yaw_deg": heading error from the predicted
      (cos, sin) (deg), "pusher_pos_cm": 3-d distance (cm), "pusher_yaw_deg", "finger_deg"},
      each [...].
    """
    n_yaw_hat = jnp.arctan2(y_hat[..., 3], y_hat[..., 2])
    n_yaw = jnp.arctan2(y[..., 3], y[..., 2])
    yaw_err = (angle_error_deg(n_yaw_hat, n_yaw) / symmetry if symmetry > 0
               else jnp.full(n_yaw.shape, jnp.nan))
    return {
        "object_pos_cm": position_error_cm(y_hat[..., 0:2], y[..., 0:2]),
        "object_yaw_deg": yaw_err,
        "pusher_pos_cm": position_error_cm(y_hat[..., 4:7], y[..., 4:7]),
        "pusher_yaw_deg": angle_error_deg(y_hat[..., 7], y[..., 7]),
        "finger_deg": angle_error_deg(y_hat[..., 8], y[..., 8]),
    }


__all__ = ["LinearProbe", "RIDGE_GRID", "TARGET_NAMES", "apply_probe", "fit_linear_probe",
           "pose_errors", "pose_targets", "yaw_symmetry"]
