"""The pusher scene: the static geometry description that the renderer consumes.

`GeomInfo` is the contract between `sim/` and `render/`: for every geom of an `MjModel`, its type,
nominal size, body, role (table / manipulator / object), colour and, for mesh geoms, the vertices
and faces in the geom's own frame (MuJoCo re-centres and re-orients a mesh file's vertices, so they
are read back from the compiled model, not from the file).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import mujoco
import numpy as np


class Role(enum.IntEnum):
    """What a geom is, for masks: the table, the manipulator (pusher + finger), an object."""

    TABLE = 0
    MANIPULATOR = 1
    OBJECT = 2
    HIDDEN = 3  # not rendered (e.g. collision-only helpers)


@dataclass(frozen=True, eq=False)
class GeomInfo:
    """Static per-geom description, G = model.ngeom.

    Fields:
      type: [G] int, mujoco.mjtGeom values.
      size: [G, 3] float, MuJoCo's nominal geom_size (per-trajectory sizes come with rollouts).
      body: [G] int, body id of each geom.
      role: [G] int, `Role` values.
      object_index: [G] int, index into SimConfig.objects, -1 for non-object geoms.
      rgba: [G, 4] float in [0, 1].
      mesh_vertices: G entries, [V, 3] float vertices in the geom frame for mesh geoms, else None.
      mesh_faces: G entries, [F, 3] int faces for mesh geoms, else None.
    """

    type: np.ndarray
    size: np.ndarray
    body: np.ndarray
    role: np.ndarray
    object_index: np.ndarray
    rgba: np.ndarray
    mesh_vertices: tuple[np.ndarray | None, ...]
    mesh_faces: tuple[np.ndarray | None, ...]

    @property
    def n_geoms(self) -> int:
        return int(self.type.shape[0])


def describe_geoms(model: mujoco.MjModel, role: np.ndarray,
                   object_index: np.ndarray | None = None) -> GeomInfo:
    """Reads the static geometry table of `model`.

    Args:
      model: a compiled MjModel.
      role: [ngeom] int `Role` per geom.
      object_index: [ngeom] int object index per geom (-1 if none); default all -1.

    Raises:
      ValueError: if `role` or `object_index` has the wrong length or `role` holds unknown values.
    """
    g = model.ngeom
    role = np.asarray(role, dtype=np.int32)
    if role.shape != (g,):
        raise ValueError(f"role: expected shape ({g},) (one per geom), got {role.shape}")
    if not np.isin(role, [r.value for r in Role]).all():
        raise ValueError(f"role: values must be Role members {[r.value for r in Role]}, "
                         f"got {sorted(set(role.tolist()))}")
    if object_index is None:
        object_index = np.full(g, -1, np.int32)
    object_index = np.asarray(object_index, dtype=np.int32)
    if object_index.shape != (g,):
        raise ValueError(f"object_index: expected shape ({g},), got {object_index.shape}")
    verts: list[np.ndarray | None] = []
    faces: list[np.ndarray | None] = []
    for i in range(g):
        if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = model.geom_dataid[i]
            va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
            verts.append(np.array(model.mesh_vert[va:va + vn], dtype=np.float64))
            faces.append(np.array(model.mesh_face[fa:fa + fn], dtype=np.int32))
        else:
            verts.append(None)
            faces.append(None)
    return GeomInfo(
        type=np.array(model.geom_type, dtype=np.int32),
        size=np.array(model.geom_size, dtype=np.float64),
        body=np.array(model.geom_bodyid, dtype=np.int32),
        role=role,
        object_index=object_index,
        rgba=np.array(model.geom_rgba, dtype=np.float64),
        mesh_vertices=tuple(verts),
        mesh_faces=tuple(faces),
    )
