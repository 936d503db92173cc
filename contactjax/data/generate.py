"""`generate_dataset`: simulate, render and write a dataset of shards with a manifest; resumable.

Layout of `out_dir`: `manifest.json`, `train_00000.npz ...`, `eval_00000.npz ...` and, with
`preview=True`, `preview.png` and `preview.gif`. Shard c of a split holds the trajectories
[c * shard_traj, (c + 1) * shard_traj) made from the key fold_in(split_key, c) (see
`device.make_pools`), so a resumed run writes exactly what an uninterrupted one would.
"""

from __future__ import annotations

import importlib.metadata
import math
import platform
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from contactjax.config import Config, to_dict
from contactjax.data import shards as sh
from contactjax.data.device import (
    VISIBLE_WARN_BELOW,
    _scenes,
    record_chunk_jit,
    split_keys,
    visible_fraction,
)
from contactjax.data.preview import write_preview
from contactjax.render.camera import camera_to_dict

_PACKAGES = ("contactjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "trimesh")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in _PACKAGES:
        try:
            out[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def plan(config: Config) -> dict[str, dict[str, int]]:
    """Trajectories and shards per split: {"train": {"n_traj", "n_shards"}, "eval": ...}."""
    d = config.data
    return {"train": {"n_traj": d.n_traj, "n_shards": math.ceil(d.n_traj / d.shard_traj)},
            "eval": {"n_traj": d.eval_traj,
                     "n_shards": math.ceil(d.eval_traj / d.shard_traj)}}


def _new_manifest(config: Config) -> dict[str, Any]:
    _, rscene = _scenes(config)
    return {"format": sh.FORMAT, "format_version": sh.FORMAT_VERSION,
            "identity": sh.dataset_identity(config), "config": to_dict(config),
            "packages": package_versions(), "device": jax.devices()[0].device_kind,
            "dt": config.sim.frame_dt, "splits": plan(config), "shards": {}, "fields": {},
            # the rendering camera, as a recording gives it (perception/recording.py)
            "camera": camera_to_dict(rscene.camera), "contact_truth": sh.TRUTH_SIMULATOR,
            "complete": False, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def shard_stats(rec: dict[str, Any], n_frames: int) -> dict[str, Any]:
    """A shard's manifest counts: trajectories kept and excluded, their frames, the frames
    with a visible object, and (only where contact_true is known) the frames where the
    contact label equals the geometric contact."""
    ok = np.asarray(rec["status"]) == 0
    frames = int(ok.sum()) * n_frames
    agree = sh.contact_agreement(np.asarray(rec["contact"])[ok],
                                 np.asarray(rec["contact_true"])[ok])
    return {"n_ok": int(ok.sum()), "n_excluded": int((~ok).sum()), "frames": frames,
            "visible_frames": round(visible_fraction(np.asarray(rec["mask_e"])[ok]) * frames),
            "contact_agree_frames": None if agree is None else agree[0]}


def _entry_ok(out_dir: Path, entry: dict[str, Any]) -> bool:
    """Whether a manifest entry's shard is on disk and verifies."""
    try:
        sh.read_shard(out_dir / entry["file"], entry)
    except sh.CorruptShardError:
        return False
    return True


def generate_dataset(config: Config, out_dir: str | Path, *, preview: bool = False,
                     resume: bool = True, progress: bool = True,
                     make_record: Callable[..., dict[str, Any]] | None = None
                     ) -> dict[str, Any]:
    """Simulates, renders and writes the dataset of `config` into `out_dir` as shards.

    Each shard is written atomically (temporary file, fsync, rename) and only then recorded,
    with its size and sha256, in `manifest.json` (also replaced atomically). With `resume`, the
    shards already recorded and verifying are skipped, so an interrupted run continues where it
    stopped; a shard that is missing, partial or corrupt is redone.

    Args:
      config: the run's Config; the dataset identity (sim, render, data generation fields, see
        `shards.dataset_identity`) is stored and checked.
      out_dir: the dataset directory (created if needed).
      preview: also write `preview.png` (a grid) and `preview.gif` of the first train shard.
      resume: keep complete shards of a previous run (False: regenerate every shard).
      progress: show a tqdm bar (trajectories, frames/s).
      make_record: `(key, config, n) -> record` override of the sim + render chunk program
        (default `device.record_chunk_jit`); for tests.
    Returns:
      the manifest dict (as written to `manifest.json`).
    Raises:
      ManifestMismatchError: if `out_dir` holds a dataset with another configuration.
      ValueError: if every trajectory of the training split is flagged by the sim.
    """
    if not isinstance(config, Config):
        raise TypeError(f"config: expected a contactjax.config.Config, got "
                        f"{type(config).__name__}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = _open_manifest(config, out_dir, resume)
    _write_missing_shards(config, out_dir, manifest, make_record or record_chunk_jit, progress)
    manifest.update(manifest_summary(manifest))
    manifest["complete"] = True
    sh.save_manifest(out_dir, manifest)
    _warn(manifest)
    if preview:
        ds = sh.DiskDataset(out_dir, config, "train")
        manifest["preview"] = write_preview(ds.read(0), out_dir, config)
        sh.save_manifest(out_dir, manifest)
    return manifest


def _open_manifest(config: Config, out_dir: Path, resume: bool) -> dict[str, Any]:
    """A new manifest, saved, holding (with `resume`) the old one's shards that verify.

    Raises:
      ManifestMismatchError: if `out_dir` holds a dataset with another configuration.
    """
    old = sh.load_manifest(out_dir)
    if old is not None:
        sh.check_identity(old, config, out_dir / sh.MANIFEST)
    manifest = _new_manifest(config)
    if old is not None and resume:
        kept = {name: e for name, e in old.get("shards", {}).items() if _entry_ok(out_dir, e)}
        manifest["shards"] = kept
        manifest["fields"] = old.get("fields", {})
        manifest["created"] = old.get("created", manifest["created"])
    sh.save_manifest(out_dir, manifest)
    return manifest


def _missing_shards(manifest: dict[str, Any], shard_traj: int) -> list[tuple[str, int, int]]:
    """(split, shard index, trajectories) of every shard the manifest does not hold."""
    todo = []
    for split, p in manifest["splits"].items():
        for c in range(p["n_shards"]):
            if sh.shard_name(split, c) not in manifest["shards"]:
                n = min(shard_traj, p["n_traj"] - c * shard_traj)
                todo.append((split, c, n))
    return todo


def _write_missing_shards(config: Config, out_dir: Path, manifest: dict[str, Any],
                          make: Callable[..., dict[str, Any]], progress: bool) -> None:
    """Makes and writes each missing shard, recording it in the manifest (saved) once written."""
    d = config.data
    keys = dict(zip(("train", "eval"), split_keys(jax.random.key(d.seed)), strict=True))
    todo = _missing_shards(manifest, d.shard_traj)
    bar = _bar(progress, sum(n for *_, n in todo), sum(
        p["n_traj"] for p in manifest["splits"].values()) - sum(n for *_, n in todo))
    t_start = time.perf_counter()
    done_frames = 0
    for split, c, n in todo:
        rec = make(jax.random.fold_in(keys[split], c), config, d.shard_traj)
        rec = {k: np.asarray(v)[:n] for k, v in rec.items()}
        name = sh.shard_name(split, c)
        entry = sh.write_shard(out_dir / name, rec)
        entry.update(split=split, index=c, traj_start=c * d.shard_traj,
                     **shard_stats(rec, d.n_frames))
        manifest["shards"][name] = entry
        manifest["fields"] = {k: {"dtype": str(v.dtype), "shape": [None, *v.shape[1:]]}
                              for k, v in rec.items()}
        sh.save_manifest(out_dir, manifest)
        done_frames += n * d.n_frames
        if bar is not None:
            bar.update(n)
            bar.set_postfix(frames_per_s=f"{done_frames / (time.perf_counter() - t_start):.0f}")
    if bar is not None:
        bar.close()


def _bar(progress: bool, total: int, initial: int):
    if not progress or total == 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total + initial, initial=initial, unit="traj", desc="generate",
                dynamic_ncols=True)


def manifest_summary(manifest: dict[str, Any]) -> dict[str, Any]:
    """Per split: trajectories, kept and excluded ones, the fraction of frames with a visible
    object, and the fraction whose contact label equals the geometric contact (None, "n/a",
    where the dataset has no geometric truth: a recording)."""
    out: dict[str, Any] = {}
    truth = sh.has_contact_truth(manifest)
    for split in manifest["splits"]:
        es = [e for e in manifest["shards"].values() if e["split"] == split]
        n_ok = sum(e["n_ok"] for e in es)
        frames = sum(e["frames"] for e in es)
        agree = [e.get("contact_agree_frames") for e in es]
        known = truth and frames > 0 and all(a is not None for a in agree)
        out[f"{split}_counts"] = {
            "n_traj": sum(e["n_traj"] for e in es), "n_ok": n_ok,
            "n_excluded": sum(e["n_excluded"] for e in es),
            "visible_fraction": (sum(e["visible_frames"] for e in es) / frames) if frames
            else 0.0,
            "contact_agreement": sum(agree) / frames if known else None}
    return out


def _warn(manifest: dict[str, Any]) -> None:
    train = manifest["train_counts"]
    for split in manifest["splits"]:
        c = manifest[f"{split}_counts"]
        if c["n_excluded"]:
            warnings.warn(f"generate_dataset: {c['n_excluded']} of {c['n_traj']} {split} "
                          f"trajectories are flagged by the sim (status != 0, e.g. diverged) "
                          f"and will be excluded by the reader", UserWarning, stacklevel=3)
    if train["n_traj"] and train["n_ok"] == 0:
        raise ValueError(f"generate_dataset: all {train['n_traj']} training trajectories are "
                         f"flagged by the sim (diverged); check SimConfig")
    if train["n_ok"] and train["visible_fraction"] < VISIBLE_WARN_BELOW:
        warnings.warn(f"generate_dataset: an object is visible in only "
                      f"{train['visible_fraction']:.1%} of the training frames; check the "
                      f"camera pose and field of view", UserWarning, stacklevel=3)


__all__ = ["generate_dataset", "manifest_summary", "plan", "shard_stats"]
