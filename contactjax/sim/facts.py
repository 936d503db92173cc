"""The static facts of a built scene: what traced code (the rollout, the control env) needs.

`scene_facts(scene)` reads a `Scene` once into a `SceneFacts`: hashable (tuples of Python ints,
floats and strings), so it is a static argument of jitted code and a static field of a pytree
(control's `Env`). It holds the objects' kinds and sampling ranges, their body, geom, qpos and
dof addresses, the compound objects' layouts (`CompoundLayout`, at scale 1), the pusher's and
the finger's addresses and the sensor addresses and thresholds of the contact label.

Sizes at one trajectory's draw (the compound layout scaled by its sampled size, a box's
sampled half sizes) come from `sim.rollout.object_geometry`, the same values `model_for` writes
into that trajectory's MJX model.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from contactjax.sim.scene import REF_DZ, Scene
from contactjax.sim.shapes import CompoundBody


class CompoundLayout(NamedTuple):
    """One compound object's parts at scale 1 (a hashable `shapes.CompoundBody`).

    At the sampled size s, part k has geom_pos s * pos[k], geom_rbound s * rbound[k] and, unless
    it is a mesh, geom_size s * its size (`sim.rollout.object_geometry`).

    Fields:
      geoms: [P] geom ids of the parts, in layout order.
      resized: the part geoms whose size scales (every part but meshes).
      resized_size: [len(resized), 3] their geom_size at scale 1.
      pos: [P, 3] part positions in the body frame (its origin is the centre of mass).
      rbound: [P] part bounding radii.
      inertia: [3] principal inertia per unit mass.
      rest_z: the centre of mass's height above the table when resting.
      radius: bounding radius about the centre of mass.
      scalable: False when a part is a mesh (the layout keeps its nominal size).
    """

    geoms: tuple[int, ...]
    resized: tuple[int, ...]
    resized_size: tuple[tuple[float, float, float], ...]
    pos: tuple[tuple[float, float, float], ...]
    rbound: tuple[float, ...]
    inertia: tuple[float, float, float]
    rest_z: float
    radius: float
    scalable: bool


def compound_layout(body: CompoundBody) -> CompoundLayout:
    """The CompoundLayout of a compiled compound object."""
    tup = lambda a: tuple(tuple(float(x) for x in row) for row in np.asarray(a))  # noqa: E731
    keep = [k for k, kind in enumerate(body.kinds) if kind != "mesh"]
    return CompoundLayout(
        geoms=tuple(body.geoms), resized=tuple(body.geoms[k] for k in keep),
        resized_size=tup(body.size[keep]) if keep else (), pos=tup(body.pos),
        rbound=tuple(float(x) for x in body.rbound),
        inertia=tuple(float(x) for x in body.inertia), rest_z=float(body.rest_z),
        radius=float(body.radius), scalable=bool(body.scalable))


class SceneFacts(NamedTuple):
    """The static facts of a scene, per object i (n_obj objects) or for the pusher.

    Fields:
      kinds: [n_obj] each object's kind as built ("box", "sphere", "capsule", "mesh",
        "compound"; a non-convex mesh split into parts is "compound").
      size_ranges, mass_ranges, friction_ranges, xy_ranges, yaw_ranges: [n_obj] (lo, hi) of
        each object's sampled size (m; a compound: its layout's scale), mass (kg), sliding
        friction, x and y (m) and yaw (rad).
      capsule_aspect: [n_obj] half length over radius of a sampled capsule.
      rest_z: [n_obj] body z resting on the table (mesh objects; 0 otherwise).
      object_bodies: [n_obj] body ids; object_geoms: [n_obj] the geom of each single-geom
        object (a compound's first part); object_all_geoms: every object geom, all parts.
      compound: [n_obj] the CompoundLayout of compound objects, else None.
      object_qpos_adr: [n_obj] qpos address of each free joint (pos xyz, then quat wxyz).
      object_dof_adr: [n_obj] its dof address.
      inertia_perm: [n_obj] the geom-frame axis of each body inertia axis (primitives).
      mesh_inertia: [n_obj, 3] principal inertia per unit mass of mesh objects.
      mesh_invweight: [n_obj, 2] nominal body_invweight0 times the nominal mass.
      pusher_qpos_adr, pusher_dof_adr: [4] addresses of the x, y, z, yaw joints.
      finger_qpos_adr, finger_dof_adr: the finger hinge's addresses.
      finger_body, finger_geom, finger_site: ids; finger_mass: kg.
      force_adr, torque_adr, touch_adr: sensordata addresses (force and torque are 3 wide).
      nq, nv: the model's sizes.
      frame_skip, frame_dt, push_gain, contact_label, contact_threshold, touch_threshold,
        workspace_radius, control: the SimConfig's values (control: its ControlConfig).
    """

    kinds: tuple[str, ...]
    size_ranges: tuple[tuple[float, float], ...]
    capsule_aspect: tuple[float, ...]
    mass_ranges: tuple[tuple[float, float], ...]
    friction_ranges: tuple[tuple[float, float], ...]
    xy_ranges: tuple[tuple[float, float], ...]
    yaw_ranges: tuple[tuple[float, float], ...]
    rest_z: tuple[float, ...]
    object_bodies: tuple[int, ...]
    object_geoms: tuple[int, ...]
    object_all_geoms: tuple[int, ...]
    compound: tuple[CompoundLayout | None, ...]
    object_qpos_adr: tuple[int, ...]
    object_dof_adr: tuple[int, ...]
    inertia_perm: tuple[tuple[int, int, int], ...]
    mesh_inertia: tuple[tuple[float, float, float], ...]
    mesh_invweight: tuple[tuple[float, float], ...]
    pusher_qpos_adr: tuple[int, ...]
    pusher_dof_adr: tuple[int, ...]
    finger_qpos_adr: int
    finger_dof_adr: int
    finger_body: int
    finger_geom: int
    finger_site: int
    finger_mass: float
    force_adr: int
    torque_adr: int
    touch_adr: int
    nq: int
    nv: int
    frame_skip: int
    frame_dt: float
    push_gain: float
    contact_label: str
    contact_threshold: float
    touch_threshold: float
    workspace_radius: float
    control: object

    def part_geoms(self, i: int) -> tuple[int, ...]:
        """The geom ids of object i: its parts in layout order, or its one geom."""
        c = self.compound[i]
        return tuple(c.geoms) if c is not None else (self.object_geoms[i],)


def _object_facts(scene: Scene, i: int) -> tuple[tuple[int, int, int], tuple, tuple, float]:
    """(inertia_perm, mesh_inertia, mesh_invweight, rest_z) of object i."""
    m = scene.model
    b, g = int(scene.object_bodies[i]), int(scene.object_geoms[i])
    # body inertial frame vs geom frame: a permutation for the symmetric primitives
    rg, rb = np.zeros(9), np.zeros(9)
    mujoco.mju_quat2Mat(rg, m.geom_quat[g])
    mujoco.mju_quat2Mat(rb, m.body_iquat[b])
    rel = rb.reshape(3, 3).T @ rg.reshape(3, 3)  # geom axes expressed in the inertial frame
    perm = tuple(int(k) for k in np.abs(rel).argmax(axis=1))
    mass = float(m.body_mass[b])
    mesh_inertia = tuple(float(x) for x in scene.object_mesh_inertia[i])
    mesh_iw = tuple(float(x) * mass for x in m.body_invweight0[b])
    rest_z = float(m.body_pos[b, 2]) - REF_DZ * i if scene.object_kinds[i] == "mesh" else 0.0
    return perm, mesh_inertia, mesh_iw, rest_z


def scene_facts(scene: Scene) -> SceneFacts:
    """The SceneFacts of a built scene (`sim.scene.build_scene`)."""
    m, c = scene.model, scene.config
    perms, mesh_inertia, mesh_iw, rest_z = zip(*(_object_facts(scene, i)
                                                 for i in range(len(c.objects))), strict=True)
    jnt = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
    ints = lambda a: tuple(int(x) for x in a)  # noqa: E731
    ranges = lambda name: tuple(getattr(o, name) for o in c.objects)  # noqa: E731
    return SceneFacts(
        kinds=tuple(scene.object_kinds), size_ranges=ranges("size_range"),
        capsule_aspect=ranges("capsule_aspect"), mass_ranges=ranges("mass_range"),
        friction_ranges=ranges("friction_range"), xy_ranges=ranges("xy_range"),
        yaw_ranges=ranges("yaw_range"), rest_z=rest_z,
        object_bodies=ints(scene.object_bodies), object_geoms=ints(scene.object_geoms),
        object_all_geoms=ints(np.flatnonzero(scene.geoms.object_index >= 0)),
        compound=tuple(None if body is None else compound_layout(body)
                       for body in scene.object_compound),
        object_qpos_adr=ints(scene.object_qpos_adr), object_dof_adr=ints(scene.object_dof_adr),
        inertia_perm=perms, mesh_inertia=mesh_inertia, mesh_invweight=mesh_iw,
        pusher_qpos_adr=ints(scene.pusher_qpos_adr),
        pusher_dof_adr=tuple(int(m.jnt_dofadr[jnt(n)]) for n in ("x", "y", "z", "yaw")),
        finger_qpos_adr=scene.finger_qpos_adr, finger_dof_adr=int(m.jnt_dofadr[jnt("finger")]),
        finger_body=scene.finger_body, finger_geom=scene.finger_geom,
        finger_site=scene.finger_site, finger_mass=float(m.body_mass[scene.finger_body]),
        force_adr=scene.force_adr, torque_adr=scene.torque_adr, touch_adr=scene.touch_adr,
        nq=m.nq, nv=m.nv, frame_skip=c.frame_skip, frame_dt=c.frame_dt,
        push_gain=c.control.push_gain, contact_label=c.contact_label,
        contact_threshold=c.contact_threshold, touch_threshold=c.touch_threshold,
        workspace_radius=c.workspace_radius, control=c.control)


__all__ = ["CompoundLayout", "SceneFacts", "compound_layout", "scene_facts"]
