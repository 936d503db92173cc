"""Datasets of perception labels: a user's recording, or a simulated dataset relabelled.

Both write the checksummed shards and manifest of `contactjax generate` (data/shards.py), one
shard at a time, each recorded in the manifest only once it is complete, so an interrupted run
resumes: shards in the manifest that verify are kept, the rest are redone. The manifest's
"labels" entry records where the labels came from and the perception and noise settings; a
resumed run with other settings, or (a recording) of other files, is refused
(ManifestMismatchError), as datasets are not mixed.

Contact: in both, `contact` is the perceived label, the F/T threshold rule of
perception/contact.py on the stored F/T readings and the joint states. `contact_true`, the
geometric finger-object contact, exists only where a simulator gave it: a relabelled dataset
carries its source's, a recording's is `shards.CONTACT_UNKNOWN`, and the manifest's
"contact_truth" says which ("simulator" or "absent"); agreement with the truth is reported
only where there is truth.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from contactjax._args import UsageError
from contactjax.config import (
    Config,
    DataConfig,
    DepthNoiseConfig,
    PerceptionConfig,
    RenderConfig,
    from_dict,
    to_dict,
)
from contactjax.data import shards as sh
from contactjax.data.generate import manifest_summary, package_versions, shard_stats
from contactjax.perception import icp as icp_mod
from contactjax.perception.contact import contact_from_ft, fd_acceleration, free_acceleration
from contactjax.perception.manipulator import ManipulatorRig, joint_addresses, make_rig
from contactjax.perception.noise import noisy_depths
from contactjax.perception.pipeline import (
    Labeler,
    PerceptionLabels,
    label_trajectories,
    make_labeler,
)
from contactjax.perception.pointcloud import prescan_from_depths, render_prescan_depth
from contactjax.perception.recording import (
    CONFIG,
    Recording,
    RecordingError,
    open_recording,
    recording_digest,
)
from contactjax.render.camera import camera_to_dict
from contactjax.render.labels import make_render_scene
from contactjax.sim.scene import build_scene

ProgressFn = Callable[[str], None]


def _scene(config: Config, camera=None):
    """(scene, rscene) of a config, the rscene's camera replaced by `camera` if given."""
    scene = build_scene(config.sim)
    rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
    if camera is not None:
        rscene = dataclasses.replace(rscene, camera=camera)
    return scene, rscene


def _label_fields(pl: PerceptionLabels) -> dict[str, np.ndarray]:
    return {"mask_m": np.asarray(pl.mask_m), "mask_e": np.asarray(pl.mask_e),
            "flow_m": np.asarray(pl.flow_m), "flow_e": np.asarray(pl.flow_e),
            "visible": np.asarray(pl.visible)}


def _icp_stats(pl: PerceptionLabels) -> dict[str, Any]:
    status = np.asarray(pl.icp_status)
    return {"pairs": int(status.size),
            **{name: int((status == code).sum()) for code, name in icp_mod.STATUS_NAMES.items()},
            "iters_sum": int(np.asarray(pl.icp_iters).sum())}


def _start(out_dir: Path, identity_config: Config, labels: dict[str, Any], base: dict[str, Any]
           ) -> dict[str, Any]:
    """The manifest to fill: a fresh one, or the old one's verified shards (same settings and,
    for a recording, the same files: labels["source_sha256"])."""
    old = sh.load_manifest(out_dir)
    if old is not None:
        sh.check_identity(old, identity_config, out_dir / sh.MANIFEST)
        was = old.get("labels", {})
        if was.get("settings") != labels["settings"]:
            raise sh.ManifestMismatchError(
                f"{out_dir / sh.MANIFEST}: holds labels made with other settings "
                f"({was.get('settings')!r}); use another directory")
        if was.get("source_sha256") != labels.get("source_sha256"):
            raise sh.ManifestMismatchError(
                f"{out_dir / sh.MANIFEST}: holds the labels of another recording (from "
                f"{was.get('source')!r}, whose files had sha256 {was.get('source_sha256')}; "
                f"{labels['source']!r} has {labels.get('source_sha256')}); use another "
                f"directory or --no-resume")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {"format": sh.FORMAT, "format_version": sh.FORMAT_VERSION,
                "identity": sh.dataset_identity(identity_config),
                "config": to_dict(identity_config), "packages": package_versions(),
                "device": jax.devices()[0].device_kind, "shards": {}, "fields": {},
                "complete": False, "labels": labels,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **base}
    if old is not None:
        for name, e in old.get("shards", {}).items():
            try:
                sh.read_shard(out_dir / e["file"], e)
            except sh.CorruptShardError:
                continue
            manifest["shards"][name] = e
        manifest["fields"] = old.get("fields", {})
        manifest["created"] = old.get("created", manifest["created"])
    sh.save_manifest(out_dir, manifest)
    return manifest


def _write(out_dir: Path, manifest: dict[str, Any], jobs: Iterable[tuple[str, int, int, Callable]],
           progress: ProgressFn | None) -> dict[str, Any]:
    """Runs each (split, index, traj_start, make) job whose shard is missing; returns the
    completed manifest. `make()` returns (record, stats)."""
    for split, index, start, make in jobs:
        name = sh.shard_name(split, index)
        if name in manifest["shards"]:
            continue
        t0 = time.perf_counter()
        rec, stats = make()
        entry = sh.write_shard(out_dir / name, rec)
        entry.update(split=split, index=index, traj_start=start,
                     **shard_stats(rec, int(np.shape(rec["mask_e"])[1])), icp=stats)
        manifest["shards"][name] = entry
        manifest["fields"] = {k: {"dtype": str(np.asarray(v).dtype),
                                  "shape": [None, *np.shape(v)[1:]]} for k, v in rec.items()}
        sh.save_manifest(out_dir, manifest)
        if progress is not None:
            progress(f"{name}: {entry['n_traj']} trajectories in {time.perf_counter() - t0:.1f}s"
                     f" (ICP {stats['converged']}/{stats['pairs']} pairs converged)")
    manifest.update(manifest_summary(manifest))
    manifest["complete"] = True
    sh.save_manifest(out_dir, manifest)
    return manifest


class _Labelling(NamedTuple):
    """What labels a shard: the labeller and its rig, the joints' qpos and dof addresses, and
    the finger's mass (for the contact rule)."""

    lab: Labeler
    rig: ManipulatorRig
    adr: np.ndarray
    dof: np.ndarray
    mass: float


def _labelling(scene, rscene, prescan, pcfg: PerceptionConfig, frame_dt: float) -> _Labelling:
    """The `_Labelling` of a scene, its RenderScene and a pre-scan."""
    rig = make_rig(scene, rscene)
    lab = make_labeler(rig, prescan, pcfg, frame_dt)
    adr, dof = joint_addresses(scene)
    return _Labelling(lab, rig, adr, dof, float(scene.model.body_mass[scene.finger_body]))


# ---------------------------------------------------------------------------- simulated datasets


def simulated_prescan(key: jax.Array, rscene, model, noise: DepthNoiseConfig, frames: int):
    """The pre-scan of a simulated scene: its empty workspace rendered, `frames` noisy copies
    (one when noise is off) merged by a per-pixel median."""
    clean = render_prescan_depth(rscene, model)
    m = frames if noise.enabled else 1
    stack = noisy_depths(key, noise, jnp.broadcast_to(clean, (m, *clean.shape)),
                         rscene.camera.fy)
    return prescan_from_depths(rscene.camera, stack)


def relabel_dataset(src_dir: str | Path, out_dir: str | Path, pcfg: PerceptionConfig,
                    noise: DepthNoiseConfig, *, seed: int = 0, resume: bool = True,
                    progress: ProgressFn | None = None) -> dict[str, Any]:
    """Relabels a simulated dataset from its depth and proprioception alone.

    Masks and flows are recomputed by the perception pipeline from each shard's depth (with
    `noise` added, and stored noisy, as a real sensor's would be) and the manipulator's joint
    states (qpos/qvel of its joints); the analytic masks and flows are not read. The contact
    label is recomputed from the stored F/T readings and joint states (perception/contact.py,
    as for a recording); the simulator's geometric contact stays in contact_true, so the two
    can be compared. Everything else (rgb, controls, F/T, simulator state) is carried over, and
    the source's dataset identity is kept, so the same Config trains on either dataset.

    Args:
      src_dir: a dataset written by `generate_dataset`; out_dir: where to write (not src_dir).
      pcfg: perception settings; noise: the depth noise model (off: clean depth).
      seed: the noise key's seed (frames of shard c of split s use fold_in keys of it).
      resume: keep verified shards of an interrupted run (False: start over).
      progress: called with one line per written shard.

    Returns:
      The written manifest.

    Raises:
      FileNotFoundError / ManifestMismatchError / CorruptShardError: a missing, mismatched
        or corrupt source or output.
      UsageError: out_dir is src_dir, or the source has more than one object.
    """
    src_dir, out_dir = Path(src_dir), Path(out_dir)
    src, config = _source(src_dir, out_dir)
    if not resume and (out_dir / sh.MANIFEST).exists():
        (out_dir / sh.MANIFEST).unlink()
    settings = {"perception": to_dict(pcfg), "noise": to_dict(noise), "seed": seed}
    manifest = _start(out_dir, config, {"source": str(src_dir), "kind": "relabelled",
                                        "settings": settings},
                      {"dt": src["dt"], "splits": src["splits"], "camera": src["camera"],
                       "contact_truth": src.get("contact_truth", sh.TRUTH_ABSENT)})
    scene, rscene = _scene(config)
    key = jax.random.key(seed)
    prescan = simulated_prescan(jax.random.fold_in(key, 0), rscene, scene.model, noise,
                                pcfg.prescan_frames)
    lb = _labelling(scene, rscene, prescan, pcfg, config.sim.frame_dt)
    entries = sorted(src["shards"].values(), key=lambda e: (e["split"], e["index"]))
    # shard k's noise key is fold_in(key, 1 + k), made only when the shard is (re)made
    jobs = [(e["split"], e["index"], e["traj_start"],
             functools.partial(_relabel_shard, src_dir, e, key, k, noise, rscene.camera.fy, lb))
            for k, e in enumerate(entries)]
    return _write(out_dir, manifest, jobs, progress)


def _source(src_dir: Path, out_dir: Path) -> tuple[dict[str, Any], Config]:
    """(manifest, Config) of the dataset to relabel, checked (see `relabel_dataset`)."""
    if src_dir.resolve() == out_dir.resolve():
        raise UsageError(f"--out: must differ from the source dataset {str(src_dir)!r}")
    src = sh.load_manifest(src_dir)
    if src is None:
        raise FileNotFoundError(f"{src_dir / sh.MANIFEST}: no dataset manifest here")
    config = from_dict(Config, src["config"])
    sh.check_identity(src, config, src_dir / sh.MANIFEST)
    if len(config.sim.objects) != 1:
        raise UsageError(f"{src_dir}: perception labels track one object; this dataset's "
                         f"scene has {len(config.sim.objects)}")
    return src, config


def _relabel_shard(src_dir: Path, e: dict[str, Any], key: jax.Array, k: int,
                   noise: DepthNoiseConfig, fy: float, lb: _Labelling
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record, ICP stats) of source shard `e`, the k-th: noisy depth, perceived labels."""
    rec = sh.read_shard(src_dir / e["file"], e)
    depth = noisy_depths(jax.random.fold_in(key, 1 + k), noise, rec["depth"], fy)
    joints, vel = rec["qpos"][..., lb.adr], rec["qvel"][..., lb.dof]
    pl = label_trajectories(lb.lab, depth, joints, vel)
    out = dict(rec)
    out.update(_label_fields(pl), depth=np.asarray(depth),
               contact=_contact(lb.lab, pl, lb.rig, rec["ft"], joints, vel, rec["ctrl"],
                                lb.mass))
    return out, _icp_stats(pl)


# ---------------------------------------------------------------------------- recordings


def recording_config(rec: Recording, n_frames: int, n_train: int, n_eval: int,
                     shard_traj: int) -> Config:
    """The Config of a recording's dataset: its sim (manipulator) config, image size, sizes."""
    h = min(8, n_frames - 3)
    if h < 1:
        raise RecordingError(f"{rec.path}: episodes of {n_frames} frames are too short; "
                             f"training windows need at least 4")
    render = RenderConfig(width=rec.camera.width, height=rec.camera.height)
    sim = dataclasses.replace(rec.sim, frame_skip=max(1, round(rec.frame_dt / rec.sim.timestep)))
    if not math.isclose(sim.frame_dt, rec.frame_dt, rel_tol=1e-6):
        raise RecordingError(f"{rec.path}: frame_dt={rec.frame_dt} is not a multiple of the sim "
                             f"config's timestep {rec.sim.timestep}; set sim.timestep so it is")
    data = DataConfig(n_traj=n_train, eval_traj=n_eval, n_frames=n_frames, K=3, H=h,
                      shard_traj=shard_traj, batch_size=min(32, n_train))
    return Config(sim=sim, render=render, data=data)


def _episode_record(ep: dict[str, np.ndarray], nq: int, nv: int, nbody: int,
                    adr: np.ndarray, dof: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    t = ep["depth"].shape[0]
    qpos = np.full((t, nq), np.nan, np.float32)
    qvel = np.full((t, nv), np.nan, np.float32)
    qpos[:, adr] = ep["joints"]
    qvel[:, dof] = ep["joint_vel"]
    return {"rgb": ep["rgb"], "depth": ep["depth"], "ctrl": ep["ctrl"], "ft": ep["ft"],
            "time": np.arange(t, dtype=np.float32) * dt, "qpos": qpos, "qvel": qvel,
            "xpos": np.full((t, nbody, 3), np.nan, np.float32),
            "xquat": np.full((t, nbody, 4), np.nan, np.float32)}


# the finger's acceleration without contact, [N, T] frames at once (one compile per shape)
_free_accelerations = jax.jit(jax.vmap(jax.vmap(free_acceleration, in_axes=(None, 0, 0, 0)),
                                       in_axes=(None, 0, 0, 0)))


def _contact(lab: Labeler, pl: PerceptionLabels, rig: ManipulatorRig, ft, joints, vel, ctrl,
             mass: float) -> np.ndarray:
    """[N, T] uint8 contact labels from F/T [N, T, 6] and joint states (perception/contact.py)."""
    cfg = lab.cfg
    if cfg.contact_accel == "model":
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        acc = _free_accelerations(rig, f32(joints), f32(vel), f32(ctrl))
    else:
        acc = fd_acceleration(pl.finger_com_vel, lab.frame_dt)
    return np.asarray(contact_from_ft(jnp.asarray(ft, jnp.float32)[..., :3], pl.site_xmat, acc,
                                      mass, cfg.contact_threshold_n)).astype(np.uint8)


def label_recording(rec_dir: str | Path, out_dir: str | Path, pcfg: PerceptionConfig, *,
                    eval_episodes: int | None = None, shard_traj: int = 16, resume: bool = True,
                    progress: ProgressFn | None = None) -> dict[str, Any]:
    """Labels a user's recording (recording.py's format) into a training dataset.

    The whole recording is read and checked before anything is written to `out_dir`. A rerun
    into a directory of this recording's labels resumes them; labels of another recording
    there (files with another sha256, `recording_digest`) are refused, or redone from scratch
    with `resume=False`.

    Args:
      rec_dir: the recording directory; out_dir: the dataset directory to write.
      pcfg: perception settings.
      eval_episodes: the last this many episodes form the held-out split (default: one in
        eight, at least one when there are two or more episodes).
      shard_traj: episodes per shard.
      resume, progress: as in `relabel_dataset`.

    Returns:
      The written manifest; `out_dir/config.json` holds the Config to train with.

    Raises:
      RecordingError: naming a missing or malformed file of the recording.
      ManifestMismatchError: out_dir holds labels of other settings or another recording.
      UsageError: a bad eval_episodes.
    """
    rec = open_recording(rec_dir)
    out_dir = Path(out_dir)
    n = len(rec.episodes)
    n_eval = (n // 8 or (1 if n >= 2 else 0)) if eval_episodes is None else eval_episodes
    if not 0 <= n_eval < n:
        raise UsageError(f"eval_episodes={eval_episodes!r}: expected 0 <= value < {n} episodes")
    prescan_depths = rec.prescan_depths()
    t = rec.frames_per_episode()  # every episode read and checked before anything is written
    config = recording_config(rec, t, n - n_eval, n_eval, shard_traj)
    digest = recording_digest(rec)
    scene, rscene = _scene(config, rec.camera)
    prescan = prescan_from_depths(rec.camera, prescan_depths)
    lb = _labelling(scene, rscene, prescan, pcfg, rec.frame_dt)
    camera = camera_to_dict(rec.camera)
    settings = {"perception": to_dict(pcfg),
                "camera": {k: camera[k] for k in ("rot", "trans", "fx", "fy", "cx", "cy")}}
    splits = {"train": {"n_traj": n - n_eval, "n_shards": math.ceil((n - n_eval) / shard_traj)},
              "eval": {"n_traj": n_eval, "n_shards": math.ceil(n_eval / shard_traj)}}
    if not resume and (out_dir / sh.MANIFEST).exists():
        (out_dir / sh.MANIFEST).unlink()
    manifest = _start(out_dir, config, {"source": str(rec.path), "kind": "recording",
                                        "source_sha256": digest, "settings": settings},
                      {"dt": rec.frame_dt, "splits": splits, "camera": camera,
                       "contact_truth": sh.TRUTH_ABSENT})
    config.save(out_dir / CONFIG)
    jobs = []
    for split, lo, count in (("train", 0, n - n_eval), ("eval", n - n_eval, n_eval)):
        for c in range(math.ceil(count / shard_traj)):
            idx = list(range(lo + c * shard_traj, lo + min((c + 1) * shard_traj, count)))
            jobs.append((split, c, c * shard_traj,
                         functools.partial(_recording_shard, rec, idx, lb, scene.model)))
    return _write(out_dir, manifest, jobs, progress)


def _recording_shard(rec: Recording, episodes: list[int], lb: _Labelling,
                     m: mujoco.MjModel) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record, ICP stats) of a shard of a recording's episodes: perceived labels, contact
    unknown, the simulator's fields NaN where a recording has no value."""
    eps = [rec.episode(i) for i in episodes]
    stack = lambda k: np.stack([e[k] for e in eps])  # noqa: E731
    pl = label_trajectories(lb.lab, stack("depth"), stack("joints"), stack("joint_vel"))
    c = _contact(lb.lab, pl, lb.rig, stack("ft"), stack("joints"), stack("joint_vel"),
                 stack("ctrl"), lb.mass)
    recd = {k: np.stack([v[k] for v in (
        _episode_record(e, m.nq, m.nv, m.nbody, lb.adr, lb.dof, rec.frame_dt)
        for e in eps)]) for k in ("rgb", "depth", "ctrl", "ft", "time", "qpos", "qvel",
                                  "xpos", "xquat")}
    recd.update(_label_fields(pl), contact=c,
                contact_true=np.full(c.shape, sh.CONTACT_UNKNOWN, np.uint8),
                status=np.zeros(len(eps), np.int32))
    return recd, _icp_stats(pl)


__all__ = ["label_recording", "recording_config", "relabel_dataset",
           "simulated_prescan"]
