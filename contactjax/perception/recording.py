"""A user's RGB-D recording on disk, and labelling it (or a simulated dataset) into shards.

On-disk format of a recording directory (version 1):

    RECORDING/
      recording.json          {"format": "contactjax-recording", "version": 1,
                               "frame_dt": 0.025,              seconds between frames
                               "depth_scale_m": 0.001,         metres per unit of a uint16 PNG
                               "camera": {"width": W, "height": H, "fx", "fy", "cx", "cy",
                                          "rot": 3x3 world-to-camera rotation (OpenCV axes:
                                                 x right, y down, z forward),
                                          "trans": [3] (p_cam = rot p_world + trans)},
                               "sim": {...} optional: a SimConfig as JSON (config.to_dict),
                                      the manipulator's model; default SimConfig(),
                               "episodes": ["ep000", ...]}   sub-directories, in order
      prescan/depth.npy       [M, H, W] float32 metres: the empty workspace (no manipulator,
                              no objects), M >= 1 frames; or prescan/000000.png ... (uint16)
      ep000/rgb.npy           [T, H, W, 3] uint8;            or ep000/rgb/000000.png ...
      ep000/depth.npy         [T, H, W] float32 metres, 0 = no return;
                              or ep000/depth/000000.png ... uint16 times depth_scale_m
      ep000/joints.npy        [T, 5] manipulator joint positions x, y, z (m), yaw, finger (rad)
      ep000/joint_vel.npy     [T, 5] optional joint velocities (else central differences)
      ep000/ctrl.npy          [T, 5] controls in [-1, 1], ctrl[t] held from frame t to t + 1
      ep000/ft.npy            [T, 6] finger force (N) and torque (N m) in the F/T sensor's frame

Every episode has the same T (a dataset's trajectories have one length). Pixel (i, j) is row i
from the top, column j; the camera's pixel centres are at (j + 0.5, i + 0.5).

`label_recording(recording, out)` writes the checksummed shards of `contactjax generate`
(data/shards.py) plus `config.json`, the Config to train with:
`contactjax train --config OUT/config.json --data OUT`. The object's pose is unknown on real data:
qpos/qvel hold the manipulator's joints and NaN for the objects, xpos/xquat are NaN,
contact_true repeats the F/T contact label. `relabel_dataset(src, out)` relabels a simulated
dataset from its depth (optionally with sensor noise) and proprioception, ignoring its analytic
masks and flows; it keeps the source's identity, so `contactjax train --preset P --data OUT`
trains on it unchanged. Both resume: shards recorded in the manifest that verify are kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from contactjax.config import (
    SimConfig,
    from_dict,
    to_dict,
)
from contactjax.perception.manipulator import N_JOINTS, joint_velocities
from contactjax.render.camera import Camera

FORMAT = "contactjax-recording"
VERSION = 1
META = "recording.json"
CONFIG = "config.json"


class RecordingError(ValueError):
    """A recording file is missing or malformed; the message names the file."""


# ---------------------------------------------------------------------------- reading


def _load_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise RecordingError(f"{path}: missing (a recording directory needs {META})")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise RecordingError(f"{path}: expected format {FORMAT!r} version {VERSION}")
    return meta


def _camera(meta: dict[str, Any], where: Path) -> Camera:
    c = meta.get("camera")
    keys = ("width", "height", "fx", "fy", "cx", "cy", "rot", "trans")
    if not isinstance(c, dict) or any(k not in c for k in keys):
        raise RecordingError(f"{where}: 'camera' needs the fields {list(keys)}")
    try:
        rot = np.asarray(c["rot"], np.float64)
        trans = np.asarray(c["trans"], np.float64)
        w, h = int(c["width"]), int(c["height"])
        f = [float(c[k]) for k in ("fx", "fy", "cx", "cy")]
    except (TypeError, ValueError) as e:
        raise RecordingError(f"{where}: bad camera values ({e})") from None
    if rot.shape != (3, 3) or trans.shape != (3,) or w < 1 or h < 1 or f[0] <= 0 or f[1] <= 0:
        raise RecordingError(f"{where}: camera rot must be 3x3, trans 3 numbers, width/height "
                             f"and fx/fy positive")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
        raise RecordingError(f"{where}: camera rot is not a rotation matrix")
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Camera(rot=f32(rot), trans=f32(trans), fx=f32(f[0]), fy=f32(f[1]), cx=f32(f[2]),
                  cy=f32(f[3]), width=w, height=h)


def _load_array(path: Path, shape: tuple[int | None, ...], kind: str) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise RecordingError(f"{path}: cannot be read as .npy ({e})") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape,
                                                                             strict=True)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise RecordingError(f"{path}: expected shape {want}, got {list(a.shape)}")
    if kind == "u8" and a.dtype != np.uint8:
        raise RecordingError(f"{path}: expected dtype uint8, got {a.dtype}")
    if kind == "f" and not np.issubdtype(a.dtype, np.floating):
        raise RecordingError(f"{path}: expected a float array, got {a.dtype}")
    if kind == "f" and not np.all(np.isfinite(a)):
        raise RecordingError(f"{path}: has non-finite values")
    return a


def _load_pngs(folder: Path, shape: tuple[int, ...], scale: float | None) -> np.ndarray:
    from PIL import Image

    files = sorted(folder.glob("*.png"))
    if not files:
        raise RecordingError(f"{folder}: no .png frames")
    out = []
    for f in files:
        try:
            with Image.open(f) as im:
                a = np.asarray(im)
        except OSError as e:
            raise RecordingError(f"{f}: cannot be read as PNG ({e})") from None
        want = shape if scale is None else shape[:2]
        if a.shape != want:
            raise RecordingError(f"{f}: expected an image of shape {list(want)}, got "
                                 f"{list(a.shape)}")
        out.append(a.astype(np.float32) * scale if scale is not None else a.astype(np.uint8))
    return np.stack(out)


def _frames(ep: Path, name: str, hw: tuple[int, int], scale: float) -> np.ndarray:
    """rgb [T, H, W, 3] uint8 (scale unused) or depth [T, H, W] metres, from .npy or PNGs."""
    npy, folder = ep / f"{name}.npy", ep / name
    if npy.is_file():
        return (_load_array(npy, (None, *hw, 3), "u8") if name == "rgb"
                else _load_array(npy, (None, *hw), "f").astype(np.float32))
    if folder.is_dir():
        return _load_pngs(folder, (*hw, 3) if name == "rgb" else hw,
                          None if name == "rgb" else scale)
    raise RecordingError(f"{npy}: missing (or a folder {folder} of PNG frames)")


@dataclasses.dataclass(frozen=True)
class Recording:
    """An opened recording: its metadata, checked; episodes are read on demand."""

    path: Path
    frame_dt: float
    depth_scale_m: float
    camera: Camera
    sim: SimConfig
    episodes: tuple[str, ...]

    def prescan_depths(self) -> np.ndarray:
        """[M, H, W] float32 metres of the empty workspace."""
        hw = (self.camera.height, self.camera.width)
        folder = self.path / "prescan"
        if (folder / "depth.npy").is_file():
            return _load_array(folder / "depth.npy", (None, *hw), "f").astype(np.float32)
        if folder.is_dir() and any(folder.glob("*.png")):
            return _load_pngs(folder, hw, self.depth_scale_m)
        raise RecordingError(f"{folder / 'depth.npy'}: missing (the pre-scan of the empty "
                             f"workspace, or PNG frames in {folder})")

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Episode i: rgb, depth, joints, joint_vel (given or estimated), ctrl, ft; checked."""
        ep = self.path / self.episodes[i]
        if not ep.is_dir():
            raise RecordingError(f"{ep}: missing episode directory")
        hw = (self.camera.height, self.camera.width)
        rgb = _frames(ep, "rgb", hw, self.depth_scale_m)
        depth = _frames(ep, "depth", hw, self.depth_scale_m)
        t = depth.shape[0]
        out = {"rgb": rgb, "depth": depth}
        for name, width in (("joints", N_JOINTS), ("ctrl", N_JOINTS), ("ft", 6)):
            out[name] = _load_array(ep / f"{name}.npy", (t, width), "f").astype(np.float32)
        if rgb.shape[0] != t:
            raise RecordingError(f"{ep / 'rgb'}: {rgb.shape[0]} frames, depth has {t}")
        vel = ep / "joint_vel.npy"
        out["joint_vel"] = (_load_array(vel, (t, N_JOINTS), "f").astype(np.float32)
                            if vel.is_file()
                            else np.asarray(joint_velocities(out["joints"], self.frame_dt)))
        return out


def open_recording(path: str | Path) -> Recording:
    """Opens and checks a recording directory's metadata (see the module docstring).

    Raises:
      RecordingError: naming the missing or malformed file.
    """
    path = Path(path)
    if not path.is_dir():
        raise RecordingError(f"{path}: no such recording directory")
    meta_path = path / META
    meta = _load_json(meta_path)
    try:
        dt = float(meta["frame_dt"])
        scale = float(meta.get("depth_scale_m", 0.001))
        eps = tuple(str(e) for e in meta["episodes"])
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"{meta_path}: needs frame_dt (s) and episodes (a list of "
                             f"directory names): {e}") from None
    if not (dt > 0 and math.isfinite(dt)) or not (scale > 0) or not eps:
        raise RecordingError(f"{meta_path}: frame_dt and depth_scale_m must be > 0 and "
                             f"episodes non-empty")
    try:
        sim = from_dict(SimConfig, meta["sim"]) if "sim" in meta else SimConfig()
    except (ValueError, TypeError) as e:
        raise RecordingError(f"{meta_path}: 'sim' is not a valid SimConfig ({e})") from None
    return Recording(path=path, frame_dt=dt, depth_scale_m=scale, camera=_camera(meta, meta_path),
                     sim=sim, episodes=eps)


def write_recording(path: str | Path, camera: Camera, frame_dt: float,
                    episodes: list[dict[str, np.ndarray]], prescan_depth: np.ndarray,
                    sim: SimConfig | None = None) -> Path:
    """Writes a recording in the .npy layout (e.g. to export simulated data as one).

    Args:
      path: the directory (created).
      camera, frame_dt: the camera and seconds per frame.
      episodes: dicts with rgb [T, H, W, 3] uint8, depth [T, H, W], joints, ctrl [T, 5],
        ft [T, 6] and optionally joint_vel [T, 5].
      prescan_depth: [M, H, W] metres.
      sim: the manipulator's SimConfig (omitted: the default).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    names = []
    for i, ep in enumerate(episodes):
        d = path / f"ep{i:03d}"
        d.mkdir(exist_ok=True)
        for k in ("rgb", "depth", "joints", "ctrl", "ft", "joint_vel"):
            if k in ep:
                np.save(d / f"{k}.npy", np.asarray(ep[k], np.uint8 if k == "rgb"
                                                   else np.float32))
        names.append(d.name)
    (path / "prescan").mkdir(exist_ok=True)
    np.save(path / "prescan" / "depth.npy", np.asarray(prescan_depth, np.float32))
    cam = {"width": camera.width, "height": camera.height,
           **{k: float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy")},
           "rot": np.asarray(camera.rot).tolist(), "trans": np.asarray(camera.trans).tolist()}
    meta = {"format": FORMAT, "version": VERSION, "frame_dt": float(frame_dt),
            "depth_scale_m": 0.001, "camera": cam, "episodes": names}
    if sim is not None:
        meta["sim"] = to_dict(sim)
    (path / META).write_text(json.dumps(meta, indent=2))
    return path
