"""On-disk trajectories: npz chunks plus a manifest.json (config, versions, shapes, dtypes).

Layout of an output directory:
  manifest.json        {"format", "config", "versions", "n_traj", "n_frames", "fields",
                        "chunks": [{"file", "n_traj", "sha256"}], "summary", "status_flags",
                        "contact_fraction" (label), "contact_true_fraction" (MJX contacts)}
  traj_00000.npz ...   one file per chunk; every Trajectories field with its leading N axis
                       (`time` is [T] in every chunk), plus any extra per-trajectory arrays
Extra arrays (e.g. images added by contactjax.data) go into the same chunks via `extra=` and are
listed in the manifest's "fields" like the simulator's. Files are written atomically (temporary
name, then rename), the manifest last, so a directory with a manifest is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from contactjax.sim.rollout import STATUS_FLAGS, Trajectories

FORMAT = "contactjax.sim/1"
MANIFEST = "manifest.json"


def _versions() -> dict[str, str]:
    import jax
    import mujoco

    import contactjax

    return {"python": platform.python_version(), "jax": jax.__version__,
            "mujoco": mujoco.__version__, "numpy": np.__version__,
            "contactjax": getattr(contactjax, "__version__", "0.1.0")}


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class TrajectoryWriter:
    """Writes Trajectories chunk by chunk into `out_dir`, then the manifest on `close()`.

    Args:
      out_dir: output directory (created; must not hold a manifest unless overwrite=True).
      config: the full Config (or any object with `to_json()`) recorded in the manifest.
      overwrite: replace an existing dataset's files.

    Raises:
      ValueError: out_dir exists and holds a dataset, and overwrite is False; or is a file.
    """

    def __init__(self, out_dir: str | Path, config: Any, *, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ValueError(f"out: {str(self.out_dir)!r} exists and is not a directory")
        if (self.out_dir / MANIFEST).exists() and not overwrite:
            raise ValueError(f"out: {str(self.out_dir)!r} already holds a dataset "
                             f"({MANIFEST}); pass overwrite to replace it")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if overwrite:
            for old in self.out_dir.glob("traj_*.npz"):
                old.unlink()
            (self.out_dir / MANIFEST).unlink(missing_ok=True)
        self.config = config
        self.chunks: list[dict[str, Any]] = []
        self.fields: dict[str, dict[str, Any]] | None = None
        self.n_traj = 0
        self.n_frames: int | None = None
        self._status: list[np.ndarray] = []
        self._contact: list[np.ndarray] = []
        self._contact_true: list[np.ndarray] = []

    def write(self, traj: Trajectories, extra: dict[str, np.ndarray] | None = None) -> Path:
        """Writes one chunk; `extra` arrays must have the chunk's N as leading axis."""
        arrays = {k: np.asarray(v) for k, v in traj._asdict().items()}
        n = arrays["qpos"].shape[0]
        for k, v in (extra or {}).items():
            if k in arrays:
                raise ValueError(f"extra: {k!r} clashes with a Trajectories field")
            v = np.asarray(v)
            if v.ndim == 0 or v.shape[0] != n:
                raise ValueError(f"extra[{k!r}]: expected leading axis {n}, got shape {v.shape}")
            arrays[k] = v
        fields = {k: {"shape": list(v.shape if k == "time" else v.shape[1:]),
                      "dtype": str(v.dtype), "per_trajectory": k != "time"}
                  for k, v in arrays.items()}
        if self.fields is None:
            self.fields = fields
            self.n_frames = int(arrays["time"].shape[0])
        elif fields != self.fields:
            raise ValueError("write: chunk fields/shapes differ from the first chunk's")
        path = self.out_dir / f"traj_{len(self.chunks):05d}.npz"
        def save(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

        _atomic_write(path, save)
        self.chunks.append({"file": path.name, "n_traj": int(n), "sha256": _sha256(path)})
        self.n_traj += int(n)
        self._status.append(arrays["status"])
        self._contact.append(arrays["contact"])
        self._contact_true.append(arrays["contact_true"])
        return path

    def close(self, **info: Any) -> Path:
        """Writes manifest.json (extra `info` keys are stored too) and returns its path."""
        if not self.chunks:
            raise ValueError("close: no chunk was written")
        status = np.concatenate(self._status)
        summary = {"total": int(status.size), "ok": int((status == 0).sum())}
        summary.update({k: int(((status & b) != 0).sum()) for k, b in STATUS_FLAGS.items()})
        manifest = {
            "format": FORMAT,
            "config": json.loads(self.config.to_json()),
            "versions": _versions(),
            "n_traj": self.n_traj,
            "n_frames": self.n_frames,
            "fields": self.fields,
            "chunks": self.chunks,
            "summary": summary,
            "status_flags": dict(STATUS_FLAGS),
            "contact_fraction": float(np.concatenate(self._contact).mean()),
            "contact_true_fraction": float(np.concatenate(self._contact_true).mean()),
            **info,
        }
        path = self.out_dir / MANIFEST
        _atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(manifest, indent=2)))
        return path


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The manifest of a dataset directory.

    Raises:
      ValueError: no manifest, or an unknown format.
    """
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise ValueError(f"{str(out_dir)!r} holds no {MANIFEST}: not a contactjax dataset")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def read_trajectories(out_dir: str | Path, *, verify: bool = True) -> Trajectories:
    """Loads every chunk of a dataset into one Trajectories (numpy arrays).

    Raises:
      ValueError: missing manifest or chunk, or a checksum mismatch when verify=True.
    """
    out_dir = Path(out_dir)
    manifest = read_manifest(out_dir)
    parts: dict[str, list[np.ndarray]] = {f: [] for f in Trajectories._fields}
    time = None
    for c in manifest["chunks"]:
        path = out_dir / c["file"]
        if not path.is_file():
            raise ValueError(f"{path}: chunk listed in the manifest is missing")
        if verify and _sha256(path) != c["sha256"]:
            raise ValueError(f"{path}: checksum mismatch (file changed after writing)")
        with np.load(path) as z:
            time = z["time"]
            for f in Trajectories._fields:
                if f != "time":
                    parts[f].append(z[f])
    out = {f: np.concatenate(v) for f, v in parts.items() if f != "time"}
    return Trajectories(time=time, **out)
