"""Fixtures for the render tests: a hand-written MJCF scene with every rendered geom type."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from contactjax.sim.scene import Role, describe_geoms

# A plane table, a manipulator (slider box + capsule finger), and objects of every kind the
# renderer supports (box, sphere, capsule, cylinder, ellipsoid, convex mesh), one camera looking
# down at the table. offsamples=0: no multisampling, so MuJoCo samples pixel centres as we do.
SCENE_XML = """
<mujoco>
  <visual><quality offsamples="0" numslices="64" numstacks="64"/><map znear="0.01"/></visual>
  <asset>
    <mesh name="tetra" vertex="0 0 0.05  0.05 -0.03 -0.02  -0.05 -0.03 -0.02  0 0.05 -0.02"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0.4 0.4 0.05" rgba="0.6 0.6 0.6 1"/>
    <camera name="cam" pos="0.25 -0.35 0.45" xyaxes="0.814 0.581 0 -0.36 0.505 0.785"
            fovy="50"/>
    <camera name="top" pos="0 0 0.6" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <body name="pusher" pos="-0.12 -0.05 0.06">
      <joint name="px" type="slide" axis="1 0 0"/>
      <joint name="py" type="slide" axis="0 1 0"/>
      <geom name="pusher_box" type="box" size="0.03 0.02 0.015" rgba="0.2 0.4 0.9 1"/>
      <body name="finger" pos="0.04 0 -0.02">
        <joint name="fh" type="hinge" axis="0 1 0"/>
        <geom name="finger" type="capsule" fromto="0 0 0 0.05 0 -0.01" size="0.008"
              rgba="0.2 0.8 0.9 1"/>
      </body>
    </body>
    <body name="obox" pos="0.05 0.02 0.03" euler="0 0 30">
      <freejoint/>
      <geom name="obox" type="box" size="0.04 0.03 0.03" rgba="0.85 0.35 0.15 1"/>
    </body>
    <body name="osphere" pos="-0.06 0.12 0.035">
      <freejoint/>
      <geom name="osphere" type="sphere" size="0.035" rgba="0.9 0.8 0.1 1"/>
    </body>
    <body name="ocaps" pos="0.12 0.13 0.025" euler="80 0 20">
      <freejoint/>
      <geom name="ocaps" type="capsule" size="0.022 0.04" rgba="0.5 0.9 0.3 1"/>
    </body>
    <body name="ocyl" pos="0.15 -0.08 0.03" euler="0 20 0">
      <freejoint/>
      <geom name="ocyl" type="cylinder" size="0.03 0.03" rgba="0.7 0.2 0.7 1"/>
    </body>
    <body name="oell" pos="-0.05 -0.14 0.03" euler="0 0 40">
      <freejoint/>
      <geom name="oell" type="ellipsoid" size="0.04 0.025 0.02" rgba="0.3 0.3 0.9 1"/>
    </body>
    <body name="omesh" pos="-0.16 0.06 0.03" euler="0 0 15">
      <freejoint/>
      <geom name="omesh" type="mesh" mesh="tetra" rgba="0.9 0.5 0.6 1"/>
    </body>
  </worldbody>
</mujoco>
"""

ROLES = {"table": Role.TABLE, "pusher_box": Role.MANIPULATOR, "finger": Role.MANIPULATOR}


def load_scene():
    """(model, data after mj_forward at a perturbed pose, GeomInfo)."""
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = model.qpos0
    data.qpos[:3] = [0.02, -0.01, 0.4]
    # Rotate the free bodies a bit so that faces are seen at generic angles.
    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            a = model.jnt_qposadr[j]
            q = data.qpos[a + 3:a + 7] + 0.15 * rng.standard_normal(4)
            data.qpos[a + 3:a + 7] = q / np.linalg.norm(q)
    mujoco.mj_forward(model, data)
    role = np.full(model.ngeom, Role.OBJECT, np.int32)
    for name, r in ROLES.items():
        role[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)] = r
    info = describe_geoms(model, role)
    return model, data, info


@pytest.fixture(scope="session")
def scene_model():
    """(model, data, GeomInfo) of SCENE_XML, shared by the session."""
    return load_scene()
