"""Rigid bodies made of several geoms: their parts, mass properties and what MJX can collide.

A compound object is one free body whose geoms (boxes, spheres, capsules, convex meshes) sit at
fixed poses in a layout frame drawn at scale 1 (`config.PartConfig`); the whole layout is scaled
by the object's size s. With one density for the body, part k of volume V_k, centre of mass c_k
and inertia tensor J_k about c_k (per unit density) gives the body's

    V = sum_k V_k,   c = sum_k V_k c_k / V,
    J = sum_k [J_k + V_k (|d_k|^2 E - d_k d_k^T)],  d_k = c_k - c     (parallel-axis theorem,
                                                 Steiner; e.g. Goldstein, Classical Mechanics, 5.3)

and its inertia per unit mass J / V. The body frame is put at c, so that the free joint's
translations and rotations decouple (the inverse weights of `rollout` stay 1/m and mean(1/I)),
and its principal axes (the eigenvectors of J) give MuJoCo's `body_iquat`. A uniform scale s
and a mass m turn the unit layout's principal inertia I_1 (per unit mass) into m s^2 I_1 about
the same axes, so per-trajectory sizes need no new eigen-decomposition.

Primitive inertias follow MuJoCo's compiler (`primitive_inertia`); a mesh part's volume, centre
and inertia come from its closed triangle surface (trimesh's mass properties, Mirtich 1996).
Everything here is host-side numpy in float64, except `primitive_inertia`, which also runs on
jax.numpy inside traced rollouts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

_BOX, _SPHERE, _CAPSULE, _MESH = "box", "sphere", "capsule", "mesh"


def capsule_inertia(r: Any, h: Any, mass: Any, xp: Any = np) -> Any:
    """[3] principal inertia (Ixx = Iyy, Izz about the axis) of a capsule, radius r, half-length h.

    MuJoCo's model: a solid cylinder of height 2h plus two solid hemispheres, the hemispheres'
    transverse inertia taken about the centre with offset h + 3r/8 (as in MuJoCo's compiler).
    `xp` is numpy or jax.numpy.
    """
    height = 2.0 * h
    v_cyl = math.pi * r * r * height
    v_sph = 4.0 / 3.0 * math.pi * r ** 3
    rho = mass / (v_cyl + v_sph)
    m_cyl, m_sph = rho * v_cyl, rho * v_sph
    i_axis = m_cyl * r * r / 2 + m_sph * 2 * r * r / 5
    i_trans = (m_cyl * (3 * r * r + height * height) / 12
               + m_sph * (2 * r * r / 5 + height * height / 4 + 3 * height * r / 8))
    return xp.stack([i_trans, i_trans, i_axis])


def primitive_inertia(kind: str, size: Any, mass: Any, xp: Any = np) -> Any:
    """[3] principal inertia in the geom frame of a solid box, sphere or capsule.

    Args:
      kind: "box", "sphere" or "capsule".
      size: [3] MuJoCo geom_size (box half extents; sphere (r, ., .); capsule (r, half_len, .)).
      mass: [] kg.
      xp: numpy or jax.numpy.

    Raises:
      ValueError: another kind.
    """
    if kind == _BOX:
        a2 = size * size
        return mass / 3.0 * xp.stack([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])
    if kind == _SPHERE:
        return xp.full(3, 0.4 * mass * size[0] ** 2)
    if kind == _CAPSULE:
        return capsule_inertia(size[0], size[1], mass, xp)
    raise ValueError(f"kind={kind!r} is invalid; expected 'box', 'sphere' or 'capsule'")


def primitive_volume(kind: str, size: np.ndarray) -> float:
    """Volume (m^3) of a box, sphere or capsule of MuJoCo geom_size `size`."""
    if kind == _BOX:
        return float(8.0 * size[0] * size[1] * size[2])
    if kind == _SPHERE:
        return float(4.0 / 3.0 * math.pi * size[0] ** 3)
    if kind == _CAPSULE:
        r, h = float(size[0]), float(size[1])
        return math.pi * r * r * 2.0 * h + 4.0 / 3.0 * math.pi * r ** 3
    raise ValueError(f"kind={kind!r} is invalid; expected 'box', 'sphere' or 'capsule'")


def quat_to_mat(quat: Any) -> np.ndarray:
    """[3, 3] rotation of a (w, x, y, z) quaternion (normalised first)."""
    q = np.asarray(quat, np.float64)
    q = q / np.linalg.norm(q)
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, q)
    return out.reshape(3, 3)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """[4] (w, x, y, z) quaternion of a rotation matrix."""
    out = np.zeros(4)
    mujoco.mju_mat2Quat(out, np.ascontiguousarray(mat, np.float64).reshape(9))
    return out


# ---------------------------------------------------------------------------- parts


@dataclass(frozen=True, eq=False)
class Part:
    """One resolved part in the layout frame at scale 1 (float64).

    Fields:
      kind: "box", "sphere", "capsule" or "mesh".
      size: [3] MuJoCo geom_size convention (zeros for a mesh).
      pos: [3] the part frame's origin; quat: [4] (w, x, y, z) its orientation (unit).
      vertices: [V, 3] a mesh part's vertices in its own frame, else None; faces: [F, 3] int.
    """

    kind: str
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


def part_from_config(part: Any, vertices: np.ndarray | None = None,
                     faces: np.ndarray | None = None) -> Part:
    """A `Part` from a `config.PartConfig` (mesh parts: the loaded vertices and faces)."""
    size = np.zeros(3)
    size[:len(part.size)] = part.size
    q = np.asarray(part.quat, np.float64)
    return Part(kind=part.kind, size=size, pos=np.asarray(part.pos, np.float64),
                quat=q / np.linalg.norm(q), vertices=vertices, faces=faces)


def _local_mass_properties(part: Part) -> tuple[float, np.ndarray, np.ndarray]:
    """(volume, centre [3], inertia tensor [3, 3] about the centre) per unit density, part frame."""
    if part.kind == _MESH:
        import trimesh

        mesh = trimesh.Trimesh(part.vertices, part.faces, process=False)
        props = mesh.mass_properties  # density 1
        return (float(props["volume"]), np.asarray(props["center_mass"], np.float64),
                np.asarray(props["inertia"], np.float64))
    vol = primitive_volume(part.kind, part.size)
    return vol, np.zeros(3), np.diag(primitive_inertia(part.kind, part.size, vol))


@dataclass(frozen=True, eq=False)
class MassProperties:
    """A compound body's mass properties at scale 1, per unit mass (uniform density).

    Fields:
      volume: [] total volume; part_volume: [P] each part's volume (its share of the mass).
      com: [3] centre of mass in the layout frame.
      inertia: [3] principal inertia per unit mass about the centre of mass.
      iquat: [4] (w, x, y, z) principal axes in the layout frame (MuJoCo's body_iquat).
      tensor: [3, 3] the inertia tensor per unit mass about the centre, layout axes.
    """

    volume: float
    part_volume: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    iquat: np.ndarray
    tensor: np.ndarray


def mass_properties(parts: tuple[Part, ...]) -> MassProperties:
    """Volume, centre of mass and principal inertia of a uniform-density body made of `parts`.

    Overlapping parts count twice (as in MuJoCo's compiler, which sums geom inertias).

    Raises:
      ValueError: no parts, or a part of zero volume.
    """
    if not parts:
        raise ValueError("parts: expected at least one part, got none")
    vols, coms, tensors = [], [], []
    for k, p in enumerate(parts):
        v, c, j = _local_mass_properties(p)
        if not v > 0:
            raise ValueError(f"parts[{k}]: a {p.kind} of volume {v:.3g}; expected a solid with "
                             "positive volume (a mesh must be closed and outward-facing)")
        rot = quat_to_mat(p.quat)
        vols.append(v)
        coms.append(p.pos + rot @ c)
        tensors.append(rot @ j @ rot.T)
    vols_a = np.array(vols)
    total = float(vols_a.sum())
    com = np.sum(vols_a[:, None] * np.array(coms), axis=0) / total
    tensor = np.zeros((3, 3))
    for v, c, j in zip(vols, coms, tensors, strict=True):
        d = c - com
        tensor += j + v * (d @ d * np.eye(3) - np.outer(d, d))
    tensor /= total
    tensor = 0.5 * (tensor + tensor.T)
    evals, evecs = np.linalg.eigh(tensor)
    if np.linalg.det(evecs) < 0:  # a rotation, not a reflection
        evecs[:, 0] = -evecs[:, 0]
    return MassProperties(volume=total, part_volume=vols_a, com=com, inertia=evals,
                          iquat=mat_to_quat(evecs), tensor=tensor)


def _surface_points(part: Part) -> np.ndarray:
    """[K, 3] points in the layout frame whose lowest z and largest radius bound the part."""
    rot = quat_to_mat(part.quat)
    if part.kind == _MESH:
        local = np.asarray(part.vertices, np.float64)
    elif part.kind == _BOX:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        local = signs * part.size
    else:  # sphere / capsule: the segment's ends, widened by the radius below
        h = part.size[1] if part.kind == _CAPSULE else 0.0
        local = np.array([[0.0, 0.0, -h], [0.0, 0.0, h]])
    return local @ rot.T + part.pos


def _radius(part: Part) -> float:
    return float(part.size[0]) if part.kind in (_SPHERE, _CAPSULE) else 0.0


def lowest_z(parts: tuple[Part, ...]) -> float:
    """The lowest z of any part's surface in the layout frame."""
    return min(float(_surface_points(p)[:, 2].min()) - _radius(p) for p in parts)


def rest_height(parts: tuple[Part, ...], centre: np.ndarray) -> float:
    """The height of `centre` [3] above the parts' lowest point: where it rests on a table."""
    return float(centre[2]) - lowest_z(parts)


def bounding_radius(parts: tuple[Part, ...], centre: np.ndarray) -> float:
    """The radius of a sphere about `centre` [3] that holds every part."""
    return max(float(np.linalg.norm(_surface_points(p) - centre, axis=1).max()) + _radius(p)
               for p in parts)


# ---------------------------------------------------------------------------- the compiled body


@dataclass(frozen=True, eq=False)
class CompoundBody:
    """A compound object as compiled, at scale 1: what rollouts need to rescale it.

    At size s and mass m, part k of the object has geom_size s * size[k] (meshes: fixed),
    geom_pos s * pos[k] and geom_rbound s * rbound[k]; the body has inertia m s^2 * inertia
    about its principal axes, its lowest point rest_z * s below its centre of mass and a
    bounding radius radius * s.

    Fields:
      geoms: [P] geom ids of the parts, in layout order.
      kinds: [P] part kinds.
      size: [P, 3]; pos: [P, 3] (body frame: the centre of mass is the origin); rbound: [P].
      inertia: [3] principal inertia per unit mass.
      rest_z: [] the centre of mass's height above the table when resting, at s = 1.
      radius: [] bounding radius about the centre of mass, at s = 1.
      scalable: False when a part is a mesh (its size is fixed: s is always the nominal one).
    """

    geoms: tuple[int, ...]
    kinds: tuple[str, ...]
    size: np.ndarray
    pos: np.ndarray
    rbound: np.ndarray
    inertia: np.ndarray
    rest_z: float
    radius: float
    scalable: bool


# ---------------------------------------------------------------------------- MJX collisions


def check_mjx_collisions(model: mujoco.MjModel, object_geoms: dict[int, int]) -> None:
    """Raises if MJX has no collision function for a geom pair that involves an object's geom.

    Args:
      model: the compiled scene.
      object_geoms: {geom id: object index} of every object geom (all parts).

    Raises:
      ValueError: naming the object, the geom, the other geom and their types.
    """
    try:  # MJX's own pair enumeration and collision table (private API, used only here)
        from mujoco.mjx._src import collision_driver as cd
    except ImportError:  # pragma: no cover - mjx.put_model still rejects such a scene
        return
    name = lambda g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"
    kind = lambda g: mujoco.mjtGeom(int(model.geom_type[g])).name.removeprefix("mjGEOM_").lower()
    for g1, g2, _ in cd.geom_pairs(model):
        if g1 not in object_geoms and g2 not in object_geoms:
            continue
        t1, t2 = sorted((int(model.geom_type[g1]), int(model.geom_type[g2])))
        if not cd.has_collision_fn(cd.GeomType(t1), cd.GeomType(t2)):
            g, other = (g1, g2) if g1 in object_geoms else (g2, g1)
            raise ValueError(f"objects[{object_geoms[g]}]: MJX cannot collide its {kind(g)} "
                             f"geom {name(g)!r} with the {kind(other)} geom {name(other)!r}; "
                             "use boxes, spheres, capsules or convex meshes")


__all__ = ["CompoundBody", "MassProperties", "Part", "bounding_radius", "capsule_inertia",
           "check_mjx_collisions", "lowest_z", "mass_properties", "mat_to_quat",
           "part_from_config", "primitive_inertia", "primitive_volume", "quat_to_mat",
           "rest_height"]
