"""Triangle meshes of every geom, packed into one padded table that is linear in geom sizes.

Object sizes are randomized per trajectory, so a vertex is stored as a linear function of its
geom's size vector s = geom_size[g] (MuJoCo's [3] size):  v = basis @ s + offset, in the geom's
own frame (MuJoCo's geom frame: the long axis of capsules and cylinders is z). One table then
serves every trajectory:

  box       half-extents per axis      v = diag(unit_box_vertex) @ s
  sphere    radius s0                  v = s0 * unit
  ellipsoid semi-axes per axis          v = diag(unit_sphere_vertex) @ s
  capsule   radius s0, half-length s1  v = s0 * (radial + cap offset) + s1 * (0, 0, +-1)
  cylinder  radius s0, half-length s1  v = s0 * (x, y, 0) + s1 * (0, 0, z)
  plane     half-sizes s0, s1          v = (s0 x, s1 y, 0); an infinite plane (size 0) gets a fixed
                                       patch of RenderConfig.table_half_extent (offset only)
  mesh      fixed vertices             v = offset (MuJoCo's re-centred mesh_vert)

The unit shapes are trimesh primitives, which match MuJoCo's surfaces (MJX-NOTES.md, "Geometry
for rendering"): box(extents=2), icosphere(subdivisions), capsule(height=2, radius=1),
cylinder(radius=1, height=2).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh

from contactjax._types import Array
from contactjax.config import RenderConfig
from contactjax.sim.scene import GeomInfo, Role

_T = mujoco.mjtGeom


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MeshTable:
    """All rendered triangles of a scene, padded to F faces over V vertices, G geoms.

    Fields (pytree leaves):
      basis: [V, 3, 3] float32, vertex = basis @ geom_size[vert_geom] + offset (geom frame).
      offset: [V, 3] float32.
      vert_geom: [V] int32, the geom each vertex belongs to.
      faces: [F, 3] int32, vertex indices (padding faces index vertex 0 three times).
      face_geom: [F] int32, geom of each face (0 for padding; use face_mask).
      face_mask: [F] bool, False for padding faces.
      geom_rgb: [G, 3] float32 colour in [0, 1].
      geom_checker: [G] bool, geoms drawn with a checkerboard (planes: the table).
      geom_role: [G] int32 `Role` values.
      geom_body: [G] int32 body id of each geom.
    Static:
      n_faces_real: number of real (unpadded) faces.
      max_body: the largest body id of any geom (states need more bodies than this).
    """

    basis: Array
    offset: Array
    vert_geom: Array
    faces: Array
    face_geom: Array
    face_mask: Array
    geom_rgb: Array
    geom_checker: Array
    geom_role: Array
    geom_body: Array
    n_faces_real: int = dataclasses.field(metadata=dict(static=True))
    max_body: int = dataclasses.field(default=0, metadata=dict(static=True))

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_geoms(self) -> int:
        return int(self.geom_rgb.shape[0])


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _primitive(gtype: int, size: np.ndarray, cfg: RenderConfig, geom: int,
               info: GeomInfo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(basis [V,3,3], offset [V,3], faces [F,3]) of one geom in its own frame."""
    if gtype == _T.mjGEOM_BOX:
        v, f = _unit_box()
        basis = np.zeros((len(v), 3, 3))
        for a in range(3):
            basis[:, a, a] = v[:, a]
        return basis, np.zeros((len(v), 3)), f
    if gtype in (_T.mjGEOM_SPHERE, _T.mjGEOM_ELLIPSOID):
        m = trimesh.creation.icosphere(subdivisions=cfg.sphere_subdivisions, radius=1.0)
        v = np.asarray(m.vertices)
        basis = np.zeros((len(v), 3, 3))
        if gtype == _T.mjGEOM_SPHERE:
            basis[:, :, 0] = v
        else:
            for a in range(3):
                basis[:, a, a] = v[:, a]
        return basis, np.zeros((len(v), 3)), np.asarray(m.faces)
    if gtype == _T.mjGEOM_CAPSULE:
        n = cfg.capsule_segments
        m = trimesh.creation.capsule(height=2.0, radius=1.0, count=[n, max(n // 2, 2)])
        v = np.asarray(m.vertices)
        # With radius 1 and half-length 1 every vertex lies on a hemisphere cap (|z| >= 1):
        # v = radial (unit hemisphere point) + sign(z) * half_length.
        sign = np.sign(v[:, 2])
        if np.any(sign == 0):  # pragma: no cover - trimesh puts no vertex on the equator
            raise RuntimeError("unexpected capsule vertex at z = 0")
        basis = np.zeros((len(v), 3, 3))
        basis[:, :, 0] = v - np.stack([0 * sign, 0 * sign, sign], axis=1)
        basis[:, 2, 1] = sign
        return basis, np.zeros((len(v), 3)), np.asarray(m.faces)
    if gtype == _T.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=1.0, height=2.0, sections=cfg.capsule_segments)
        v = np.asarray(m.vertices)
        basis = np.zeros((len(v), 3, 3))
        basis[:, 0, 0] = v[:, 0]
        basis[:, 1, 0] = v[:, 1]
        basis[:, 2, 1] = v[:, 2]
        return basis, np.zeros((len(v), 3)), np.asarray(m.faces)
    if gtype == _T.mjGEOM_PLANE:
        v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
        f = np.array([[0, 1, 2], [0, 2, 3]])
        basis = np.zeros((4, 3, 3))
        offset = np.zeros((4, 3))
        if size[0] > 0 and size[1] > 0:
            basis[:, 0, 0] = v[:, 0]
            basis[:, 1, 1] = v[:, 1]
        else:  # MuJoCo's infinite plane: a finite patch stands in for it
            offset = v * cfg.table_half_extent
        return basis, offset, f
    if gtype == _T.mjGEOM_MESH:
        v = info.mesh_vertices[geom]
        f = info.mesh_faces[geom]
        return np.zeros((len(v), 3, 3)), np.asarray(v, np.float64), np.asarray(f)
    raise ValueError(f"geom {geom}: type {gtype} ({_T(gtype).name}) cannot be rendered; "
                     "expected box, sphere, ellipsoid, capsule, cylinder, plane or mesh")


def build_mesh_table(info: GeomInfo, cfg: RenderConfig, pad_to: int = 64) -> MeshTable:
    """Packs the triangles of every rendered geom of a scene.

    Geoms with role HIDDEN are skipped. Faces are padded to a multiple of `pad_to` so that
    scenes of similar size share compiled programs and the triangle axis vectorizes evenly.

    Args:
      info: the scene's `GeomInfo` (from `sim.scene.describe_geoms`).
      cfg: the render config (tessellation, table patch size).
      pad_to: face-count multiple, >= 1.

    Returns:
      The `MeshTable`.

    Raises:
      ValueError: on an unsupported geom type, a bad `pad_to`, or a scene with nothing to render.
    """
    if not isinstance(pad_to, int) or pad_to < 1:
        raise ValueError(f"pad_to={pad_to!r} is invalid; expected a positive int")
    bases, offsets, vgeom, faces, fgeom = [], [], [], [], []
    nv = 0
    for g in range(info.n_geoms):
        if info.role[g] == Role.HIDDEN:
            continue
        b, o, f = _primitive(int(info.type[g]), info.size[g], cfg, g, info)
        bases.append(b)
        offsets.append(o)
        vgeom.append(np.full(len(b), g))
        faces.append(np.asarray(f, np.int64) + nv)
        fgeom.append(np.full(len(f), g))
        nv += len(b)
    if not faces:
        raise ValueError("info: no geom to render (all HIDDEN)")
    faces_a = np.concatenate(faces)
    n_real = len(faces_a)
    n_pad = -n_real % pad_to
    faces_a = np.concatenate([faces_a, np.zeros((n_pad, 3), np.int64)])
    face_geom = np.concatenate([*fgeom, np.zeros(n_pad, np.int64)])
    mask = np.arange(len(faces_a)) < n_real
    checker = info.type == _T.mjGEOM_PLANE
    return MeshTable(
        basis=jnp.asarray(np.concatenate(bases), jnp.float32),
        offset=jnp.asarray(np.concatenate(offsets), jnp.float32),
        vert_geom=jnp.asarray(np.concatenate(vgeom), jnp.int32),
        faces=jnp.asarray(faces_a, jnp.int32),
        face_geom=jnp.asarray(face_geom, jnp.int32),
        face_mask=jnp.asarray(mask),
        geom_rgb=jnp.asarray(info.rgba[:, :3], jnp.float32),
        geom_checker=jnp.asarray(checker),
        geom_role=jnp.asarray(info.role, jnp.int32),
        geom_body=jnp.asarray(info.body, jnp.int32),
        n_faces_real=int(n_real),
        max_body=int(np.max(info.body)),
    )


def local_vertices(table: MeshTable, geom_size: Array) -> Array:
    """Vertices in their geom frames for given sizes.

    Args:
      table: the mesh table.
      geom_size: [G, 3] per-geom sizes (MuJoCo's geom_size, possibly randomized).

    Returns:
      [V, 3] float32 vertices, each in its own geom's frame.
    """
    s = geom_size[table.vert_geom]
    return jnp.einsum("vij,vj->vi", table.basis, s) + table.offset


def world_vertices(table: MeshTable, geom_size: Array, geom_xpos: Array,
                   geom_xmat: Array) -> tuple[Array, Array]:
    """Vertices in the world: R_g @ local + p_g.

    Args:
      table: the mesh table.
      geom_size: [G, 3]; geom_xpos: [G, 3]; geom_xmat: [G, 3, 3] (MuJoCo's, rows x cols).

    Returns:
      world: [V, 3] and local: [V, 3] float32.
    """
    local = local_vertices(table, geom_size)
    rot = geom_xmat[table.vert_geom]
    world = jnp.einsum("vij,vj->vi", rot, local) + geom_xpos[table.vert_geom]
    return world, local


def trimesh_of_geom(table: MeshTable, geom: int, geom_size: np.ndarray) -> trimesh.Trimesh:
    """The geom-frame trimesh of one geom at the given sizes (for inspection and tests).

    Args:
      table: the mesh table; geom: the geom id; geom_size: [G, 3].
    """
    local = np.asarray(local_vertices(table, jnp.asarray(geom_size, jnp.float32)))
    vg = np.asarray(table.vert_geom)
    mask = np.asarray(table.face_mask) & (np.asarray(table.face_geom) == geom)
    faces = np.asarray(table.faces)[mask]
    idx = np.flatnonzero(vg == geom)
    remap = np.full(len(vg), -1)
    remap[idx] = np.arange(len(idx))
    return trimesh.Trimesh(vertices=local[idx], faces=remap[faces], process=False)


__all__ = ["MeshTable", "build_mesh_table", "local_vertices", "trimesh_of_geom",
           "world_vertices"]
