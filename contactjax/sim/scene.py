"""The pusher scene: the static geometry description that the renderer consumes.

`GeomInfo` is the contract between `sim/` and `render/`: for every geom of an `MjModel`, its type,
nominal size, body, role (table / manipulator / object), colour and, for mesh geoms, the vertices
and faces in the geom's own frame (MuJoCo re-centres and re-orients a mesh file's vertices, so they
are read back from the compiled model, not from the file).

An object is one free body: a single box, sphere, capsule or convex mesh geom, or a compound of
several (`ObjectConfig(kind="compound")`, or a non-convex mesh split into convex parts by
`sim.decompose`), whose body frame sits at its centre of mass (`sim.shapes`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from contactjax.config import SimConfig
from contactjax.sim import shapes
from contactjax.sim.decompose import convex_parts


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


# ---------------------------------------------------------------------------- the pusher scene

# Fixed geometry of the manipulator (metres, kilograms). The pusher hovers at PUSHER_HEIGHT; the
# finger hangs from its underside, so the fingertip clears the table by about 2 cm at rest and
# meets any object (objects are at least 1 cm tall by ObjectConfig's bounds, 6 cm by default).
PUSHER_HEIGHT = 0.17
PUSHER_HALF = (0.025, 0.025, 0.012)
PUSHER_MASS = 0.3
FINGER_LENGTH = 0.12
FINGER_RADIUS = 0.01
FINGER_MASS = 0.05
FINGER_RANGE = 2.2  # rad: the hinge limit keeps the finger from swinging through the pusher
TOUCH_RADIUS = 0.016  # touch-sensor site around the fingertip (> FINGER_RADIUS)
TOUCH_LENGTH = 0.07  # the touch site covers the finger's lower 7 cm (where objects are met)
# Centring springs on the slides: full control holds the pusher XY_REACH from the centre in x/y
# and Z_REACH in z, so random controls keep everything inside the camera's view.
XY_REACH = 0.2
Z_REACH = 0.02
SLIDE_ARMATURE = 0.01
YAW_DAMPING = 0.1
YAW_ARMATURE = 0.002
FINGER_ARMATURE = 1e-4
TABLE_HALF = 0.6
# The reference pose qpos0 puts the objects clear of the finger at x = REF_X, stacked REF_DZ apart
# (a valid pose for mj_setConst; rollouts place every object on the table).
REF_X = 0.15
REF_DZ = 0.12
# Euler's implicit damping is disabled (one factorization less per step): the stiffest damping,
# the z slide's, has h c / m ~ 0.25, far inside explicit Euler's stability bound of 2.
# Collision bits: table 1, finger 2, objects 3 (collide with both). Finger-table pairs are
# excluded (the fingertip cannot reach the table), the pusher box is visual only.
_BITS = {"table": (1, 1), "finger": (2, 2), "object": (3, 3), "visual": (0, 0)}

ACTUATORS = ("x", "y", "z", "yaw", "finger")
N_CTRL = len(ACTUATORS)

_MESH_KIND = "mesh"


@dataclass(frozen=True, eq=False)
class Scene:
    """A compiled pusher scene and the ids the rest of contactjax needs.

    Fields:
      model: the compiled MjModel (nominal object sizes; rollouts randomize them per trajectory).
      geoms: GeomInfo with roles TABLE / MANIPULATOR / OBJECT and object indices.
      config: the SimConfig it was built from.
      camera_name: name of the fixed camera ("main").
      xml: the MJCF text (mesh vertices inlined), for reproducibility and debugging.
      pusher_body, finger_body: body ids.
      object_bodies: [n_obj] body ids; object_geoms: [n_obj] geom ids.
      object_qpos_adr: [n_obj] qpos address of each free joint (pos xyz then quat wxyz).
      object_dof_adr: [n_obj] dof address of each free joint.
      pusher_qpos_adr: qpos addresses of the x, y, z, yaw joints; finger_qpos_adr: the finger hinge.
      force_adr, torque_adr, touch_adr: sensordata addresses (force/torque are 3 wide).
      finger_site: site id of the force/torque site at the finger's attachment.
      finger_geom: geom id of the finger capsule.
      slide_stiffness: (kx, ky, kz) N/m of the centring springs, needed by the scripted controller.
      object_mesh_inertia: [n_obj, 3] principal inertia per unit mass of mesh objects (0 otherwise).
      object_mesh_rbound: [n_obj] bounding radius of mesh objects (0 otherwise).
      object_kinds: [n_obj] what each object is as built: its ObjectConfig.kind, except that a
        non-convex mesh split into convex parts is "compound".
      object_compound: [n_obj] the `shapes.CompoundBody` of compound objects, else None.
    """

    model: mujoco.MjModel
    geoms: GeomInfo
    config: object
    camera_name: str
    xml: str
    pusher_body: int
    finger_body: int
    object_bodies: np.ndarray
    object_geoms: np.ndarray
    object_qpos_adr: np.ndarray
    object_dof_adr: np.ndarray
    pusher_qpos_adr: np.ndarray
    finger_qpos_adr: int
    force_adr: int
    torque_adr: int
    touch_adr: int
    finger_site: int
    finger_geom: int
    slide_stiffness: tuple[float, float, float]
    object_mesh_inertia: np.ndarray
    object_mesh_rbound: np.ndarray
    object_kinds: tuple[str, ...]
    object_compound: tuple[shapes.CompoundBody | None, ...]

    @property
    def n_objects(self) -> int:
        return int(self.object_bodies.shape[0])


def look_at_xyaxes(pos, target) -> np.ndarray:
    """MuJoCo camera `xyaxes` (6 numbers) for a camera at `pos` looking at `target`, z up.

    MuJoCo cameras look along their frame's -z with +y up in the image, so z_cam = -forward,
    x_cam = forward x up (image right), y_cam = z_cam x x_cam.

    Raises:
      ValueError: if pos == target.
    """
    pos = np.asarray(pos, np.float64)
    fwd = np.asarray(target, np.float64) - pos
    n = np.linalg.norm(fwd)
    if n == 0:
        raise ValueError(f"target: must differ from pos, both are {pos.tolist()}")
    fwd /= n
    up = np.array([0.0, 0.0, 1.0])
    if abs(fwd @ up) > 0.999:  # looking straight down/up: use world y as the image's up
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(-fwd, x)
    return np.concatenate([x, y])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _load_mesh(obj_cfg, index: int, mesh):
    """Vertices and faces of object `index`'s mesh: a given trimesh object or the config's file."""
    import trimesh

    if mesh is None:
        path = obj_cfg.mesh_file
        try:
            mesh = trimesh.load(path, force="mesh")
        except (OSError, ValueError) as e:
            raise ValueError(f"objects[{index}].mesh_file={path!r} could not be read: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"objects[{index}]: expected a trimesh.Trimesh mesh, got "
                         f"{type(mesh).__name__}")
    if len(mesh.faces) < 4:
        raise ValueError(f"objects[{index}]: mesh has {len(mesh.faces)} faces, need >= 4")
    return mesh


def _read_mesh(path: str, where: str):
    """A compound's mesh part from its file: (vertices, faces), convex."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except (OSError, ValueError) as e:
        raise ValueError(f"{where}.mesh_file={path!r} could not be read: {e}") from e
    if len(mesh.faces) < 4 or not mesh.is_convex:
        raise ValueError(f"{where}.mesh_file={path!r}: expected a closed convex mesh (MJX "
                         "collides a mesh as its convex hull); split it into convex parts")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _resolve_objects(config, meshes: dict) -> tuple[dict, dict]:
    """({i: (vertices, faces)} of single convex meshes, {i: (Part, ...)} of compounds)."""
    mesh_data, compound = {}, {}
    for i, o in enumerate(config.objects):
        if o.kind == _MESH_KIND:
            mesh = _load_mesh(o, i, meshes.get(i))
            parts = convex_parts(mesh, o.decomposition, i)
            if mesh.is_convex:
                mesh_data[i] = parts[0]
            else:
                compound[i] = tuple(shapes.Part("mesh", np.zeros(3), np.zeros(3),
                                                np.array([1.0, 0, 0, 0]), v, f)
                                    for v, f in parts)
        elif o.kind == "compound":
            parts = []
            for k, pc in enumerate(o.layout):
                vf = (_read_mesh(pc.mesh_file, f"objects[{i}].parts[{k}]")
                      if pc.kind == _MESH_KIND else (None, None))
                parts.append(shapes.part_from_config(pc, *vf))
            compound[i] = tuple(parts)
    return mesh_data, compound


def _nominal_scale(o) -> float:
    """The size s of a compound at the scene's nominal size (a mesh's fixed scale)."""
    return o.size_range[0] if o.kind == _MESH_KIND else 0.5 * (o.size_range[0] + o.size_range[1])


def _compound_xml(i: int, o, parts: tuple, mass: float, common: str) -> tuple[str, str, float]:
    """(asset xml, body contents xml, resting height of the centre of mass) of compound i."""
    s = _nominal_scale(o)
    mp = shapes.mass_properties(parts)  # cheap: recomputed rather than carried along
    assets, geoms = [], []
    for k, p in enumerate(parts):
        name = f"obj{i}" if k == 0 else f"obj{i}_{k}"
        where = f'name="{name}" pos="{_fmt(s * (p.pos - mp.com))}" quat="{_fmt(p.quat)}"'
        if p.kind == _MESH_KIND:
            assets.append(f'<mesh name="mesh{i}_{k}" vertex="{_fmt(p.vertices)}" '
                          f'face="{_fmt(p.faces)}" scale="{s} {s} {s}"/>')
            geoms.append(f'<geom type="mesh" mesh="mesh{i}_{k}" {where} {common}/>')
        else:
            n = {"box": 3, "sphere": 1, "capsule": 2}[p.kind]
            geoms.append(f'<geom type="{p.kind}" size="{_fmt(s * p.size[:n])}" {where} '
                         f'{common}/>')
    # the body frame is the centre of mass: explicit inertia from the parts (sim.shapes)
    inertial = (f'<inertial pos="0 0 0" quat="{_fmt(mp.iquat)}" mass="{mass:.9g}" '
                f'diaginertia="{_fmt(mass * s * s * mp.inertia)}"/>')
    return " ".join(assets), inertial + "".join(geoms), s * shapes.rest_height(parts, mp.com)


def _compound_body(model, i: int, o, parts: tuple, body: int) -> shapes.CompoundBody:
    """The compiled compound object i at scale 1 (geoms read back: MuJoCo re-centres meshes)."""
    s = _nominal_scale(o)
    mp = shapes.mass_properties(parts)
    geoms = tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == body))
    return shapes.CompoundBody(
        geoms=geoms, kinds=tuple(p.kind for p in parts),
        size=np.array(model.geom_size[list(geoms)]) / s,
        pos=np.array(model.geom_pos[list(geoms)]) / s,
        rbound=np.array(model.geom_rbound[list(geoms)]) / s,
        inertia=mp.inertia, rest_z=shapes.rest_height(parts, mp.com),
        radius=shapes.bounding_radius(parts, mp.com),
        scalable=o.size_range[0] != o.size_range[1] and all(p.kind != _MESH_KIND for p in parts))


def _object_attrs(o, mass: float | None) -> str:
    """The geom attributes of object o (collision bits, colour, mass if given, friction)."""
    ct, ca = _BITS["object"]
    mu = 0.5 * (o.friction_range[0] + o.friction_range[1])
    m = "" if mass is None else f'mass="{mass:.9g}" '
    return (f'contype="{ct}" conaffinity="{ca}" rgba="{_fmt(o.rgba)}" {m}'
            f'friction="{mu:.9g} 0.005 0.0001" condim="3"')


def _object_geom_xml(i: int, o, size: float) -> tuple[str, float]:
    """The geom element of object i at nominal size, and its resting height (body z)."""
    mass = 0.5 * (o.mass_range[0] + o.mass_range[1])
    common = f'name="obj{i}" {_object_attrs(o, mass)}'
    if o.kind == "box":
        return f'<geom type="box" size="{size} {size} {size}" {common}/>', size
    if o.kind == "sphere":
        return f'<geom type="sphere" size="{size}" {common}/>', size
    if o.kind == "capsule":
        # lying on its side (long axis = body x) so it rests stably on the table
        half = size * o.capsule_aspect
        return (f'<geom type="capsule" size="{size} {half}" quat="0.70710678 0 0.70710678 0" '
                f'{common}/>', size)
    return f'<geom type="mesh" mesh="mesh{i}" {common}/>', 0.0  # height fixed after compiling


def _slide_gains(c) -> tuple[float, float, float, float]:
    """(kxy, kz, cxy, cz): stiffness and damping of the pusher's centring slide springs."""
    kxy = c.actuator_force / XY_REACH
    kz = c.actuator_force / Z_REACH
    m_all = PUSHER_MASS + FINGER_MASS
    # near-critical damping of the slide springs (zeta ~ 0.7): damped, not sluggish
    cxy = 1.4 * np.sqrt(kxy * (m_all + SLIDE_ARMATURE))
    cz = 1.4 * np.sqrt(kz * (m_all + SLIDE_ARMATURE))
    return kxy, kz, cxy, cz


def _objects_xml(c, mesh_data: dict, compound: dict) -> tuple[list[str], list[str]]:
    """(asset elements: meshes, then compounds' parts; one free body element per object)."""
    assets = []
    for i, (verts, faces) in mesh_data.items():
        scale = c.objects[i].size_range[0]
        assets.append(f'<mesh name="mesh{i}" vertex="{_fmt(verts)}" face="{_fmt(faces)}" '
                      f'scale="{scale} {scale} {scale}"/>')
    objects = []
    for i, o in enumerate(c.objects):
        size = 0.5 * (o.size_range[0] + o.size_range[1])
        if i in compound:
            mass = 0.5 * (o.mass_range[0] + o.mass_range[1])
            asset, geom, z = _compound_xml(i, o, compound[i], mass, _object_attrs(o, None))
            assets.append(asset)
        else:
            geom, z = _object_geom_xml(i, o, size)
        objects.append(f'<body name="object{i}" pos="{REF_X} 0 {z + REF_DZ * i:.9g}">'
                       f'<freejoint name="object{i}"/>{geom}</body>')
    return assets, objects


def _pusher_xml(c) -> str:
    """The pusher body (slide joints x, y, z, the yaw hinge) and its finger, indented for the
    worldbody of `_scene_xml`."""
    kxy, kz, cxy, cz = _slide_gains(c)
    px, py, pz = PUSHER_HALF
    f_ct, f_ca = _BITS["finger"]
    v_ct, v_ca = _BITS["visual"]
    ft_z = -pz
    return f"""<body name="pusher" pos="0 0 {PUSHER_HEIGHT}" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" stiffness="{kxy:.9g}" damping="{cxy:.9g}"
             armature="{SLIDE_ARMATURE}"/>
      <joint name="y" type="slide" axis="0 1 0" stiffness="{kxy:.9g}" damping="{cxy:.9g}"
             armature="{SLIDE_ARMATURE}"/>
      <joint name="z" type="slide" axis="0 0 1" stiffness="{kz:.9g}" damping="{cz:.9g}"
             armature="{SLIDE_ARMATURE}"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="{YAW_DAMPING}"
             armature="{YAW_ARMATURE}"/>
      <geom name="pusher" type="box" size="{px} {py} {pz}" mass="{PUSHER_MASS}"
            rgba="0.2 0.3 0.8 1" contype="{v_ct}" conaffinity="{v_ca}"/>
      <body name="finger" pos="0 0 {ft_z}">
        <joint name="finger" type="hinge" axis="0 1 0" damping="{c.finger_damping}"
               armature="{FINGER_ARMATURE}" range="{-FINGER_RANGE} {FINGER_RANGE}"/>
        <geom name="finger" type="capsule" fromto="0 0 0 0 0 {-FINGER_LENGTH}"
              size="{FINGER_RADIUS}" mass="{FINGER_MASS}" rgba="0.15 0.7 0.3 1"
              contype="{f_ct}" conaffinity="{f_ca}" friction="0.5 0.005 0.0001" condim="3"/>
        <site name="ft" pos="0 0 0" size="0.005"/>
        <site name="tip" type="capsule" size="{TOUCH_RADIUS}"
              fromto="0 0 {TOUCH_LENGTH - FINGER_LENGTH} 0 0 {-FINGER_LENGTH}"/>
      </body>
    </body>"""


def _scene_xml(config, mesh_data: dict, compound: dict) -> str:
    """The MJCF of the scene `build_scene` describes."""
    c = config
    cam = c.camera
    assets, objects = _objects_xml(c, mesh_data, compound)
    t_ct, t_ca = _BITS["table"]
    return f"""<mujoco model="contactjax_pusher">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.timestep}" iterations="{c.solver_iterations}"
          ls_iterations="{c.ls_iterations}" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="640"/></visual>
  <asset>
    {' '.join(assets)}
  </asset>
  <worldbody>
    <light name="sun" pos="0.3 -0.4 1.5" dir="-0.2 0.25 -1" directional="true"/>
    <camera name="main" pos="{_fmt(cam.pos)}" xyaxes="{_fmt(look_at_xyaxes(cam.pos, cam.target))}"
            fovy="{cam.fovy_deg}"/>
    <geom name="table" type="plane" size="{TABLE_HALF} {TABLE_HALF} 0.01" rgba="0.8 0.8 0.8 1"
          contype="{t_ct}" conaffinity="{t_ca}" friction="0.5 0.005 0.0001"/>
    {_pusher_xml(c)}
    {' '.join(objects)}
  </worldbody>
  <actuator>
    <motor name="x" joint="x" gear="{c.actuator_force}" ctrlrange="-1 1"/>
    <motor name="y" joint="y" gear="{c.actuator_force}" ctrlrange="-1 1"/>
    <motor name="z" joint="z" gear="{c.actuator_force}" ctrlrange="-1 1"/>
    <motor name="yaw" joint="yaw" gear="{c.yaw_torque}" ctrlrange="-1 1"/>
    <motor name="finger" joint="finger" gear="{c.finger_torque}" ctrlrange="-1 1"/>
  </actuator>
  <sensor>
    <force name="finger_force" site="ft"/>
    <torque name="finger_torque" site="ft"/>
    <touch name="finger_touch" site="tip"/>
  </sensor>
</mujoco>
"""


def _rest_mesh_objects(model: mujoco.MjModel, mesh_data: dict, obj_bodies: np.ndarray,
                       obj_geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rests each mesh object's lowest vertex on the table (model.body_pos, in place); returns
    its inertia per unit mass [n_obj, 3] (for randomized masses) and its geom_rbound [n_obj]."""
    n_obj = len(obj_bodies)
    mesh_inertia = np.zeros((n_obj, 3))
    mesh_rbound = np.zeros(n_obj)
    for i in mesh_data:
        g = obj_geoms[i]
        mid = model.geom_dataid[g]
        va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        v = model.mesh_vert[va:va + vn]
        # vertices are in the geom frame, the geom frame sits at geom_pos/quat in the body frame
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        vb = v @ rot.reshape(3, 3).T + model.geom_pos[g]
        model.body_pos[obj_bodies[i], 2] = -vb[:, 2].min() + REF_DZ * i
        mesh_inertia[i] = model.body_inertia[obj_bodies[i]] / model.body_mass[obj_bodies[i]]
        mesh_rbound[i] = model.geom_rbound[g]
    return mesh_inertia, mesh_rbound


def _check_mjx(model: mujoco.MjModel, part_object: dict[int, int]) -> None:
    """Raises ValueError if MJX cannot collide a geom pair of the scene or load the model."""
    shapes.check_mjx_collisions(model, part_object)
    try:
        from mujoco import mjx  # MJX pulls in JAX: only a compiled scene needs it

        mjx.put_model(model)
    except (ValueError, NotImplementedError) as e:
        raise ValueError(f"MJX cannot simulate this scene (mjx.put_model failed): {e}") from e


def _geom_roles(model: mujoco.MjModel, gid, part_object: dict[int, int]
                ) -> tuple[np.ndarray, np.ndarray]:
    """(Role per geom [ngeom], object index per geom, -1 for non-object geoms)."""
    role = np.full(model.ngeom, Role.HIDDEN, np.int32)
    object_index = np.full(model.ngeom, -1, np.int32)
    role[gid("table")] = Role.TABLE
    role[gid("pusher")] = Role.MANIPULATOR
    role[gid("finger")] = Role.MANIPULATOR
    for g, i in part_object.items():
        role[g] = Role.OBJECT
        object_index[g] = i
    return role, object_index


class _Objects(NamedTuple):
    """The objects of a compiled scene model, once placed: ids and per-object facts."""

    bodies: np.ndarray        # [n_obj] int32 body ids
    geoms: np.ndarray         # [n_obj] int32 geom ids ("obj{i}": a compound's first part)
    joints: list[int]         # [n_obj] free joint ids
    mesh_inertia: np.ndarray  # [n_obj, 3] inertia per unit mass of mesh objects
    mesh_rbound: np.ndarray   # [n_obj] bounding radius of mesh objects
    compound: dict[int, shapes.CompoundBody]
    part_object: dict[int, int]  # {geom id: object index} of every object geom


def _place_objects(model: mujoco.MjModel, config, mesh_data: dict,
                   compound: dict) -> _Objects:
    """Rests mesh objects on the table and stacks every object at qpos0 (model, in place);
    returns the objects' ids and facts."""
    n_obj = len(config.objects)
    bid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
    gid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
    jid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
    obj_bodies = np.array([bid(f"object{i}") for i in range(n_obj)], np.int32)
    obj_geoms = np.array([gid(f"obj{i}") for i in range(n_obj)], np.int32)
    obj_joints = [jid(f"object{i}") for i in range(n_obj)]

    mesh_inertia, mesh_rbound = _rest_mesh_objects(model, mesh_data, obj_bodies, obj_geoms)
    bodies = {i: _compound_body(model, i, config.objects[i], parts, obj_bodies[i])
              for i, parts in compound.items()}
    # stack objects above one another at qpos0 (a valid, non-overlapping reference pose);
    # rollouts place them on the table
    for i in range(n_obj):
        model.qpos0[model.jnt_qposadr[obj_joints[i]]:model.jnt_qposadr[obj_joints[i]] + 3] = \
            model.body_pos[obj_bodies[i]]
    mujoco.mj_setConst(model, mujoco.MjData(model))
    part_object = {g: i for i in range(n_obj)
                   for g in (bodies[i].geoms if i in bodies else (int(obj_geoms[i]),))}
    return _Objects(obj_bodies, obj_geoms, obj_joints, mesh_inertia, mesh_rbound, bodies,
                    part_object)


def build_scene(config, meshes: dict | None = None) -> Scene:
    """Builds and compiles the 5-DoF pusher scene of the proposal (section IV-C).

    A table plane; a gravity-compensated pusher with slide joints x, y, z (soft centring springs)
    and a yaw hinge; a capsule finger on a horizontal hinge with its own motor and passive damping
    (a pendulum when not driven); five motors with ctrlrange [-1, 1] and gear = the force/torque
    scale of SimConfig; a force + torque sensor at the finger's attachment and a touch sensor
    around the fingertip; free objects from `config.objects`, resting on the table at nominal
    size; a fixed camera "main" from `config.camera`.

    Args:
      config: a SimConfig.
      meshes: optional {object index: trimesh.Trimesh} for kind="mesh" objects, used instead of
        reading `mesh_file` (the mesh is scaled by size_range[0]); a non-convex one is split into
        convex parts as its ObjectConfig.decomposition says (`sim.decompose.convex_parts`).

    Returns:
      The compiled Scene.

    Raises:
      ValueError: bad mesh (unreadable file; not convex with decomposition.method="none"; a
        compound's mesh part not convex), MuJoCo compile errors, a geom pair MJX cannot collide,
        or a model that MJX cannot handle (mjx.put_model fails); `decompose.MissingExtraError`
        (a ValueError) when a decomposition needs CoACD and it is not installed.
      TypeError: if `config` is not a SimConfig.
    """
    if not isinstance(config, SimConfig):
        raise TypeError(f"config: expected a SimConfig, got {type(config).__name__}")
    meshes = dict(meshes or {})
    for i in meshes:
        if not (isinstance(i, int) and 0 <= i < len(config.objects)
                and config.objects[i].kind == _MESH_KIND):
            raise ValueError(f"meshes: key {i!r} is not the index of a kind='mesh' object")
    mesh_data, compound = _resolve_objects(config, meshes)
    xml = _scene_xml(config, mesh_data, compound)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"the pusher scene failed to compile in MuJoCo: {e}") from e
    objects = _place_objects(model, config, mesh_data, compound)
    _check_mjx(model, objects.part_object)
    return _scene(config, model, xml, objects)


def _scene(config, model: mujoco.MjModel, xml: str, objects: _Objects) -> Scene:
    """The Scene of a compiled, checked model: its geoms' roles and the ids and addresses."""
    bid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
    gid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
    jid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
    sid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, n)
    role, object_index = _geom_roles(model, gid, objects.part_object)
    kxy, kz, _, _ = _slide_gains(config)
    obj_joints, bodies = objects.joints, objects.compound
    return Scene(
        model=model,
        geoms=describe_geoms(model, role, object_index),
        config=config,
        camera_name="main",
        xml=xml,
        pusher_body=bid("pusher"),
        finger_body=bid("finger"),
        object_bodies=objects.bodies,
        object_geoms=objects.geoms,
        object_qpos_adr=np.array([model.jnt_qposadr[j] for j in obj_joints], np.int32),
        object_dof_adr=np.array([model.jnt_dofadr[j] for j in obj_joints], np.int32),
        pusher_qpos_adr=np.array([model.jnt_qposadr[jid(n)] for n in ("x", "y", "z", "yaw")],
                                 np.int32),
        finger_qpos_adr=int(model.jnt_qposadr[jid("finger")]),
        force_adr=int(model.sensor_adr[sid("finger_force")]),
        torque_adr=int(model.sensor_adr[sid("finger_torque")]),
        touch_adr=int(model.sensor_adr[sid("finger_touch")]),
        finger_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ft"),
        finger_geom=gid("finger"),
        slide_stiffness=(kxy, kxy, kz),
        object_mesh_inertia=objects.mesh_inertia,
        object_mesh_rbound=objects.mesh_rbound,
        object_kinds=tuple("compound" if i in bodies else o.kind
                           for i, o in enumerate(config.objects)),
        object_compound=tuple(bodies.get(i) for i in range(len(config.objects))),
    )
