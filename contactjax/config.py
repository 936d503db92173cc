"""Frozen, hashable, validated configuration for every stage of the data path.

Each stage has one dataclass; `Config` bundles them. Every field is checked on construction
and a bad value raises `ValueError` naming the field, the value and the valid range. Configs
are hashable, so they can be static arguments of `jax.jit`; they round-trip through JSON.

Presets: `quick` (a 2-core CPU, minutes), `cpu` (a 2-core CPU, under an hour, staged training)
and `paper` (one GPU).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

_C = TypeVar("_C")


# ---------------------------------------------------------------------------- validation helpers


def _fail(owner: str, name: str, value: Any, valid: str) -> None:
    raise ValueError(f"{owner}.{name}={value!r} is invalid; expected {valid}")


def _check_range(owner, name, value, lo=-math.inf, hi=math.inf, *, lo_open=False, hi_open=False):
    """Checks lo <= value <= hi (or strict where open); value may be a number or a sequence."""
    values = value if isinstance(value, tuple | list) else (value,)
    for v in values:
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            _fail(owner, name, value, f"a finite number in {_interval(lo, hi, lo_open, hi_open)}")
        below = v <= lo if lo_open else v < lo
        above = v >= hi if hi_open else v > hi
        if below or above:
            _fail(owner, name, value, f"a value in {_interval(lo, hi, lo_open, hi_open)}")


def _interval(lo, hi, lo_open, hi_open) -> str:
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def _check_pair(owner, name, value, lo=-math.inf, hi=math.inf, *, lo_open=False):
    """A (low, high) range with low <= high, both inside [lo, hi]."""
    if not (isinstance(value, tuple) and len(value) == 2):
        _fail(owner, name, value, "a (low, high) pair")
    _check_range(owner, name, value, lo, hi, lo_open=lo_open)
    if value[0] > value[1]:
        _fail(owner, name, value, "low <= high")


def _check_vec(owner, name, value, n):
    if not (isinstance(value, tuple) and len(value) == n):
        _fail(owner, name, value, f"a tuple of {n} numbers")
    _check_range(owner, name, value)


def _check_choice(owner, name, value, choices):
    if value not in choices:
        _fail(owner, name, value, f"one of {sorted(choices)}")


def _check_int(owner, name, value, lo=-math.inf, hi=math.inf):
    if not isinstance(value, int) or isinstance(value, bool):
        _fail(owner, name, value, f"an integer in [{lo}, {hi}]")
    _check_range(owner, name, value, lo, hi)


# ---------------------------------------------------------------------------- object shapes
# The parts of compound objects, the convex decomposition of non-convex meshes and the named
# shapes. Defined before ObjectConfig, whose defaults hold them.

# MJX 3.17 has no cylinder-box, cylinder-mesh or ellipsoid-box collision (MJX-NOTES.md); the
# pusher finger is a capsule and the table a plane, so parts are limited to what collides.
PART_KINDS = ("box", "sphere", "capsule", "mesh")
# Numbers in PartConfig.size per kind: box (hx, hy, hz), sphere (r,), capsule (r, half_length).
_PART_SIZE_LEN = {"box": 3, "sphere": 1, "capsule": 2, "mesh": 0}
MAX_PARTS = 16  # geoms of one compound object (each adds MJX collision pairs)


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

    kind: str
    size: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mesh_file: str | None = None

    def __post_init__(self):
        o = "PartConfig"
        if self.kind not in PART_KINDS:
            why = (f": MJX cannot collide a {self.kind} with the box/mesh geoms of this scene"
                   if self.kind in ("cylinder", "ellipsoid") else "")
            _fail(o, "kind", self.kind, f"one of {PART_KINDS}{why}")
        n = _PART_SIZE_LEN[self.kind]
        if not (isinstance(self.size, tuple) and len(self.size) == n):
            _fail(o, "size", self.size, f"a tuple of {n} numbers for kind={self.kind!r}")
        _check_range(o, "size", self.size, 0.0, 100.0, lo_open=True)
        _check_vec(o, "pos", self.pos, 3)
        _check_range(o, "pos", self.pos, -100.0, 100.0)
        _check_vec(o, "quat", self.quat, 4)
        if math.hypot(*self.quat) < 1e-6:
            _fail(o, "quat", self.quat, "a non-zero quaternion (w, x, y, z)")
        if self.kind == "mesh":
            if not self.mesh_file:
                _fail(o, "mesh_file", self.mesh_file, "a path to a mesh file when kind='mesh'")
        elif self.mesh_file is not None:
            _fail(o, "mesh_file", self.mesh_file, "None unless kind='mesh'")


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

    method: str = "coacd"
    max_parts: int = 8
    threshold: float = 0.05
    max_part_vertices: int = 64
    preprocess: str = "auto"
    seed: int = 0

    def __post_init__(self):
        o = "DecompositionConfig"
        _check_choice(o, "method", self.method, {"coacd", "hull", "none"})
        _check_int(o, "max_parts", self.max_parts, 1, MAX_PARTS)
        _check_range(o, "threshold", self.threshold, 0.0, 1.0, lo_open=True)
        _check_int(o, "max_part_vertices", self.max_part_vertices, 4, 4096)
        _check_choice(o, "preprocess", self.preprocess, {"auto", "on", "off"})
        _check_int(o, "seed", self.seed, 0, 2**31 - 1)


# Named layouts for ObjectConfig(kind="compound", shape=...), in units of the object's size s:
# a T of Push-T's proportions (a 4 x 1 bar on a 1 x 3 stem, 2s wide and 2s tall) and an L with
# arms of unequal length (2s and 1.5s), both s thick, lying flat.
SHAPES: dict[str, tuple[PartConfig, ...]] = {
    "T": (PartConfig("box", (1.0, 0.25, 0.5), pos=(0.0, 0.75, 0.0)),
          PartConfig("box", (0.25, 0.75, 0.5), pos=(0.0, -0.25, 0.0))),
    "L": (PartConfig("box", (0.25, 1.0, 0.5), pos=(-0.75, 0.0, 0.0)),
          PartConfig("box", (0.75, 0.25, 0.5), pos=(0.25, -0.75, 0.0))),
}


# ---------------------------------------------------------------------------- stage configs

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

    kind: str = "box"
    size_range: tuple[float, float] = (0.03, 0.05)
    capsule_aspect: float = 1.5
    mass_range: tuple[float, float] = (0.1, 0.3)
    friction_range: tuple[float, float] = (0.4, 0.8)
    # Initial xy position (metres, table frame) and yaw (radians) ranges.
    xy_range: tuple[float, float] = (-0.08, 0.08)
    yaw_range: tuple[float, float] = (-math.pi, math.pi)
    mesh_file: str | None = None
    rgba: tuple[float, float, float, float] = (0.85, 0.35, 0.15, 1.0)
    shape: str | None = None
    parts: tuple[PartConfig, ...] = ()
    decomposition: DecompositionConfig = DecompositionConfig()

    def __post_init__(self):
        o = "ObjectConfig"
        self._check_layout()
        if self.kind not in SUPPORTED_OBJECTS:
            if self.kind in ("cylinder", "ellipsoid"):
                _fail(o, "kind", self.kind,
                      f"one of {SUPPORTED_OBJECTS}: MJX cannot collide a {self.kind} with the "
                      "box/mesh geoms of this scene")
            _fail(o, "kind", self.kind, f"one of {SUPPORTED_OBJECTS}")
        _check_pair(o, "size_range", self.size_range, 0.005, 0.5, lo_open=True)
        _check_range(o, "capsule_aspect", self.capsule_aspect, 0.1, 10.0)
        _check_pair(o, "mass_range", self.mass_range, 0.0, 100.0, lo_open=True)
        _check_pair(o, "friction_range", self.friction_range, 0.0, 5.0, lo_open=True)
        _check_pair(o, "xy_range", self.xy_range, -1.0, 1.0)
        _check_pair(o, "yaw_range", self.yaw_range, -2 * math.pi, 2 * math.pi)
        _check_vec(o, "rgba", self.rgba, 4)
        _check_range(o, "rgba", self.rgba, 0.0, 1.0)
        if self.kind == "mesh":
            if not self.mesh_file:
                _fail(o, "mesh_file", self.mesh_file, "a path to a mesh file when kind='mesh'")
            if self.size_range[0] != self.size_range[1]:
                _fail(o, "size_range", self.size_range,
                      "low == high for a mesh (its scale cannot vary per trajectory)")
        elif self.mesh_file is not None:
            _fail(o, "mesh_file", self.mesh_file, "None unless kind='mesh'")
        if not isinstance(self.decomposition, DecompositionConfig):
            _fail(o, "decomposition", self.decomposition, "a DecompositionConfig")
        if self.kind == "compound" and self.fixed_size:
            if self.size_range[0] != self.size_range[1]:
                _fail(o, "size_range", self.size_range,
                      "low == high for a compound with mesh parts (a mesh's scale is fixed)")

    def _check_layout(self) -> None:
        o = "ObjectConfig"
        if self.kind != "compound":
            if self.shape is not None or self.parts:
                name = "shape" if self.shape is not None else "parts"
                _fail(o, name, getattr(self, name), "unset unless kind='compound'")
            return
        if (self.shape is None) == (not self.parts):
            _fail(o, "shape", self.shape,
                  f"exactly one of shape (one of {sorted(SHAPES)}) or parts for kind='compound'")
        if self.shape is not None:
            _check_choice(o, "shape", self.shape, set(SHAPES))
            return
        if not (isinstance(self.parts, tuple)
                and all(isinstance(p, PartConfig) for p in self.parts)):
            _fail(o, "parts", self.parts, "a tuple of PartConfig")
        if len(self.parts) > MAX_PARTS:
            _fail(o, "parts", f"{len(self.parts)} parts", f"at most {MAX_PARTS} parts")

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

    pos: tuple[float, float, float] = (0.45, -0.45, 0.55)
    target: tuple[float, float, float] = (0.0, 0.0, 0.02)
    fovy_deg: float = 45.0

    def __post_init__(self):
        _check_vec("CameraConfig", "pos", self.pos, 3)
        _check_vec("CameraConfig", "target", self.target, 3)
        _check_range("CameraConfig", "fovy_deg", self.fovy_deg, 1.0, 170.0)
        if self.pos == self.target:
            _fail("CameraConfig", "target", self.target, "a point different from pos")


@dataclass(frozen=True)
class ControlConfig:
    """Control generators: a mix of smooth random (OU) and scripted approach-and-push.

    p_scripted: probability that a trajectory is scripted approach-and-push (else OU).
    ou_theta (1/s), ou_sigma: Ornstein-Uhlenbeck mean reversion and noise scale, in control units.
    push_noise: std of the noise added to the scripted controls, in control units.
    """

    p_scripted: float = 0.7
    ou_theta: float = 2.0
    ou_sigma: float = 0.8
    push_noise: float = 0.15
    push_gain: float = 6.0

    def __post_init__(self):
        o = "ControlConfig"
        _check_range(o, "p_scripted", self.p_scripted, 0.0, 1.0)
        _check_range(o, "ou_theta", self.ou_theta, 0.0, 1e3)
        _check_range(o, "ou_sigma", self.ou_sigma, 0.0, 10.0)
        _check_range(o, "push_noise", self.push_noise, 0.0, 10.0)
        _check_range(o, "push_gain", self.push_gain, 0.0, 1e3)


@dataclass(frozen=True)
class SimConfig:
    """The MJX pusher scene and its rollouts.

    timestep: physics step (s); frame_skip: physics steps per recorded frame (controls are held
    constant between frames), so the frame interval is timestep * frame_skip.
    contact_threshold: threshold (N) on the finger force-sensor magnitude with the no-contact
    baseline removed; touch_threshold: threshold (N) of the fingertip touch sensor.
    """

    timestep: float = 0.005
    frame_skip: int = 5
    objects: tuple[ObjectConfig, ...] = (ObjectConfig(),)
    camera: CameraConfig = CameraConfig()
    control: ControlConfig = ControlConfig()
    actuator_force: float = 8.0  # N per unit control on the slide joints
    yaw_torque: float = 0.3  # N m per unit control
    finger_torque: float = 0.15  # N m per unit control
    finger_damping: float = 0.002  # N m s / rad, passive
    solver_iterations: int = 4
    ls_iterations: int = 8
    contact_label: Literal["force", "touch"] = "force"
    contact_threshold: float = 0.1
    touch_threshold: float = 0.01
    workspace_radius: float = 0.35  # an object farther than this from the centre is "off the table"

    def __post_init__(self):
        o = "SimConfig"
        _check_range(o, "timestep", self.timestep, 1e-4, 0.05)
        _check_int(o, "frame_skip", self.frame_skip, 1, 1000)
        if not (isinstance(self.objects, tuple) and self.objects
                and all(isinstance(x, ObjectConfig) for x in self.objects)):
            _fail(o, "objects", self.objects, "a non-empty tuple of ObjectConfig")
        if len(self.objects) > 4:
            _fail(o, "objects", f"{len(self.objects)} objects", "at most 4 objects")
        _check_range(o, "actuator_force", self.actuator_force, 0.0, 200.0, lo_open=True)
        _check_range(o, "yaw_torque", self.yaw_torque, 0.0, 20.0, lo_open=True)
        _check_range(o, "finger_torque", self.finger_torque, 0.0, 5.0, lo_open=True)
        _check_range(o, "finger_damping", self.finger_damping, 0.0, 1.0)
        _check_int(o, "solver_iterations", self.solver_iterations, 1, 100)
        _check_int(o, "ls_iterations", self.ls_iterations, 1, 100)
        _check_choice(o, "contact_label", self.contact_label, {"force", "touch"})
        _check_range(o, "contact_threshold", self.contact_threshold, 0.0, 100.0, lo_open=True)
        _check_range(o, "touch_threshold", self.touch_threshold, 0.0, 100.0, lo_open=True)
        _check_range(o, "workspace_radius", self.workspace_radius, 0.05, 5.0)

    @property
    def frame_dt(self) -> float:
        """Seconds between recorded frames."""
        return self.timestep * self.frame_skip


CHANNELS = ("rgb", "depth")


@dataclass(frozen=True)
class RenderConfig:
    """Image size, channels and the renderer's memory bound.

    chunk: frames rasterized per vmapped call (bounds memory for large batches).
    light_dir: direction *towards* the light, world frame (normalised on use).
    """

    width: int = 64
    height: int = 64
    channels: tuple[str, ...] = ("rgb", "depth")
    chunk: int = 4096
    light_dir: tuple[float, float, float] = (0.3, -0.4, 1.0)
    ambient: float = 0.3
    sphere_subdivisions: int = 2
    # 8 segments: 64 faces per capsule, silhouette within 8% of the radius (< 0.1 px at 64x64);
    # the rasterizer's cost is linear in the face count.
    capsule_segments: int = 8
    table_half_extent: float = 0.6
    table_checker: float = 0.05  # checkerboard square (m) so motion is visible in RGB
    znear: float = 0.01  # depth range (m) of the rasterizer; nearer/farther surfaces are clipped
    zfar: float = 50.0
    tri_block: int = 1024  # triangles per reduction block (bounds the [pixels, triangles] block)

    def __post_init__(self):
        o = "RenderConfig"
        _check_int(o, "width", self.width, 8, 4096)
        _check_int(o, "height", self.height, 8, 4096)
        if not (isinstance(self.channels, tuple) and self.channels):
            _fail(o, "channels", self.channels, f"a non-empty tuple from {CHANNELS}")
        for ch in self.channels:
            if ch not in CHANNELS:
                _fail(o, "channels", self.channels, f"channel names from {CHANNELS}")
        if len(set(self.channels)) != len(self.channels):
            _fail(o, "channels", self.channels, "no repeated channel")
        _check_int(o, "chunk", self.chunk, 1, 1 << 24)
        _check_vec(o, "light_dir", self.light_dir, 3)
        if all(v == 0 for v in self.light_dir):
            _fail(o, "light_dir", self.light_dir, "a non-zero vector")
        _check_range(o, "ambient", self.ambient, 0.0, 1.0)
        _check_int(o, "sphere_subdivisions", self.sphere_subdivisions, 0, 5)
        _check_int(o, "capsule_segments", self.capsule_segments, 4, 128)
        _check_range(o, "table_half_extent", self.table_half_extent, 0.05, 10.0)
        _check_range(o, "table_checker", self.table_checker, 1e-3, 10.0)
        _check_range(o, "znear", self.znear, 0.0, 10.0, lo_open=True)
        _check_range(o, "zfar", self.zfar, self.znear, 1e4, lo_open=True)
        _check_int(o, "tri_block", self.tri_block, 1, 1 << 20)

    @property
    def n_channels(self) -> int:
        """Image channels: 3 for rgb, 1 for depth."""
        return sum(3 if c == "rgb" else 1 for c in self.channels)


@dataclass(frozen=True)
class DataConfig:
    """Training windows: K input frames ending at t, then H future times.

    stride: frames between consecutive window times (and between the K input frames).
    """

    n_traj: int = 64
    n_frames: int = 40
    K: int = 3
    H: int = 8
    stride: int = 1
    batch_size: int = 32
    shard_traj: int = 16  # trajectories per on-disk shard (and per on-device sim+render chunk)
    eval_traj: int = 8  # held-out trajectories, simulated from a key independent of training's
    seed: int = 0  # the dataset's key: jax.random.key(seed) (on disk and `make_pools`)

    def __post_init__(self):
        o = "DataConfig"
        _check_int(o, "n_traj", self.n_traj, 1, 1 << 24)
        _check_int(o, "eval_traj", self.eval_traj, 0, 1 << 24)
        _check_int(o, "seed", self.seed, 0, 2**31 - 1)
        _check_int(o, "n_frames", self.n_frames, 2, 1 << 20)
        _check_int(o, "K", self.K, 3, 64)
        _check_int(o, "H", self.H, 1, 4096)
        _check_int(o, "stride", self.stride, 1, 1000)
        _check_int(o, "batch_size", self.batch_size, 1, 1 << 20)
        _check_int(o, "shard_traj", self.shard_traj, 1, 1 << 20)
        need = (self.K - 1 + self.H) * self.stride + 1
        if self.n_frames < need:
            _fail(o, "n_frames", self.n_frames,
                  f">= (K - 1 + H) * stride + 1 = {need} so that one window fits")

    @property
    def window_frames(self) -> int:
        """Frames spanned by one window (K inputs and H future times)."""
        return (self.K - 1 + self.H) * self.stride + 1


@dataclass(frozen=True)
class ODEConfig:
    """The latent ODE solver (contactjax.ode)."""

    method: Literal["dopri5", "bosh3", "rk4"] = "dopri5"
    adjoint: Literal["backsolve", "checkpoint", "direct"] = "checkpoint"
    rtol: float = 1e-4
    atol: float = 1e-5
    max_steps: int = 256
    rk4_substeps: int = 2  # RK4 steps per save interval
    # backsolve's backward pair (contactjax.ode.solve): "bosh3" halves its cost on dense ts
    backsolve_method: Literal["dopri5", "bosh3"] = "dopri5"
    # "fixed": steps_per_interval steps of the method's pair per control interval in one scan,
    # the error estimate only checked (contactjax.ode.fixed); fixed_fallback redoes a solve
    # whose estimate exceeded the tolerance adaptively.
    stepping: Literal["adaptive", "fixed"] = "adaptive"
    steps_per_interval: int = 1
    fixed_fallback: bool = True

    def __post_init__(self):
        o = "ODEConfig"
        _check_choice(o, "stepping", self.stepping, {"adaptive", "fixed"})
        _check_int(o, "steps_per_interval", self.steps_per_interval, 1, 1 << 10)
        if not isinstance(self.fixed_fallback, bool):
            _fail(o, "fixed_fallback", self.fixed_fallback, "true or false")
        if self.stepping == "fixed" and self.method == "rk4":
            _fail(o, "method", self.method, "'dopri5' or 'bosh3' with stepping='fixed' (rk4 "
                  "always steps fixed: rk4_substeps)")
        if self.stepping == "fixed" and self.adjoint == "backsolve":
            _fail(o, "adjoint", self.adjoint, "'checkpoint' or 'direct' with stepping='fixed'")
        _check_choice(o, "method", self.method, {"dopri5", "bosh3", "rk4"})
        _check_choice(o, "adjoint", self.adjoint, {"backsolve", "checkpoint", "direct"})
        _check_range(o, "rtol", self.rtol, 0.0, 1.0, lo_open=True)
        _check_range(o, "atol", self.atol, 0.0, 1.0, lo_open=True)
        _check_int(o, "max_steps", self.max_steps, 1, 1 << 20)
        _check_int(o, "rk4_substeps", self.rk4_substeps, 1, 1 << 10)
        _check_choice(o, "backsolve_method", self.backsolve_method, {"dopri5", "bosh3"})


@dataclass(frozen=True)
class ModelConfig:
    """Autoencoder, contact classifier and latent dynamics (residual or black-box)."""

    kind: Literal["residual", "blackbox"] = "residual"
    latent_dim: int = 8  # size of each of x_m and x_e
    enc_channels: tuple[int, ...] = (16, 32, 64)
    dec_channels: tuple[int, ...] = (64, 32, 16)
    mlp_width: int = 64
    mlp_depth: int = 2
    classifier_width: int = 64
    blackbox_width: int = 0  # 0: chosen to match the residual model's parameter count
    control_dim: int = 5  # size of u (the pusher's 5 actuators)
    # Encoder input normalisation: rgb in [0, 1] -> 2 rgb - 1; depth (m) -> (d - centre) / scale.
    depth_center: float = 0.8
    depth_scale: float = 0.25
    # Gradient of L^d through the gate c_hat inside the vector field: "full" or "stop".
    gate_grad: Literal["full", "stop"] = "full"
    # Gradient of L^c into the encoder: "full" (the proposal) or "stop" (ĉ learns from the
    # latents the other terms shape, so the encoder cannot memorise contact labels).
    contact_grad: Literal["full", "stop"] = "full"
    # L^d target: "grad" (the proposal's literal loss) or "stop" (stop_gradient on the
    # encoder's target: lower scale-free rollout error in a small CPU ablation, but L^d itself
    # can then rise while the latents spread; see experiments/RESULTS.md).
    rollout_target: Literal["grad", "stop"] = "grad"
    # L^d scale: "none" (the proposal) or "variance" (divided by the targets' variance).
    rollout_scale: Literal["none", "variance"] = "none"
    # L^s, L^f at every recon_every-th window time t_0, t_e, t_2e, ... (1: all, the proposal).
    # Windows start at uniformly random frames, so a fixed subset of window times still covers
    # every frame; it cuts the decoder's cost (2 decodes per time) by ~recon_every.
    recon_every: int = 1
    # Representation (contactjax/model/autoencoder.py; the defaults are the proposal's model).
    # encoder: "conv", "coordconv" (coordinate channels on the input, Liu et al. 2018) or
    # "keypoints" (spatial-softmax keypoints, Finn et al. 2016: n_keypoints maps after a
    # CoordConv CNN whose first keypoint_downsample convs have stride 2, the rest stride 1).
    encoder: Literal["conv", "coordconv", "keypoints"] = "conv"
    n_keypoints: int = 16
    keypoint_downsample: int = 2
    # decoder: "upsample" or "broadcast" (spatial broadcast, Watters et al. 2019: the latent
    # tiled over the low-resolution grid with coordinate channels, broadcast_convs 3x3 convs).
    decoder: Literal["upsample", "broadcast"] = "upsample"
    broadcast_convs: int = 2
    # decoder_head: "upsample" (the last upsampling, then a 3x3 convolution at full
    # resolution) or "subpixel" (the convolution at half resolution to 4x the channels, then
    # `nn.layers.DepthToSpace`: the same receptive field and fewer full-resolution pixels to
    # convolve, the decoder's costliest layer on a CPU; benchmarks/RESULTS.md).
    decoder_head: Literal["upsample", "subpixel"] = "upsample"
    # latent_norm: "none" or "layer" (x_m and x_e each standardised over their components).
    latent_norm: Literal["none", "layer"] = "none"

    def __post_init__(self):
        o = "ModelConfig"
        _check_choice(o, "encoder", self.encoder, {"conv", "coordconv", "keypoints"})
        _check_choice(o, "decoder", self.decoder, {"upsample", "broadcast"})
        _check_choice(o, "decoder_head", self.decoder_head, {"upsample", "subpixel"})
        _check_choice(o, "latent_norm", self.latent_norm, {"none", "layer"})
        _check_int(o, "n_keypoints", self.n_keypoints, 1, 4096)
        _check_int(o, "broadcast_convs", self.broadcast_convs, 1, 64)
        _check_choice(o, "kind", self.kind, {"residual", "blackbox"})
        _check_int(o, "control_dim", self.control_dim, 1, 1 << 16)
        _check_range(o, "depth_center", self.depth_center, -1e3, 1e3)
        _check_range(o, "depth_scale", self.depth_scale, 0.0, 1e3, lo_open=True)
        _check_choice(o, "gate_grad", self.gate_grad, {"full", "stop"})
        _check_choice(o, "contact_grad", self.contact_grad, {"full", "stop"})
        _check_choice(o, "rollout_target", self.rollout_target, {"grad", "stop"})
        _check_choice(o, "rollout_scale", self.rollout_scale, {"none", "variance"})
        _check_int(o, "latent_dim", self.latent_dim, 1, 4096)
        for name in ("enc_channels", "dec_channels"):
            v = getattr(self, name)
            if not (isinstance(v, tuple) and v and all(isinstance(c, int) and c > 0 for c in v)):
                _fail(o, name, v, "a non-empty tuple of positive ints")
        _check_int(o, "mlp_width", self.mlp_width, 1, 1 << 16)
        _check_int(o, "mlp_depth", self.mlp_depth, 1, 64)
        _check_int(o, "classifier_width", self.classifier_width, 1, 1 << 16)
        _check_int(o, "blackbox_width", self.blackbox_width, 0, 1 << 16)
        _check_int(o, "recon_every", self.recon_every, 1, 1 << 16)
        # only the keypoint encoder reads it; its default must not refuse a shallow conv encoder
        _check_int(o, "keypoint_downsample", self.keypoint_downsample, 0,
                   len(self.enc_channels) if self.encoder == "keypoints" else 1 << 8)
        if self.latent_norm == "layer" and self.latent_dim < 2:
            _fail(o, "latent_dim", self.latent_dim, ">= 2 with latent_norm='layer' (one "
                  "standardised component is always 0)")


@dataclass(frozen=True)
class LossWeights:
    """Per-term weights of equation 20 (all 1 in the proposal)."""

    mask_m: float = 1.0
    mask_e: float = 1.0
    flow_m: float = 1.0
    flow_e: float = 1.0
    contact: float = 1.0
    dynamics: float = 1.0
    # Not a term of eq. 20: staged training's resting-object prior (StagedConfig), where an
    # object rests untouched: in the autoencoder stage x_e's change between window times
    # (over x_e's variance), in the latent stage dx_e/dt over one window interval.
    rest: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _check_range("LossWeights", f.name, getattr(self, f.name), 0.0, 1e6)


SCHEDULES = ("joint", "staged")


@dataclass(frozen=True)
class StagedConfig:
    """Staged training (TrainConfig.schedule = "staged", contactjax/train/staged.py).

    1. autoencoder: the encoder, the shared decoder and the contact classifier (on stop-gradient
       latents) on windows of H = 1 (both times decoded): eq. 20 without L^d, ae_steps steps of
       ae_batch_size windows at learning rate ae_lr.
    2. dynamics: the encoder's latents of every frame are cached once; the vector field and the
       classifier are fitted on windows of those latents, dyn_H window intervals long (0:
       DataConfig.H): L^d, L^c and the resting-object prior (LossWeights.rest), no CNN in the
       loop; dyn_steps steps of dyn_batch_size windows at learning rate dyn_lr.
    3. joint: TrainConfig's own training (eq. 20 on DataConfig's windows: steps, lr, batch)
       from the two stages' parameters; TrainConfig.steps = 0 skips it.

    rest_flow_px: an object counts as resting at a frame where the contact label is 0 and its
    largest analytic flow is below this (pixels per frame).
    """

    ae_steps: int = 2000
    ae_batch_size: int = 32
    ae_lr: float = 1e-3
    dyn_steps: int = 2000
    dyn_batch_size: int = 128
    dyn_H: int = 0
    dyn_lr: float = 3e-3
    rest_flow_px: float = 0.05

    def __post_init__(self):
        o = "StagedConfig"
        for name in ("ae_steps", "dyn_steps"):
            _check_int(o, name, getattr(self, name), 1, 1 << 30)
        for name in ("ae_batch_size", "dyn_batch_size"):
            _check_int(o, name, getattr(self, name), 1, 1 << 20)
        _check_int(o, "dyn_H", self.dyn_H, 0, 4096)
        for name in ("ae_lr", "dyn_lr"):
            _check_range(o, name, getattr(self, name), 0.0, 10.0, lo_open=True)
        _check_range(o, "rest_flow_px", self.rest_flow_px, 0.0, 100.0, lo_open=True)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, logging and checkpoint cadence."""

    steps: int = 2000
    lr: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    steps_per_call: int = 50  # train steps fused into one jitted lax.scan
    eval_every: int = 500
    checkpoint_every: int = 500
    seed: int = 0
    loss_weights: LossWeights = LossWeights()
    eval_batches: int = 4  # held-out batches (of batch_size windows) per evaluation
    nan_patience: int = 20  # consecutive skipped (non-finite) steps before a run is diverged
    # "joint": eq. 20 end to end for `steps` steps (the proposal); "staged": StagedConfig's
    # autoencoder, latent-dynamics and joint stages (contactjax/train/staged.py).
    schedule: Literal["joint", "staged"] = "joint"
    staged: StagedConfig = StagedConfig()

    def __post_init__(self):
        o = "TrainConfig"
        _check_choice(o, "schedule", self.schedule, set(SCHEDULES))
        if not isinstance(self.staged, StagedConfig):
            _fail(o, "staged", self.staged, "a StagedConfig")
        _check_int(o, "eval_batches", self.eval_batches, 1, 1 << 20)
        _check_int(o, "nan_patience", self.nan_patience, 1, 1 << 30)
        # a staged run may end with its latent stage (no joint fine-tune)
        _check_int(o, "steps", self.steps, 0 if self.schedule == "staged" else 1, 1 << 30)
        _check_range(o, "lr", self.lr, 0.0, 10.0, lo_open=True)
        _check_int(o, "warmup_steps", self.warmup_steps, 0, 1 << 30)
        _check_range(o, "weight_decay", self.weight_decay, 0.0, 10.0)
        _check_range(o, "clip_norm", self.clip_norm, 0.0, 1e6, lo_open=True)
        _check_int(o, "steps_per_call", self.steps_per_call, 1, 1 << 20)
        _check_int(o, "eval_every", self.eval_every, 1, 1 << 30)
        _check_int(o, "checkpoint_every", self.checkpoint_every, 1, 1 << 30)
        _check_int(o, "seed", self.seed, 0, 2**31 - 1)


@dataclass(frozen=True)
class Config:
    """Everything a run needs, one frozen tree."""

    sim: SimConfig = SimConfig()
    render: RenderConfig = RenderConfig()
    data: DataConfig = DataConfig()
    ode: ODEConfig = ODEConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    def replace(self, **changes: Any) -> Config:
        """A copy with whole stage configs replaced, e.g. `cfg.replace(sim=...)`."""
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(to_dict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Config:
        return from_dict(cls, json.loads(text))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Config:
        return cls.from_json(Path(path).read_text())


# ---------------------------------------------------------------------------- evaluation

# The classical latent-space baselines of contactjax.eval.baselines.
BASELINE_KINDS = ("hold", "dmdc", "edmdc", "sindyc")


@dataclass(frozen=True)
class OODConfig:
    """Object ranges of the out-of-distribution split; None keeps the training range.

    The defaults lie outside `ObjectConfig`'s defaults (size 0.03-0.05 m, mass 0.1-0.3 kg,
    friction 0.4-0.8): larger, heavier, grippier and slipperier objects.
    """

    size_range: tuple[float, float] | None = (0.05, 0.065)
    mass_range: tuple[float, float] | None = (0.35, 0.6)
    friction_range: tuple[float, float] | None = (0.15, 0.3)

    def __post_init__(self):
        o = "OODConfig"
        if self.size_range is not None:
            _check_pair(o, "size_range", self.size_range, 0.005, 0.5, lo_open=True)
        if self.mass_range is not None:
            _check_pair(o, "mass_range", self.mass_range, 0.0, 100.0, lo_open=True)
        if self.friction_range is not None:
            _check_pair(o, "friction_range", self.friction_range, 0.0, 5.0, lo_open=True)


@dataclass(frozen=True)
class EvalConfig:
    """What `contactjax.eval` measures.

    horizon_s: longest rollout horizon (simulated seconds) of the simulated held-out splits;
      their windows have H = ceil(horizon_s / (stride * frame_dt)) intervals.
    n_traj: held-out trajectories per split; starts_per_traj: windows per trajectory (evenly
      spaced over the training windows' start range). batch_size: windows per jitted call.
    fit_traj: training-distribution trajectories for the probe and the baselines (rounded up
      to whole sim chunks of DataConfig.shard_traj); fit_starts: windows per fit trajectory.
    baselines: which of BASELINE_KINDS to fit in each model's latent space ("hold":
      persistence x(t) = x(t_0)); edmd_dictionary: eDMDc's "poly" (degree-2 monomials) or
      "rbf" (64 Gaussians at k-means centres); sindy_select: pick SINDYc's degree and threshold
      on held-out training windows instead of fitting its defaults.
    probe: fit the linear pose probe (object / pusher pose from the latents).
    hard_gate: also roll the residual model out with the hard gate 1{c_hat > 0.5}.
    ood: the OOD split's ranges (None: no OOD split).
    max_steps_per_interval: the ODE step budget of a rollout is at least this many steps per
      frame interval (the trained config's budget is sized for its training horizon).
    video: write one GIF per model kind of the first held-out window.
    """

    horizon_s: float = 2.0
    n_traj: int = 32
    starts_per_traj: int = 1
    batch_size: int = 16
    fit_traj: int = 32
    fit_starts: int = 4
    baselines: tuple[str, ...] = BASELINE_KINDS
    edmd_dictionary: Literal["poly", "rbf"] = "poly"
    sindy_select: bool = True
    probe: bool = True
    hard_gate: bool = True
    ood: OODConfig | None = OODConfig()
    max_steps_per_interval: int = 16
    video: bool = True

    def __post_init__(self):
        o = "EvalConfig"
        _check_range(o, "horizon_s", self.horizon_s, 0.0, 600.0, lo_open=True)
        _check_int(o, "n_traj", self.n_traj, 1, 1 << 20)
        _check_int(o, "starts_per_traj", self.starts_per_traj, 1, 1 << 16)
        _check_int(o, "batch_size", self.batch_size, 1, 1 << 20)
        _check_int(o, "fit_traj", self.fit_traj, 1, 1 << 20)
        _check_int(o, "fit_starts", self.fit_starts, 1, 1 << 16)
        _check_int(o, "max_steps_per_interval", self.max_steps_per_interval, 1, 1 << 16)
        if not (isinstance(self.baselines, tuple) and set(self.baselines) <= set(BASELINE_KINDS)
                and len(set(self.baselines)) == len(self.baselines)):
            _fail(o, "baselines", self.baselines,
                  f"a tuple of distinct names from {BASELINE_KINDS}")
        _check_choice(o, "edmd_dictionary", self.edmd_dictionary, {"poly", "rbf"})
        for name in ("sindy_select", "probe", "hard_gate", "video"):
            if not isinstance(getattr(self, name), bool):
                _fail(o, name, getattr(self, name), "True or False")
        if self.ood is not None and not isinstance(self.ood, OODConfig):
            _fail(o, "ood", self.ood, "an OODConfig or None")

    @property
    def needs_fit(self) -> bool:
        """Whether anything is fitted on training windows (the probe or a baseline)."""
        return self.probe or bool(self.baselines)


# ---------------------------------------------------------------------------- JSON round trip


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass."""
    out = {}
    for f in dataclasses.fields(cfg):
        out[f.name] = _encode(getattr(cfg, f.name))
    return out


def _encode(v):
    if dataclasses.is_dataclass(v):
        return to_dict(v)
    if isinstance(v, tuple):
        return [_encode(x) for x in v]
    return v


def from_dict(cls: type[_C], data: Mapping[str, Any]) -> _C:
    """Builds config `cls` from a dict made by `to_dict`; unknown keys raise ValueError."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    data = _drop_removed(cls, data)
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}; "
                         f"valid fields are {sorted(names)}")
    kwargs = {k: _decode(hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


# Fields that older config files hold and that no longer exist, with the one value that means
# what the code does now (any other value is refused, so no run changes meaning silently).
_REMOVED = {("ModelConfig", "hard_gate"): (False, "pass hard_gate=True to contactjax.rollout or "
                                                  "set EvalConfig.hard_gate")}


def _drop_removed(cls: type, data: Mapping[str, Any]) -> Mapping[str, Any]:
    out = dict(data)
    for (owner, name), (same, instead) in _REMOVED.items():
        if owner == cls.__name__ and name in out:
            if out.pop(name) != same:
                raise ValueError(f"{owner}.{name}={data[name]!r} is no longer a field; {instead}")
    return out


def _decode(tp, v):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, v)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], x) for x in v)
        return tuple(_decode(a, x) for a, x in zip(args, v, strict=False)) if isinstance(
            v, list) else v
    if origin in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            if a is type(None) and v is None:
                return None
        return v
    if tp is float and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    return v


def with_overrides(cfg: Config, assignments: Sequence[str]) -> Config:
    """`cfg` with dotted-path fields set, e.g. `["model.rollout_target=stop",
    "train.loss_weights.contact=5", "sim.objects.0.mass_range=[0.2,0.4]"]` (a number indexes
    a tuple).

    Each value is read as JSON when it parses (numbers, lists, true/false), else as a string;
    the result is rebuilt through `from_dict`, so every config check runs on it.

    Raises:
      ValueError: an assignment without "=", or a path that names no field.
    """
    data = to_dict(cfg)
    for item in assignments:
        path, sep, text = item.partition("=")
        if not sep or not path:
            raise ValueError(f"override {item!r}: expected PATH=VALUE, e.g. model.latent_dim=32")
        keys = path.split(".")
        node = data
        for depth, key in enumerate(keys):
            if isinstance(node, list) and key.isdigit() and int(key) < len(node):
                key = keys[depth] = int(key)
            elif not isinstance(node, dict) or key not in node:
                where = ".".join(keys[:depth]) or "Config"
                valid = (sorted(node) if isinstance(node, dict) else
                         list(range(len(node))) if isinstance(node, list) else [])
                raise ValueError(f"override {item!r}: {where} has no field {key!r}; "
                                 f"valid fields are {valid}")
            if depth < len(keys) - 1:
                node = node[key]
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node[keys[-1]] = value
    return from_dict(Config, data)


# ---------------------------------------------------------------------------- control

TASKS = ("reach", "push", "push_pose")
PLANNERS = ("cem", "mppi", "grad", "cem_grad")


@dataclass(frozen=True)
class TaskConfig:
    """A closed-loop control task (contactjax.control) and its seeded evaluation set.

    Goals are made reachable by construction: from each start, `goal_frames` frames of the
    dataset's scripted approach-and-push of object 0 (push, push_pose) or of its smooth random
    controls (reach) are simulated, and the final state is the goal. A start whose goal moved
    the object (push tasks) or the pusher (reach) less than `min_goal_dist_m` is replaced by the
    next of `candidates` draws, so goals are not trivially met at the start.

    Success (checked after every frame; the episode ends there or at `time_limit_frames`):
      push: object 0's centre within pos_tol_m of the goal (in the table plane);
      push_pose: that, and its yaw within yaw_tol_deg modulo its symmetry (box: 90 deg when
        square in xy, else 180; capsule: 180; sphere: any yaw; mesh: 360);
      reach: the pusher within pos_tol_m, its yaw within yaw_tol_deg and the finger angle
        within finger_tol_deg of the goal.
    coverage > 0 (push_pose only) replaces push_pose's rule by Push-T's: the object's footprint
    covers at least this share of the goal footprint's area (Push-T: 0.95; the object must be
    made of upright boxes, e.g. the T and L presets; control/tasks.py, `coverage`).
    """

    name: str = "push"
    episodes: int = 100
    seed: int = 0
    goal_frames: int = 40
    time_limit_frames: int = 120
    pos_tol_m: float = 0.02
    yaw_tol_deg: float = 15.0
    finger_tol_deg: float = 15.0
    min_goal_dist_m: float = 0.04
    candidates: int = 4
    coverage: float = 0.0

    def __post_init__(self):
        o = "TaskConfig"
        _check_choice(o, "name", self.name, set(TASKS))
        _check_int(o, "episodes", self.episodes, 1, 1 << 20)
        _check_int(o, "seed", self.seed, 0, 2**31 - 1)
        _check_int(o, "goal_frames", self.goal_frames, 1, 1 << 16)
        _check_int(o, "time_limit_frames", self.time_limit_frames, 1, 1 << 20)
        _check_range(o, "pos_tol_m", self.pos_tol_m, 0.0, 1.0, lo_open=True)
        _check_range(o, "yaw_tol_deg", self.yaw_tol_deg, 0.0, 180.0, lo_open=True)
        _check_range(o, "finger_tol_deg", self.finger_tol_deg, 0.0, 180.0, lo_open=True)
        _check_range(o, "min_goal_dist_m", self.min_goal_dist_m, 0.0, 1.0)
        _check_int(o, "candidates", self.candidates, 1, 64)
        _check_range(o, "coverage", self.coverage, 0.0, 1.0)
        if self.coverage > 0 and self.name != "push_pose":
            _fail(o, "coverage", self.coverage, "0 unless name='push_pose' (Push-T's rule)")


@dataclass(frozen=True)
class CostConfig:
    """Weights of a planner's cost (contactjax.control).

    Latent cost (a learned model): sum over the planned times of
    (w_m |x_m - g_m|^2 + w_e |x_e - g_e|^2) / latent_dim toward the goal latent g, the last
    time weighted by terminal_weight; plus mask_weight times the mean squared difference of the
    decoded masks at the last time (w_m, w_e weighting the manipulator and object masks).
    Oracle cost (the true state): the same sum with the pusher's and the object's pose errors,
    scaled by the task's tolerances, in place of the latent distances.
    Both add action_weight * mean(u^2).
    """

    w_m: float = 0.2
    w_e: float = 1.0
    terminal_weight: float = 4.0
    action_weight: float = 1e-3
    mask_weight: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _check_range("CostConfig", f.name, getattr(self, f.name), 0.0, 1e6)
        if self.w_m == 0 and self.w_e == 0:
            _fail("CostConfig", "w_e", self.w_e, "w_m > 0 or w_e > 0")


@dataclass(frozen=True)
class PlannerConfig:
    """A receding-horizon planner (contactjax.control.planners).

    horizon planned actions, each held action_repeat frames (SimConfig.frame_dt each); after
    planning, the first `execute` actions run and the plan, shifted, warm-starts the next one.
    cem / mppi: `iterations` rounds of `samples` sequences from N(mean, std^2) clipped to
    [-1, 1] (the warm start is one of them), refit to the `elites` lowest costs; mppi weights
    the elites by exp(-(cost - min) / (temperature * gap)), gap = their mean cost - min.
    grad: `grad_iterations` Adam steps (lr grad_lr, cosine-decayed) on z with u = tanh(z),
    through the model's rollout gradient.
    cem_grad: cem, then grad from its plan.
    ode: a latent model's solver while planning ("model": its own; "rk4": one RK4 step per
    action, a fixed cost).
    """

    kind: str = "cem"
    horizon: int = 8
    action_repeat: int = 3
    execute: int = 1
    samples: int = 256
    elites: int = 32
    iterations: int = 6
    init_std: float = 0.5
    min_std: float = 0.05
    momentum: float = 0.1
    temperature: float = 0.5
    grad_iterations: int = 20
    grad_lr: float = 0.1
    # a latent model's solver while planning: "model" (its own ODEConfig) or "rk4" (one
    # fixed RK4 step per planned action: no adaptive loop, a fixed cost per iteration)
    ode: str = "model"

    def __post_init__(self):
        o = "PlannerConfig"
        _check_choice(o, "ode", self.ode, {"model", "rk4"})
        _check_choice(o, "kind", self.kind, set(PLANNERS))
        _check_int(o, "horizon", self.horizon, 1, 4096)
        _check_int(o, "action_repeat", self.action_repeat, 1, 1000)
        _check_int(o, "execute", self.execute, 1, self.horizon)
        _check_int(o, "samples", self.samples, 2, 1 << 20)
        _check_int(o, "elites", self.elites, 1, self.samples)
        _check_int(o, "iterations", self.iterations, 1, 1 << 12)
        _check_range(o, "init_std", self.init_std, 0.0, 10.0, lo_open=True)
        _check_range(o, "min_std", self.min_std, 0.0, self.init_std)
        _check_range(o, "momentum", self.momentum, 0.0, 1.0, hi_open=True)
        _check_range(o, "temperature", self.temperature, 0.0, 1e6, lo_open=True)
        _check_int(o, "grad_iterations", self.grad_iterations, 1, 1 << 16)
        _check_range(o, "grad_lr", self.grad_lr, 0.0, 10.0, lo_open=True)

    @property
    def frames_per_replan(self) -> int:
        """Frames simulated between two replanning steps."""
        return self.execute * self.action_repeat

# ---------------------------------------------------------------------------- perception
# Labels from RGB-D + proprioception (contactjax/perception): a depth-noise model for simulated
# frames and the settings of segmentation, ICP and flow.

DEPTH_NOISE_PRESETS = ("none", "kinect")
ICP_METHODS = ("point_to_plane", "point_to_point")
ICP_ASSOCIATIONS = ("nearest", "projective")
CONTACT_ACCELERATIONS = ("model", "fd")


@dataclass(frozen=True)
class DepthNoiseConfig:
    """A depth-sensor noise model for simulated depth (perception/noise.py); off by default.

    axial: sigma_z(z) = axial_a_m + axial_b_per_m * (z - axial_z0_m)^2 metres (Nguyen et al.
      2012 for the Kinect: 0.0012 + 0.0019 (z - 0.4)^2).
    lateral: near depth edges a pixel takes the depth of a neighbour displaced by a Gaussian of
      std lateral_native_px * fy / native_fy_px pixels of this image (a sensor with focal length
      native_fy_px jitters edges by lateral_native_px of its own pixels; Nguyen et al.: ~0.8).
    dropout: each pixel is lost with probability `dropout`, an edge pixel with `edge_dropout`;
      `n_holes` discs of radius hole_radius_px per frame are lost too; hole_radius_px is in
      pixels of an image ref_height_px high and follows the image size (H / ref_height_px).
    quantisation: disparity steps of a structured-light sensor, a depth step of
      disparity_step_per_m * z^2 metres (Khoshelham & Elberink 2012: 1/8 px of disparity at
      b f = 0.075 m * 585 px gives 0.00285), then uniform steps of quant_step_m (a uint16 depth
      map in millimetres: 0.001). 0 turns a term off.
    """

    enabled: bool = False
    axial_a_m: float = 0.0012
    axial_b_per_m: float = 0.0019
    axial_z0_m: float = 0.4
    lateral_native_px: float = 0.8
    native_fy_px: float = 585.0
    edge_threshold_m: float = 0.01
    dropout: float = 0.0
    edge_dropout: float = 0.0
    n_holes: int = 0
    hole_radius_px: float = 1.0
    disparity_step_per_m: float = 0.0
    quant_step_m: float = 0.0
    ref_height_px: int = 64

    def __post_init__(self):
        o = "DepthNoiseConfig"
        if not isinstance(self.enabled, bool):
            _fail(o, "enabled", self.enabled, "True or False")
        _check_range(o, "axial_a_m", self.axial_a_m, 0.0, 1.0)
        _check_range(o, "axial_b_per_m", self.axial_b_per_m, 0.0, 1.0)
        _check_range(o, "axial_z0_m", self.axial_z0_m, 0.0, 100.0)
        _check_range(o, "lateral_native_px", self.lateral_native_px, 0.0, 100.0)
        _check_range(o, "native_fy_px", self.native_fy_px, 1.0, 1e5)
        _check_range(o, "edge_threshold_m", self.edge_threshold_m, 0.0, 10.0, lo_open=True)
        _check_range(o, "dropout", self.dropout, 0.0, 1.0)
        _check_range(o, "edge_dropout", self.edge_dropout, 0.0, 1.0)
        _check_int(o, "n_holes", self.n_holes, 0, 1024)
        _check_range(o, "hole_radius_px", self.hole_radius_px, 0.0, 1e3)
        _check_range(o, "disparity_step_per_m", self.disparity_step_per_m, 0.0, 1.0)
        _check_range(o, "quant_step_m", self.quant_step_m, 0.0, 1.0)
        _check_int(o, "ref_height_px", self.ref_height_px, 1, 1 << 16)


@dataclass(frozen=True)
class PerceptionConfig:
    """Segmentation, ICP and flow of perception labels (contactjax/perception).

    Segmentation: a point is new where it lies farther than change_threshold_m from every
      pre-scan point in its (2 window_px + 1)^2 pixel window and in front of the pre-scan
      surface; points within manip_tol_m of the rendered manipulator belong to it; neighbouring
      pixels join one cluster when their depths differ by less than continuity_m; clusters of
      fewer than min_cluster_px pixels are dropped (keep_largest: only the largest is kept);
      fill_missing adds pixels without a depth return that touch the mask on two sides.
    ICP: at most max_points points per frame, `icp_method` with `association`, correspondences
      farther than max_dist_m rejected, stopped when an update moves less than tol_m and turns
      less than tol_rad or after max_iters; fewer than min_points inliers is a failure.
      (more object pixels than max_points are subsampled evenly).
      point_weight adds that fraction of the point-to-point cost to point-to-plane (it keeps
      directions that no visible plane constrains determined).
    Normals (pointcloud.grid_normals): a pixel's normal is the mean of its grid quadrants',
      kept where at least normal_min_quadrants of them have both neighbours on the surface and
      every two agree within normal_agree_deg. A single quadrant (the default) can give a
      pixel at a box's corner a normal that mixes two faces; two quadrants within 10 deg give
      exact normals on noise-free depth, but the defaults gave the better flow labels over the
      validation set, with Kinect-like noise too (benchmarks/RESULTS.md).
    Pre-scan: prescan_frames noisy frames of the empty workspace, per-pixel median.
    Pixels: window_px and min_cluster_px are given for an image ref_height_px high (the
      defaults were chosen at 64x64) and follow the image size: `at_height(H)` gives window_px
      * H / ref_height_px and min_cluster_px * (H / ref_height_px)^2 (a length and an area),
      rounded, as the labeller uses them. At 32x32 the unscaled 4-pixel minimum dropped the
      small fragments that a box's faces split into, ~3 of its ~24 pixels (issue 32).
    chunk: frames (and frame pairs) labelled per vectorized step (bounds memory).
    Contact (recordings): |F_c| > contact_threshold_n, the finger's acceleration from its
      dynamics model without contact ("model") or from frame-rate finite differences ("fd");
      perception/contact.py.
    """

    change_threshold_m: float = 0.003
    window_px: int = 1
    manip_tol_m: float = 0.01
    continuity_m: float = 0.03
    min_cluster_px: int = 4
    keep_largest: bool = False
    fill_missing: bool = True
    max_points: int = 256
    icp_method: str = "point_to_plane"
    association: str = "nearest"
    max_iters: int = 30
    tol_m: float = 1e-6
    tol_rad: float = 1e-6
    max_dist_m: float = 0.02
    min_points: int = 6
    point_weight: float = 0.05
    normal_agree_deg: float = 20.0
    normal_min_quadrants: int = 1
    prescan_frames: int = 16
    chunk: int = 1024
    contact_accel: str = "model"
    contact_threshold_n: float = 0.1
    ref_height_px: int = 64

    def at_height(self, height_px: int) -> PerceptionConfig:
        """These settings for images `height_px` high: the pixel parameters scaled (a window's
        half-width as a length, a cluster's size as an area), rounded half up, the cluster
        size at least 1; ref_height_px becomes height_px."""
        if not isinstance(height_px, int) or isinstance(height_px, bool) or height_px < 1:
            raise ValueError(f"height_px={height_px!r} is invalid; expected an integer >= 1")
        s = height_px / self.ref_height_px
        return dataclasses.replace(
            self, window_px=min(8, math.floor(self.window_px * s + 0.5)),
            min_cluster_px=max(1, math.floor(self.min_cluster_px * s * s + 0.5)),
            ref_height_px=height_px)

    def __post_init__(self):
        o = "PerceptionConfig"
        _check_range(o, "change_threshold_m", self.change_threshold_m, 0.0, 1.0, lo_open=True)
        _check_int(o, "window_px", self.window_px, 0, 8)
        _check_range(o, "manip_tol_m", self.manip_tol_m, 0.0, 1.0)
        _check_range(o, "continuity_m", self.continuity_m, 0.0, 10.0, lo_open=True)
        _check_int(o, "min_cluster_px", self.min_cluster_px, 1, 1 << 24)
        for name in ("keep_largest", "fill_missing"):
            if not isinstance(getattr(self, name), bool):
                _fail(o, name, getattr(self, name), "True or False")
        _check_int(o, "max_points", self.max_points, 8, 1 << 20)
        _check_choice(o, "icp_method", self.icp_method, set(ICP_METHODS))
        _check_choice(o, "association", self.association, set(ICP_ASSOCIATIONS))
        _check_int(o, "max_iters", self.max_iters, 1, 10000)
        _check_range(o, "tol_m", self.tol_m, 0.0, 1.0, lo_open=True)
        _check_range(o, "tol_rad", self.tol_rad, 0.0, 1.0, lo_open=True)
        _check_range(o, "max_dist_m", self.max_dist_m, 0.0, 10.0, lo_open=True)
        _check_int(o, "min_points", self.min_points, 3, 1 << 20)
        _check_range(o, "point_weight", self.point_weight, 0.0, 1e3)
        _check_range(o, "normal_agree_deg", self.normal_agree_deg, 0.0, 90.0, lo_open=True)
        _check_int(o, "normal_min_quadrants", self.normal_min_quadrants, 1, 4)
        _check_int(o, "prescan_frames", self.prescan_frames, 1, 4096)
        _check_int(o, "chunk", self.chunk, 1, 1 << 24)
        _check_choice(o, "contact_accel", self.contact_accel, set(CONTACT_ACCELERATIONS))
        _check_range(o, "contact_threshold_n", self.contact_threshold_n, 0.0, 100.0,
                     lo_open=True)
        _check_int(o, "ref_height_px", self.ref_height_px, 1, 1 << 16)


def depth_noise_preset(name: str) -> DepthNoiseConfig:
    """'none' (the default: off) or 'kinect' (a Kinect v1-like sensor, see DepthNoiseConfig).

    Where the kinect numbers come from: the axial and lateral noise from Nguyen et al. 2012's
    measurements and the disparity step from Khoshelham & Elberink 2012 (sources); the
    dropout (0.5% of pixels, 10% at depth edges) and the one hole of radius 1 px (at 64 rows)
    per frame are assumptions, neither from a source nor measured on a sensor
    (tests/perception/test_perception_geometry.py checks that they are applied as stated).
    """
    if name == "none":
        return DepthNoiseConfig()
    if name == "kinect":
        return DepthNoiseConfig(enabled=True, dropout=0.005, edge_dropout=0.1, n_holes=1,
                                hole_radius_px=1.0, disparity_step_per_m=0.00285,
                                quant_step_m=0.001)
    raise ValueError(f"noise={name!r} is unknown; expected one of {list(DEPTH_NOISE_PRESETS)}")


def perception_preset(noise: str) -> PerceptionConfig:
    """The perception settings for depth of the named noise preset ('none' or 'kinect')."""
    depth_noise_preset(noise)  # validates the name
    if noise == "kinect":
        return PerceptionConfig(change_threshold_m=0.008, manip_tol_m=0.015)
    return PerceptionConfig()


# ---------------------------------------------------------------------------- presets


# Both presets train the contact classifier on stop-gradient latents (contact_grad="stop"), the
# one departure from the proposal's joint gradient: with it the held-out contact term stops
# over-fitting and every held-out model term is lower (experiments/RESULTS.md). ModelConfig's
# own defaults stay the proposal's.


def _quick() -> Config:
    return Config(
        data=DataConfig(n_traj=32, n_frames=40, K=3, H=8, batch_size=16, shard_traj=16),
        # 32x32 keeps the main job within minutes on a 2-core CPU (64x64 takes about twice as long)
        render=RenderConfig(width=32, height=32, chunk=256),
        model=ModelConfig(contact_grad="stop"),
        train=TrainConfig(steps=300, steps_per_call=25, eval_every=100, checkpoint_every=100),
    )


def _cpu() -> Config:
    # A model that works, trained in under an hour on a 2-core CPU with both kinds (staged
    # training, contactjax/train/staged.py); every size was chosen by a measured run
    # (experiments/RESULTS.md, "The cpu preset").
    return Config(
        data=DataConfig(n_traj=768, n_frames=60, K=3, H=20, stride=2, batch_size=16,
                        shard_traj=64, eval_traj=64),
        render=RenderConfig(width=48, height=48, chunk=512),
        model=ModelConfig(latent_dim=16, recon_every=4, contact_grad="stop",
                          decoder_head="subpixel"),
        train=TrainConfig(schedule="staged", steps=300, lr=3e-4, warmup_steps=20,
                          steps_per_call=25, eval_every=500, checkpoint_every=500,
                          staged=StagedConfig(ae_steps=4000, ae_batch_size=32, ae_lr=2e-3,
                                              dyn_steps=1500, dyn_batch_size=64,
                                              dyn_lr=3e-3)),
    )


def _paper() -> Config:
    # Sized to converge within 30 minutes on one GPU (benchmarks/RESULTS.md has its times).
    # Reconstruction at every 8th window time: the decoder costs ~8x the encoder per time. The
    # held-out set is 256 trajectories and 8 batches: 8 trajectories were too few to judge it.
    return Config(
        data=DataConfig(n_traj=4096, n_frames=100, K=3, H=40, batch_size=256, shard_traj=256,
                        eval_traj=256),
        render=RenderConfig(width=64, height=64, chunk=8192),
        model=ModelConfig(latent_dim=16, enc_channels=(32, 64, 128), dec_channels=(128, 64, 32),
                          mlp_width=128, mlp_depth=2, classifier_width=128, recon_every=8,
                          contact_grad="stop"),
        train=TrainConfig(steps=16000, steps_per_call=100, eval_every=1000,
                          checkpoint_every=1000, eval_batches=8),
    )


PRESETS = {"quick": _quick, "cpu": _cpu, "paper": _paper}


def preset(name: str) -> Config:
    """The named preset: 'quick' (a 2-core CPU, minutes: checks the pipeline), 'cpu' (a 2-core
    CPU, under an hour: a model that works) or 'paper' (one GPU)."""
    if name not in PRESETS:
        raise ValueError(f"preset={name!r} is unknown; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


def resolve(preset_name: str = "quick", path: str | Path | None = None,
            overrides: Sequence[str] = ()) -> Config:
    """The Config a command line names: the file at `path` (else the preset), then `overrides`
    (`with_overrides`' PATH=VALUE assignments).

    Raises:
      ValueError: an unknown preset, a missing or invalid file, or a bad override; the message
        names the option (--preset, --config, --set).
    """
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"--config: no such file {str(path)!r}")
        try:
            cfg = Config.load(path)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--config {str(path)!r}: {e}") from None
    else:
        try:
            cfg = preset(preset_name)
        except ValueError as e:
            raise ValueError(f"--preset: {e}") from None
    if overrides:
        try:
            cfg = with_overrides(cfg, overrides)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--set: {e}") from None
    return cfg


__all__ = [
    "BASELINE_KINDS", "CameraConfig", "Config", "ControlConfig", "CostConfig", "DataConfig",
    "DecompositionConfig", "DepthNoiseConfig", "EvalConfig", "LossWeights", "ModelConfig",
    "ODEConfig", "OODConfig", "ObjectConfig", "PLANNERS", "PRESETS", "PartConfig",
    "PerceptionConfig", "PlannerConfig", "RenderConfig", "SCHEDULES", "SHAPES", "SimConfig",
    "StagedConfig", "TASKS", "TaskConfig", "TrainConfig", "depth_noise_preset", "from_dict",
    "perception_preset", "preset", "resolve", "to_dict", "with_overrides",
]
