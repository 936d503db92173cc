"""The simulator's configs (contactjax/sim): objects and their shapes, the camera, the control
generators and the MJX scene."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass
from typing import Literal

from contactjax.config._fields import (
    check_fields,
    choice,
    fail,
    instance,
    integer,
    pair,
    real,
    vector,
)

# ---------------------------------------------------------------------------- object shapes
# The parts of compound objects, the convex decomposition of non-convex meshes and the named
# shapes. Defined before ObjectConfig, whose defaults hold them.

# MJX 3.17 has no cylinder-box, cylinder-mesh or ellipsoid-box collision (MJX-NOTES.md); the
# pusher finger is a capsule and the table a plane, so parts are limited to what collides.
PART_KINDS = ("box", "sphere", "capsule", "mesh")
# Numbers in PartConfig.size per kind: box (hx, hy, hz), sphere (r,), capsule (r, half_length).
_PART_SIZE_LEN = {"box": 3, "sphere": 1, "capsule": 2, "mesh": 0}
MAX_PARTS = 16  # geoms of one compound object (each adds MJX collision pairs)


def _no_mjx_collision(owner: str, kinds: tuple[str, ...], kind: str) -> None:
    """The kinds MJX cannot collide here get their own reason (before the fields' checks)."""
    if kind in ("cylinder", "ellipsoid"):
        fail(owner, "kind", kind, f"one of {kinds}: MJX cannot collide a {kind} with the "
             "box/mesh geoms of this scene")


@dataclass(frozen=True)
class PartConfig:
    """One geom of a compound object, placed in the object's layout frame.

    The layout is drawn at scale 1 and the whole of it is scaled by the object's size s (metres,
    drawn per trajectory from ObjectConfig.size_range): sizes and positions are in units of s, so
    a box part of size (1, 0.25, 0.5) at pos (0, 0.75, 0) is a 2s x 0.5s x s box centred at
    (0, 0.75 s, 0). The layout frame's z is up; the object rests on its lowest point.

    kind: "box", "sphere", "capsule" or "mesh" (a convex mesh; MJX collides its convex hull).
    size: box (hx, hy, hz) half extents; sphere (r,); capsule (r, half_length), axis along the
      part's z; mesh: () (its file's vertices are in layout units).
    pos: the part's centre (a mesh: its file's origin) in the layout frame.
    quat: (w, x, y, z) the part's orientation in the layout frame (normalised on use).
    mesh_file: the mesh file of a kind="mesh" part.
    """

    kind: str = choice(MISSING, PART_KINDS)
    size: tuple[float, ...] = real((), gt=0.0, le=100.0)
    pos: tuple[float, float, float] = vector((0.0, 0.0, 0.0), 3, ge=-100.0, le=100.0)
    quat: tuple[float, float, float, float] = vector((1.0, 0.0, 0.0, 0.0), 4)
    mesh_file: str | None = None

    def __post_init__(self):
        o = "PartConfig"
        _no_mjx_collision(o, PART_KINDS, self.kind)
        check_fields(self)
        n = _PART_SIZE_LEN[self.kind]
        if not (isinstance(self.size, tuple) and len(self.size) == n):
            fail(o, "size", self.size, f"a tuple of {n} numbers for kind={self.kind!r}")
        if math.hypot(*self.quat) < 1e-6:
            fail(o, "quat", self.quat, "a non-zero quaternion (w, x, y, z)")
        if self.kind == "mesh":
            if not self.mesh_file:
                fail(o, "mesh_file", self.mesh_file, "a path to a mesh file when kind='mesh'")
        elif self.mesh_file is not None:
            fail(o, "mesh_file", self.mesh_file, "None unless kind='mesh'")


@dataclass(frozen=True)
class DecompositionConfig:
    """How a non-convex mesh object becomes convex parts (MJX collides a mesh as its hull).

    method: "coacd" (approximate convex decomposition, Wei et al., "Approximate convex
      decomposition for 3D meshes with collision-aware concavity and tree search", SIGGRAPH
      2022; needs the `mesh` extra: pip install 'contactjax[mesh]'), "hull" (the mesh's convex
      hull, one part: it fills every concavity, so only on request) or "none" (a non-convex mesh
      is an error). A convex mesh is used as it is whatever the method.
    max_parts: the most convex parts (CoACD merges down to it); each part is an MJX mesh geom,
      and MJX's mesh collisions cost compile time and speed (MJX-NOTES.md).
    threshold: CoACD's concavity threshold, in (0, 1]: smaller gives more, tighter parts.
    max_part_vertices: vertices per part's hull (CoACD decimates down to it).
    preprocess: CoACD's manifold pre-processing: "auto" (when the mesh is not manifold), "on",
      "off".
    seed: CoACD's random seed.
    Decompositions are cached on disk (`contactjax.sim.decompose`), keyed by the mesh's content
    and these settings.
    """

    method: str = choice("coacd", ("coacd", "hull", "none"))
    max_parts: int = integer(8, ge=1, le=MAX_PARTS)
    threshold: float = real(0.05, gt=0.0, le=1.0)
    max_part_vertices: int = integer(64, ge=4, le=4096)
    preprocess: str = choice("auto", ("auto", "on", "off"))
    seed: int = integer(0, ge=0, le=2**31 - 1)

    def __post_init__(self):
        check_fields(self)


# Named layouts for ObjectConfig(kind="compound", shape=...), in units of the object's size s:
# a T of Push-T's proportions (a 4 x 1 bar on a 1 x 3 stem, 2s wide and 2s tall) and an L with
# arms of unequal length (2s and 1.5s), both s thick, lying flat.
SHAPES: dict[str, tuple[PartConfig, ...]] = {
    "T": (PartConfig("box", (1.0, 0.25, 0.5), pos=(0.0, 0.75, 0.0)),
          PartConfig("box", (0.25, 0.75, 0.5), pos=(0.0, -0.25, 0.0))),
    "L": (PartConfig("box", (0.25, 1.0, 0.5), pos=(-0.75, 0.0, 0.0)),
          PartConfig("box", (0.75, 0.25, 0.5), pos=(0.25, -0.75, 0.0))),
}


# ---------------------------------------------------------------------------- the scene

# what collides in MJX (PART_KINDS), alone or as the parts of a compound
SUPPORTED_OBJECTS = (*PART_KINDS, "compound")


@dataclass(frozen=True)
class ObjectConfig:
    """One free object on the table, randomized per trajectory within the given ranges.

    size_range: half-extents in metres. box: (sx, sy, sz) half sizes drawn per axis from the
      range; sphere: radius; capsule: (radius, half-length) with the half-length drawn from
      `size_range` scaled by `capsule_aspect`; mesh: a uniform scale applied to the mesh file's
      vertices (a mesh's scale is fixed: low == high required, MJX precomputes its convex hull);
      compound: the size s that scales the whole layout (`PartConfig`), one draw per trajectory,
      so the parts keep their layout (fixed, low == high, when a part is a mesh).
    kind="compound": one free body of several geoms, its layout named by `shape` (a key of
      `SHAPES`: "T", "L") or given as `parts` (exactly one of the two); its mass is spread over
      the parts by volume (uniform density) and its inertia follows from them.
    decomposition: kind="mesh" only matters for a non-convex mesh: how it becomes convex parts
      (then the object is a compound of mesh parts).
    """

    kind: str = choice("box", SUPPORTED_OBJECTS)
    size_range: tuple[float, float] = pair((0.03, 0.05), gt=0.005, le=0.5)
    capsule_aspect: float = real(1.5, ge=0.1, le=10.0)
    mass_range: tuple[float, float] = pair((0.1, 0.3), gt=0.0, le=100.0)
    friction_range: tuple[float, float] = pair((0.4, 0.8), gt=0.0, le=5.0)
    # Initial xy position (metres, table frame) and yaw (radians) ranges.
    xy_range: tuple[float, float] = pair((-0.08, 0.08), ge=-1.0, le=1.0)
    yaw_range: tuple[float, float] = pair((-math.pi, math.pi), ge=-2 * math.pi, le=2 * math.pi)
    mesh_file: str | None = None
    rgba: tuple[float, float, float, float] = vector((0.85, 0.35, 0.15, 1.0), 4, ge=0.0, le=1.0)
    shape: str | None = choice(None, tuple(SHAPES), optional=True)
    parts: tuple[PartConfig, ...] = ()
    decomposition: DecompositionConfig = instance(DecompositionConfig(), DecompositionConfig)

    def __post_init__(self):
        o = "ObjectConfig"
        self._check_layout()
        _no_mjx_collision(o, SUPPORTED_OBJECTS, self.kind)
        check_fields(self)
        if self.kind == "mesh":
            if not self.mesh_file:
                fail(o, "mesh_file", self.mesh_file, "a path to a mesh file when kind='mesh'")
            if self.size_range[0] != self.size_range[1]:
                fail(o, "size_range", self.size_range,
                     "low == high for a mesh (its scale cannot vary per trajectory)")
        elif self.mesh_file is not None:
            fail(o, "mesh_file", self.mesh_file, "None unless kind='mesh'")
        if self.kind == "compound" and self.fixed_size:
            if self.size_range[0] != self.size_range[1]:
                fail(o, "size_range", self.size_range,
                     "low == high for a compound with mesh parts (a mesh's scale is fixed)")

    def _check_layout(self) -> None:
        o = "ObjectConfig"
        if self.kind != "compound":
            if self.shape is not None or self.parts:
                name = "shape" if self.shape is not None else "parts"
                fail(o, name, getattr(self, name), "unset unless kind='compound'")
            return
        if (self.shape is None) == (not self.parts):
            fail(o, "shape", self.shape,
                 f"exactly one of shape (one of {sorted(SHAPES)}) or parts for kind='compound'")
        if self.shape is not None:
            return
        if not (isinstance(self.parts, tuple)
                and all(isinstance(p, PartConfig) for p in self.parts)):
            fail(o, "parts", self.parts, "a tuple of PartConfig")
        if len(self.parts) > MAX_PARTS:
            fail(o, "parts", f"{len(self.parts)} parts", f"at most {MAX_PARTS} parts")

    @property
    def layout(self) -> tuple[PartConfig, ...]:
        """A compound object's parts: SHAPES[shape] or `parts` (() for other kinds)."""
        return SHAPES[self.shape] if self.shape is not None else self.parts

    @property
    def fixed_size(self) -> bool:
        """Whether the object's scale cannot vary per trajectory (it is or holds a mesh)."""
        return self.kind == "mesh" or any(p.kind == "mesh" for p in self.layout)


@dataclass(frozen=True)
class CameraConfig:
    """The fixed RGB-D camera: its position, the point it looks at, vertical field of view."""

    pos: tuple[float, float, float] = vector((0.45, -0.45, 0.55), 3)
    target: tuple[float, float, float] = vector((0.0, 0.0, 0.02), 3)
    fovy_deg: float = real(45.0, ge=1.0, le=170.0)

    def __post_init__(self):
        check_fields(self)
        if self.pos == self.target:
            fail("CameraConfig", "target", self.target, "a point different from pos")


@dataclass(frozen=True)
class ControlConfig:
    """Control generators: a mix of smooth random (OU) and scripted approach-and-push.

    p_scripted: probability that a trajectory is scripted approach-and-push (else OU).
    ou_theta (1/s), ou_sigma: Ornstein-Uhlenbeck mean reversion and noise scale, in control units.
    push_noise: std of the noise added to the scripted controls, in control units.
    """

    p_scripted: float = real(0.7, ge=0.0, le=1.0)
    ou_theta: float = real(2.0, ge=0.0, le=1e3)
    ou_sigma: float = real(0.8, ge=0.0, le=10.0)
    push_noise: float = real(0.15, ge=0.0, le=10.0)
    push_gain: float = real(6.0, ge=0.0, le=1e3)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class SimConfig:
    """The MJX pusher scene and its rollouts.

    timestep: physics step (s); frame_skip: physics steps per recorded frame (controls are held
    constant between frames), so the frame interval is timestep * frame_skip.
    contact_threshold: threshold (N) on the finger force-sensor magnitude with the no-contact
    baseline removed; touch_threshold: threshold (N) of the fingertip touch sensor.
    """

    timestep: float = real(0.005, ge=1e-4, le=0.05)
    frame_skip: int = integer(5, ge=1, le=1000)
    objects: tuple[ObjectConfig, ...] = (ObjectConfig(),)
    camera: CameraConfig = CameraConfig()
    control: ControlConfig = ControlConfig()
    # N per unit control on the slide joints
    actuator_force: float = real(8.0, gt=0.0, le=200.0)
    yaw_torque: float = real(0.3, gt=0.0, le=20.0)  # N m per unit control
    finger_torque: float = real(0.15, gt=0.0, le=5.0)  # N m per unit control
    finger_damping: float = real(0.002, ge=0.0, le=1.0)  # N m s / rad, passive
    solver_iterations: int = integer(4, ge=1, le=100)
    ls_iterations: int = integer(8, ge=1, le=100)
    contact_label: Literal["force", "touch"] = choice("force")
    contact_threshold: float = real(0.1, gt=0.0, le=100.0)
    touch_threshold: float = real(0.01, gt=0.0, le=100.0)
    # an object farther than this from the centre is "off the table"
    workspace_radius: float = real(0.35, ge=0.05, le=5.0)

    def __post_init__(self):
        o = "SimConfig"
        check_fields(self)
        if not (isinstance(self.objects, tuple) and self.objects
                and all(isinstance(x, ObjectConfig) for x in self.objects)):
            fail(o, "objects", self.objects, "a non-empty tuple of ObjectConfig")
        if len(self.objects) > 4:
            fail(o, "objects", f"{len(self.objects)} objects", "at most 4 objects")

    @property
    def frame_dt(self) -> float:
        """Seconds between recorded frames."""
        return self.timestep * self.frame_skip
