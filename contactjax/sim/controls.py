"""Control generators for the pusher: smooth random (Ornstein-Uhlenbeck) and scripted pushes.

Everything here is a pure function of a key and static sizes, usable under jit and vmap. A
trajectory's controls are described by a `ControlPlan` (sampled up front from a key); the
scripted plan is a feedback policy evaluated inside the rollout's scan on the state of each
frame (`control_at`), the random plan is open loop. Controls are always clipped to [-1, 1].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array, PRNGKey
from contactjax.sim.scene import N_CTRL

# The scripted push drives the pusher to a point OVERSHOOT metres beyond the target object's
# centre, along the line from the pusher to the object, so the finger meets the object's near
# side and keeps pushing it.
OVERSHOOT_RANGE = (0.02, 0.06)
DAMPING_GAIN = 0.6  # control units per (m/s) of pusher speed: damps the approach
# While pushing, the scripted policy holds the finger near vertical with a PD law so that the
# pendulum does not swing away from the object (control units per rad and per rad/s).
FINGER_KP = 2.0
FINGER_KD = 0.1


class ControlPlan(NamedTuple):
    """One trajectory's control description; T = n_frames.

    Fields:
      ou: [T, 5] smooth random controls (open loop), already clipped to [-1, 1].
      noise: [T, 5] smooth noise added to the scripted controls (std ControlConfig.push_noise).
      scripted: [] bool, True for approach-and-push, False for the random controls.
      target: [] int32, index of the object the scripted policy pushes.
      overshoot: [] float, metres beyond the object's centre the pusher aims at.
    """

    ou: Array
    noise: Array
    scripted: Array
    target: Array
    overshoot: Array


def ou_sequence(key: PRNGKey, n_frames: int, dt: float, theta: float, sigma: float,
                dim: int = N_CTRL) -> Array:
    """An Ornstein-Uhlenbeck path dx = -theta x dt + sigma dW sampled exactly at spacing dt.

    Uses the exact transition x_{k+1} = a x_k + s xi_k with a = exp(-theta dt) and
    s = sigma sqrt((1 - a^2) / (2 theta)) (Uhlenbeck & Ornstein 1930; Gillespie 1996, Phys. Rev. E
    54, 2084), started from the stationary law N(0, sigma^2 / (2 theta)). theta = 0 is Brownian
    motion started at 0.

    Args:
      key: PRNG key.
      n_frames: T, number of samples (static).
      dt: spacing in seconds; theta: mean reversion (1/s); sigma: noise scale (units / sqrt(s)).
      dim: D, number of independent channels.

    Returns:
      [T, D] float32 path (not clipped).
    """
    if theta > 0:
        a = jnp.exp(-theta * dt)
        s = sigma * jnp.sqrt((1.0 - a * a) / (2.0 * theta))
        std0 = sigma / jnp.sqrt(2.0 * theta)
    else:
        a, s, std0 = 1.0, sigma * jnp.sqrt(dt), 0.0
    k0, k1 = jax.random.split(key)
    x0 = std0 * jax.random.normal(k0, (dim,))
    xi = jax.random.normal(k1, (n_frames - 1, dim))

    def step(x, e):
        x = a * x + s * e
        return x, x

    _, xs = jax.lax.scan(step, x0, xi)
    return jnp.concatenate([x0[None], xs], axis=0).astype(jnp.float32)


def sample_plan(key: PRNGKey, control, n_frames: int, frame_dt: float, n_objects: int
                ) -> ControlPlan:
    """Samples one trajectory's ControlPlan.

    Args:
      key: PRNG key.
      control: a ControlConfig (p_scripted, ou_theta, ou_sigma, push_noise).
      n_frames: T (static); frame_dt: seconds between frames; n_objects: objects in the scene.

    Returns:
      A ControlPlan with [T, 5] sequences.
    """
    k_ou, k_noise, k_mix, k_target, k_over = jax.random.split(key, 5)
    ou = jnp.clip(ou_sequence(k_ou, n_frames, frame_dt, control.ou_theta, control.ou_sigma),
                  -1.0, 1.0)
    # unit-stationary-variance OU noise, scaled to push_noise
    theta = max(control.ou_theta, 1e-3)
    unit = ou_sequence(k_noise, n_frames, frame_dt, theta, (2.0 * theta) ** 0.5)
    return ControlPlan(
        ou=ou,
        noise=control.push_noise * unit,
        scripted=jax.random.bernoulli(k_mix, control.p_scripted),
        target=jax.random.randint(k_target, (), 0, n_objects, dtype=jnp.int32),
        overshoot=jax.random.uniform(k_over, (), minval=OVERSHOOT_RANGE[0],
                                     maxval=OVERSHOOT_RANGE[1]),
    )


def scripted_control(pusher_xy: Array, pusher_vel_xy: Array, object_xy: Array,
                     overshoot: Array, push_gain: float, reach: float) -> Array:
    """Approach-and-push feedback for the x and y actuators (before noise and clipping).

    The target is p* = o + overshoot * (o - p) / |o - p|. The slides carry centring springs of
    stiffness F / reach (F = the actuator's force scale), so the feed-forward p* / reach holds the
    pusher at p*; push_gain (control per metre of error) and DAMPING_GAIN (per m/s) add PD action.

    Args:
      pusher_xy: [2] pusher position (m); pusher_vel_xy: [2] velocity (m/s).
      object_xy: [2] target object's centre; overshoot: [] metres.
      push_gain: proportional gain; reach: metres per unit control of the springs.

    Returns:
      [2] x, y controls (unclipped).
    """
    delta = object_xy - pusher_xy
    dist = jnp.sqrt(jnp.sum(delta * delta) + 1e-12)
    target = object_xy + overshoot * delta / dist
    return target / reach + push_gain * (target - pusher_xy) - DAMPING_GAIN * pusher_vel_xy


def control_at(plan: ControlPlan, t: Array, pusher_xy: Array, pusher_vel_xy: Array,
               finger: Array, finger_vel: Array, objects_xy: Array, push_gain: float,
               reach: float) -> Array:
    """The control applied from frame t to t + 1, clipped to [-1, 1].

    Args:
      plan: one trajectory's ControlPlan.
      t: [] int frame index.
      pusher_xy, pusher_vel_xy: [2] pusher state at frame t.
      finger, finger_vel: [] finger hinge angle (rad) and rate (rad/s) at frame t.
      objects_xy: [n_obj, 2] object centres at frame t.
      push_gain, reach: see `scripted_control`.

    Returns:
      [5] controls (x, y, z, yaw, finger) in [-1, 1].
    """
    noise = plan.noise[t]
    xy = scripted_control(pusher_xy, pusher_vel_xy, objects_xy[plan.target], plan.overshoot,
                          push_gain, reach)
    u_finger = -FINGER_KP * finger - FINGER_KD * finger_vel
    scripted = jnp.concatenate([xy, jnp.zeros(2), u_finger[None]]) + noise
    u = jnp.where(plan.scripted, scripted, plan.ou[t])
    return jnp.clip(u, -1.0, 1.0)
