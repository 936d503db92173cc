"""A user's RGB-D recording on disk, and turning a simulated dataset into one.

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

Every file of an episode has one row per frame, and every episode the same T (a dataset's
trajectories have one length). Pixel (i, j) is row i from the top, column j; the camera's pixel
centres are at (j + 0.5, i + 0.5). World coordinates are the manipulator model's
(sim/scene.py): z up, the table's surface at z = 0.

Joints (joints.npy, joint_vel.npy) are the manipulator model's joint coordinates, not world
coordinates: x, y, z (m) move the pusher body's origin (the centre of its box) from its
reference position (0, 0, 0.17) m (`sim.scene.PUSHER_HEIGHT`) along the world axes, so joints
(0, 0, 0, 0, 0) put it 17 cm above the table's centre; yaw (rad) turns the pusher about the
world z axis; finger (rad) is the finger's hinge about the pusher's y axis, 0 hanging straight
down, positive swinging the tip towards the pusher's -x. `manipulator.pusher_joints(position,
yaw, finger)` converts a measured world pose.

F/T (ft.npy): the sensor sits at the finger's attachment (the finger body's origin, on the
hinge axis), its axes the finger body's (they turn with yaw and the finger's hinge). ft[:3] is
the force the pusher exerts on the finger through the attachment, ft[3:] the torque about the
sensor's origin, both in the sensor's axes (MuJoCo's `force` and `torque` sensors on that
site). So with the finger held still and out of contact, rotated into the world, ft[:3] holds it up:
+m g along world z (0.49 N for the 50 g finger). The contact label uses the force only:
|m (a - g) - R ft[:3]| > contact_threshold_n (perception/contact.py), with R the sensor's
orientation from the joints. A sensor of another sign convention must be converted first.

Split: `label_recording` holds out the last `eval_episodes` episodes (`contactjax label
--eval-episodes N`; default one in eight, at least one when there are two or more) and trains
on the others, in the order of recording.json's "episodes".

A pre-scan from the simulator: `pointcloud.render_prescan_depth(rscene, model)` renders the
scene's table alone (no manipulator, no objects) as the camera sees it, [H, W]; save it with a
leading frame axis as prescan/depth.npy. `relabel.simulated_prescan` adds sensor noise to
M copies first. A simulated dataset (`contactjax generate`) stores its camera in its
manifest.json, under "camera", in this file's format (`render.camera.camera_to_dict`), and its
F/T readings in every shard ("ft"); `dataset_to_recording(dataset, out)` writes it as a
recording (with a rendered pre-scan), without simulating again.

`label_recording(recording, out)` (perception/relabel.py) checks the whole recording before it
writes anything, then writes the checksummed shards of `contactjax generate` (data/shards.py)
plus `config.json`, the Config to train with: `contactjax train --config OUT/config.json --data
OUT`. The object's pose is unknown on real data: qpos/qvel hold the manipulator's joints and
NaN for the objects, xpos/xquat are NaN, and there is no geometric contact: contact_true holds
`shards.CONTACT_UNKNOWN` and the manifest says "contact_truth": "absent". A rerun resumes only
a recording whose files are the same (their sha256, `recording_digest`); another recording
into the same directory is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from contactjax.config import (
    Config,
    SimConfig,
    from_dict,
    to_dict,
)
from contactjax.data import shards as sh
from contactjax.perception.manipulator import N_JOINTS, joint_addresses, joint_velocities
from contactjax.perception.pointcloud import render_prescan_depth
from contactjax.render.camera import Camera, camera_to_dict
from contactjax.render.labels import make_render_scene
from contactjax.sim.scene import build_scene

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


CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "rot", "trans")


def _camera(meta: dict[str, Any], where: Path) -> Camera:
    c = meta.get("camera")
    if not isinstance(c, dict):
        raise RecordingError(f"{where}: needs a 'camera' object with the fields "
                             f"{list(CAMERA_KEYS)}")
    missing = [k for k in CAMERA_KEYS if k not in c]
    if missing:
        raise RecordingError(f"{where}: 'camera' misses the field"
                             f"{'s' if len(missing) > 1 else ''} "
                             f"{', '.join(repr(k) for k in missing)}")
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


def _source(ep: Path, name: str) -> Path:
    """The file (or PNG folder) an episode's `name` was read from."""
    return ep / name if (name in ("rgb", "depth") and not (ep / f"{name}.npy").is_file()
                         and (ep / name).is_dir()) else ep / f"{name}.npy"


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
        """Episode i: rgb, depth, joints, joint_vel (given or estimated), ctrl, ft; checked.

        Raises:
          RecordingError: naming the file that is missing or malformed, or whose frame count
            differs from the depth's.
        """
        ep = self.path / self.episodes[i]
        if not ep.is_dir():
            raise RecordingError(f"{ep}: missing episode directory")
        hw = (self.camera.height, self.camera.width)
        depth = _frames(ep, "depth", hw, self.depth_scale_m)
        t = depth.shape[0]
        depth_file = _source(ep, "depth")
        out = {"rgb": _frames(ep, "rgb", hw, self.depth_scale_m), "depth": depth}
        for name, width in (("joints", N_JOINTS), ("ctrl", N_JOINTS), ("ft", 6),
                            ("joint_vel", N_JOINTS)):
            if name == "joint_vel" and not (ep / f"{name}.npy").is_file():
                continue
            out[name] = _load_array(ep / f"{name}.npy", (None, width), "f").astype(np.float32)
        for name, a in out.items():
            if a.shape[0] != t:
                raise RecordingError(f"{_source(ep, name)}: {a.shape[0]} frames, but "
                                     f"{depth_file} has {t}; every file of an episode needs "
                                     f"one row per frame")
        if "joint_vel" not in out:
            out["joint_vel"] = np.asarray(joint_velocities(out["joints"], self.frame_dt))
        return out

    def frames_per_episode(self) -> int:
        """Reads and checks every episode; returns their common frame count T.

        Raises:
          RecordingError: naming the first bad file, or an episode of another length.
        """
        t = None
        for i, name in enumerate(self.episodes):
            n = self.episode(i)["depth"].shape[0]
            if t is None:
                t = n
            elif n != t:
                raise RecordingError(f"{self.path / name}: {n} frames; every episode needs "
                                     f"{t} (as {self.episodes[0]})")
        return t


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
    names: list[str] = []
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
    meta = {"format": FORMAT, "version": VERSION, "frame_dt": float(frame_dt),
            "depth_scale_m": 0.001, "camera": camera_to_dict(camera), "episodes": names}
    if sim is not None:
        meta["sim"] = to_dict(sim)
    (path / META).write_text(json.dumps(meta, indent=2))
    return path


def recording_digest(rec: Recording) -> str:
    """The sha256 of a recording's content: recording.json, the pre-scan and every episode's
    files (their names relative to the recording, sizes and bytes, in sorted order); equal for
    the same files anywhere on disk, different if any of them changed."""
    files = [rec.path / META]
    for d in [rec.path / "prescan", *(rec.path / e for e in rec.episodes)]:
        files += sorted(f for f in d.rglob("*") if f.is_file())
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.relative_to(rec.path).as_posix()}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            while block := fh.read(1 << 24):
                h.update(block)
    return h.hexdigest()


def dataset_to_recording(dataset_dir: str | Path, out: str | Path, *, split: str = "train",
                         max_episodes: int | None = None) -> Path:
    """Writes a simulated dataset (`contactjax generate`) as a recording, without simulating.

    Each trajectory the simulator did not flag becomes an episode: its rgb and depth, the
    manipulator's joints and joint velocities (from qpos / qvel), ctrl and the F/T readings
    the shards store; the camera comes from the manifest, the manipulator's SimConfig from the
    dataset's config, and the pre-scan is the scene's table rendered alone
    (`pointcloud.render_prescan_depth`, noise-free).

    Args:
      dataset_dir: the dataset; out: the recording directory to write.
      split: "train" or "eval"; max_episodes: at most this many episodes (default: all).

    Returns:
      `out`.

    Raises:
      FileNotFoundError / ManifestMismatchError / CorruptShardError: a missing, old-format or
        corrupt dataset.
    """
    dataset_dir = Path(dataset_dir)
    manifest = sh.load_manifest(dataset_dir)
    if manifest is None:
        raise FileNotFoundError(f"{dataset_dir / sh.MANIFEST}: no dataset manifest here")
    config = from_dict(Config, manifest["config"])
    sh.check_identity(manifest, config, dataset_dir / sh.MANIFEST)
    camera = _camera(manifest, dataset_dir / sh.MANIFEST)
    scene = build_scene(config.sim)
    rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
    adr, dof = joint_addresses(scene)
    episodes: list[dict[str, np.ndarray]] = []
    limit = np.inf if max_episodes is None else max_episodes
    for _, rec in sh.open_dataset(dataset_dir, config, split).records():
        if len(episodes) >= limit:
            break
        for n in np.flatnonzero(rec["status"] == 0)[:int(min(limit - len(episodes), 1 << 30))]:
            episodes.append({"rgb": rec["rgb"][n], "depth": rec["depth"][n].astype(np.float32),
                             "joints": rec["qpos"][n][:, adr], "joint_vel": rec["qvel"][n][:, dof],
                             "ctrl": rec["ctrl"][n], "ft": rec["ft"][n]})
    prescan = np.asarray(render_prescan_depth(rscene, scene.model))[None]
    return write_recording(out, camera, config.sim.frame_dt, episodes, prescan, sim=config.sim)


__all__ = ["CAMERA_KEYS", "CONFIG", "FORMAT", "META", "Recording", "RecordingError", "VERSION",
           "dataset_to_recording", "open_recording", "recording_digest", "write_recording"]
