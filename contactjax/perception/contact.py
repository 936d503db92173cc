"""The contact label from the finger's force/torque sensor and proprioception alone.

The finger's force sensor measures the force F_s its parent exerts on it. Newton's law for the
finger, m a = F_s + F_c + m g, gives the external (contact) force F_c = m (a - g) - F_s; the
label is |F_c| > threshold, `sim.rollout.contact_label`'s "force" rule. The finger's
centre-of-mass acceleration a comes from one of:
- `fd_acceleration`: the forward difference (v_{t+1} - v_t) / dt of the centre-of-mass velocity
  that forward kinematics gives, the mean acceleration over the frame interval. At camera rate
  this is coarse: the pusher's actuators change the finger's acceleration within a frame, so
  m a is off by a fraction of a newton (measured in benchmarks/RESULTS.md) and the threshold
  must be raised accordingly.
- `free_acceleration`: the acceleration the manipulator's own dynamics model predicts for the
  joint state and the control without contact (MJX `forward` of the scene with the objects
  moved out of reach). Without contact it is exact, so F_c = 0 there; in contact it misses the
  contact's own effect on a, which scales F_c but does not cancel it (the finger's effective
  mass differs from its mass).
- a measured acceleration (an accelerometer, or encoders sampled faster than the camera).
"""

from __future__ import annotations

import jax.numpy as jnp
from mujoco import mjx

from contactjax._types import Array
from contactjax.perception.manipulator import ManipulatorRig
from contactjax.sim.rollout import contact_label

GRAVITY = (0.0, 0.0, -9.81)


def fd_acceleration(finger_com_vel: Array, dt: float) -> Array:
    """[..., T, 3] forward differences of [..., T, 3] velocities (the last frame repeats)."""
    v = jnp.asarray(finger_com_vel)
    acc = (v[..., 1:, :] - v[..., :-1, :]) / dt
    return jnp.concatenate([acc, acc[..., -1:, :]], axis=-2)


def free_acceleration(rig: ManipulatorRig, joint_qpos: Array, joint_qvel: Array, ctrl: Array
                      ) -> Array:
    """The finger's centre-of-mass acceleration without contact (one frame; vmap over frames).

    MJX `forward` at the joint state under `ctrl` with every free object moved far above the
    table, so nothing touches the finger; the acceleration of the finger's centre of mass from
    MuJoCo's cacc, as sim/rollout.py reads it (gravity included there, so g is added back).

    Args:
      rig: the `ManipulatorRig`; joint_qpos, joint_qvel: [5]; ctrl: [5] in [-1, 1].

    Returns:
      [3] m/s^2 (world).
    """
    d = rig.data0
    qpos = rig.far_qpos.at[jnp.asarray(rig.qpos_adr)].set(joint_qpos.astype(d.qpos.dtype))
    qvel = jnp.zeros_like(d.qvel).at[jnp.asarray(rig.dof_adr)].set(
        joint_qvel.astype(d.qvel.dtype))
    d = mjx.forward(rig.mx, d.replace(qpos=qpos, qvel=qvel, ctrl=ctrl.astype(d.ctrl.dtype)))
    f = rig.finger_body
    c0 = d.subtree_com[rig.root_ids[f]]
    p = d.xipos[f]
    w = d.cvel[f, :3]
    v_p = d.cvel[f, 3:] + jnp.cross(w, p - c0)
    cacc = d._impl.cacc[f]
    a_c = cacc[3:] + jnp.cross(cacc[:3], p - c0) + jnp.cross(w, v_p)
    return a_c + jnp.asarray(GRAVITY)


def contact_force(force_site: Array, site_xmat: Array, acc: Array, finger_mass: float
                  ) -> Array:
    """The contact force on the finger F_c = m (a - g) - R F_s along frames.

    Args:
      force_site: [..., 3] force sensor readings in the sensor (site) frame, newtons.
      site_xmat: [..., 3, 3] the site's orientation (columns: sensor axes in the world).
      acc: [..., 3] the finger's centre-of-mass acceleration (m/s^2, world; see the module
        docstring for where it comes from).
      finger_mass: kg.

    Returns:
      [..., 3] world-frame contact force estimates (N).
    """
    f_world = jnp.einsum("...ij,...j->...i", site_xmat, force_site)
    return finger_mass * (jnp.asarray(acc) - jnp.asarray(GRAVITY)) - f_world


def contact_from_ft(force_site: Array, site_xmat: Array, acc: Array, finger_mass: float,
                    threshold_n: float) -> Array:
    """[...] bool contact labels: |contact_force| > threshold_n (see `contact_force`)."""
    fc = contact_force(force_site, site_xmat, acc, finger_mass)
    return contact_label(fc, jnp.zeros(fc.shape[:-1]), "force", threshold_n, 1.0)


__all__ = ["GRAVITY", "contact_force", "contact_from_ft", "fd_acceleration", "free_acceleration"]
