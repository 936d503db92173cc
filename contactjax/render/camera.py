"""Pinhole camera: intrinsics from MuJoCo's fovy, extrinsics from the MJCF camera, projections.

Conventions (OpenCV): camera frame x right, y down, z forward; a world point p maps to camera
coordinates p_c = R p + t and to pixel coordinates u = fx x_c / z_c + cx, v = fy y_c / z_c + cy,
where (u, v) = (column, row) with pixel (i, j) centred at (j + 0.5, i + 0.5) and row 0 at the top
of the image, as in MuJoCo's renderer. MuJoCo cameras look along -z of their frame with y up, so
R = diag(1, -1, -1) @ cam_xmat.T and t = -R @ cam_xpos (MJX-NOTES.md, "Camera"); fovy is the
vertical field of view, fy = (H / 2) / tan(fovy / 2), fx = fy, cx = W / 2, cy = H / 2.
Reference: Hartley & Zisserman, "Multiple View Geometry", 2nd ed., ch. 6 (the pinhole model).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from contactjax._types import Array, ArrayLike


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera; array fields are pytree leaves, the image size is static.

    Fields:
      rot: [3, 3] float32, world-to-camera rotation R (OpenCV axes).
      trans: [3] float32, world-to-camera translation t (p_c = R p + t).
      fx, fy, cx, cy: [] float32, focal lengths and principal point in pixels.
      width, height: int (static), image size W x H in pixels.
    """

    rot: Array
    trans: Array
    fx: Array
    fy: Array
    cx: Array
    cy: Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))

    @property
    def position(self) -> Array:
        """[3] camera centre in world coordinates, -R^T t."""
        return -self.rot.T @ self.trans

    @property
    def intrinsics(self) -> Array:
        """[3, 3] the matrix K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        return jnp.stack([jnp.stack([self.fx, z, self.cx]), jnp.stack([z, self.fy, self.cy]),
                          jnp.stack([z, z, o])])


def _check_size(width: int, height: int) -> None:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}={v!r} is invalid; expected a positive int")


def camera_from_pose(cam_xpos: ArrayLike, cam_xmat: ArrayLike, fovy_deg: float, width: int,
                     height: int) -> Camera:
    """A camera from MuJoCo's camera pose and vertical field of view.

    Args:
      cam_xpos: [3] camera position in the world (MuJoCo `data.cam_xpos[i]`).
      cam_xmat: [3, 3] or [9] camera orientation, columns = camera axes in world coordinates,
        camera looking along -z (MuJoCo `data.cam_xmat[i]`).
      fovy_deg: vertical field of view in degrees, in (0, 180).
      width, height: image size in pixels.

    Returns:
      The `Camera` (float32 leaves).

    Raises:
      ValueError: on a bad shape, field of view or image size.
    """
    _check_size(width, height)
    pos = np.asarray(cam_xpos, dtype=np.float64)
    mat = np.asarray(cam_xmat, dtype=np.float64)
    if pos.shape != (3,):
        raise ValueError(f"cam_xpos: expected shape (3,), got {pos.shape}")
    if mat.shape == (9,):
        mat = mat.reshape(3, 3)
    if mat.shape != (3, 3):
        raise ValueError(f"cam_xmat: expected shape (3, 3) or (9,), got {mat.shape}")
    if not (0.0 < float(fovy_deg) < 180.0):
        raise ValueError(f"fovy_deg={fovy_deg!r} is invalid; expected a value in (0, 180)")
    rot = np.diag([1.0, -1.0, -1.0]) @ mat.T
    trans = -rot @ pos
    fy = (height / 2.0) / math.tan(math.radians(float(fovy_deg)) / 2.0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Camera(rot=f32(rot), trans=f32(trans), fx=f32(fy), fy=f32(fy), cx=f32(width / 2.0),
                  cy=f32(height / 2.0), width=int(width), height=int(height))


def camera_from_model(model: mujoco.MjModel, camera: str | int, width: int, height: int,
                      data: mujoco.MjData | None = None) -> Camera:
    """The camera named `camera` in a compiled MJCF model.

    Args:
      model: the compiled MjModel.
      camera: camera name or id.
      width, height: image size in pixels.
      data: an MjData whose `cam_xpos/cam_xmat` are current; default: `mj_forward` of the
        model's reference configuration (right for a camera fixed in the world body).

    Raises:
      ValueError: if the camera does not exist.
    """
    cam_id = camera if isinstance(camera, int | np.integer) else mujoco.mj_name2id(
        model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if not 0 <= cam_id < model.ncam:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise ValueError(f"camera={camera!r} is not a camera of this model; it has {names}")
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    return camera_from_pose(data.cam_xpos[cam_id], data.cam_xmat[cam_id],
                            float(model.cam_fovy[cam_id]), width, height)


def to_camera(cam: Camera, p_world: Array) -> Array:
    """World points [..., 3] to camera coordinates [..., 3] (OpenCV axes, z = depth)."""
    return p_world @ cam.rot.T + cam.trans


def project(cam: Camera, p_world: Array) -> tuple[Array, Array]:
    """Projects world points to pixels.

    Args:
      cam: the camera.
      p_world: [..., 3] world points.

    Returns:
      uv: [..., 2] pixel coordinates (column, row; pixel centres at +0.5).
      depth_m: [...] z-depth in metres (negative behind the camera; uv is then meaningless).
    """
    pc = to_camera(cam, p_world)
    z = pc[..., 2]
    u = cam.fx * pc[..., 0] / z + cam.cx
    v = cam.fy * pc[..., 1] / z + cam.cy
    return jnp.stack([u, v], axis=-1), z


def backproject(cam: Camera, uv: Array, depth_m: Array) -> Array:
    """Inverse of `project`: pixels [..., 2] at z-depths [...] to world points [..., 3]."""
    x = (uv[..., 0] - cam.cx) / cam.fx * depth_m
    y = (uv[..., 1] - cam.cy) / cam.fy * depth_m
    pc = jnp.stack([x, y, depth_m], axis=-1)
    return (pc - cam.trans) @ cam.rot


def projection_jacobian(cam: Camera, p_world: Array) -> Array:
    """d(uv)/d(p_world) of `project`, for turning world velocities into image flow.

    With p_c = R p + t = (x, y, z): d(u, v)/d(p_c) = [[fx / z, 0, -fx x / z^2],
    [0, fy / z, -fy y / z^2]], times R.

    Args:
      cam: the camera.
      p_world: [..., 3] world points (in front of the camera).

    Returns:
      [..., 2, 3] the Jacobian in pixels per metre.
    """
    pc = to_camera(cam, p_world)
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    zero = jnp.zeros_like(z)
    j_cam = jnp.stack([
        jnp.stack([cam.fx / z, zero, -cam.fx * x / (z * z)], axis=-1),
        jnp.stack([zero, cam.fy / z, -cam.fy * y / (z * z)], axis=-1),
    ], axis=-2)
    return j_cam @ cam.rot


def camera_to_dict(cam: Camera) -> dict[str, Any]:
    """The camera as JSON-ready numbers, the keys of a recording's "camera" entry
    (perception/recording.py) and of a dataset manifest's: width, height, fx, fy, cx, cy in
    pixels, rot [3][3] and trans [3] world-to-camera in OpenCV axes (p_c = rot p + trans)."""
    return {"width": int(cam.width), "height": int(cam.height),
            **{k: float(getattr(cam, k)) for k in ("fx", "fy", "cx", "cy")},
            "rot": np.asarray(cam.rot, np.float64).tolist(),
            "trans": np.asarray(cam.trans, np.float64).tolist()}


def pixel_centres(width: int, height: int) -> Array:
    """[H, W, 2] (u, v) of every pixel centre: (j + 0.5, i + 0.5)."""
    u = jnp.arange(width, dtype=jnp.float32) + 0.5
    v = jnp.arange(height, dtype=jnp.float32) + 0.5
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], axis=-1)


__all__ = ["Camera", "backproject", "camera_from_model", "camera_from_pose", "camera_to_dict",
           "pixel_centres", "project", "projection_jacobian", "to_camera"]
