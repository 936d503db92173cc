"""On-disk shards: atomic writes, a manifest with checksums, a verifying reader.

A dataset directory holds `manifest.json` and shards `{split}_{index:05d}.npz` (numpy's
uncompressed zip of .npy arrays, one array per field of a trajectory record, leading axis the
shard's trajectories). A shard is written to a temporary file, fsynced and renamed into place,
and only then recorded in the manifest (itself replaced atomically), so a shard listed in the
manifest is complete; any other file is ignored by the reader and redone by a resumed run.

The reader verifies each shard's size and sha256 against the manifest before using it and raises
`CorruptShardError` (a ValueError) naming the file otherwise; nothing is skipped silently.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from contactjax._files import atomic_open, atomic_write_bytes
from contactjax.config import Config, DataConfig, SimConfig, from_dict, to_dict
from contactjax.data.windows import RGB_SCALE, Batch, Pool, all_windows, frame_offsets, start_range

FORMAT = "contactjax-shards"
# 2: the F/T sensor's readings ("ft"), contact_true marked unknown where no simulator gave it,
# the camera in the manifest (version 1 datasets: regenerate them)
FORMAT_VERSION = 2
MANIFEST = "manifest.json"
SPLITS = ("train", "eval")
# contact_true where no simulator gave the geometric contact (a user's recording)
CONTACT_UNKNOWN = 255
# The manifest's "contact_truth": where contact_true comes from.
TRUTH_SIMULATOR, TRUTH_ABSENT = "simulator", "absent"

# Per-trajectory record fields and their stored dtypes; the leading axes are [n, T].
RECORD_DTYPES: dict[str, str] = {
    "rgb": "uint8",  # [n, T, H, W, 3]
    "depth": "float16",  # [n, T, H, W] metres
    "mask_m": "uint8",  # [n, T, H, W] in {0, 1}
    "mask_e": "uint8",
    "flow_m": "float16",  # [n, T, H, W, 2] pixels per frame interval
    "flow_e": "float16",
    "contact": "uint8",  # [n, T] the label (an F/T threshold rule: simulator or perception)
    # [n, T] geometric finger-object contact from the simulator; CONTACT_UNKNOWN where there is
    # none (a recording: manifest "contact_truth" is TRUTH_ABSENT)
    "contact_true": "uint8",
    "ft": "float32",  # [n, T, 6] finger F/T sensor: force (N), torque (N m), its site frame
    "visible": "uint8",  # [n, T] an object is visible in the frame
    "ctrl": "float32",  # [n, T, 5] held on [t, t + 1)
    "time": "float32",  # [n, T] seconds
    "qpos": "float32",  # [n, T, nq]
    "qvel": "float32",  # [n, T, nv]
    "xpos": "float32",  # [n, T, nbody, 3]
    "xquat": "float32",  # [n, T, nbody, 4]
    "status": "int32",  # [n] sim status flags, 0 = fine
}


class CorruptShardError(ValueError):
    """A shard is missing, truncated or does not match its checksum."""


class ManifestMismatchError(ValueError):
    """A dataset directory holds a dataset made with another configuration."""


# ---------------------------------------------------------------------------- identity


def dataset_identity(config: Config) -> dict[str, Any]:
    """The part of a Config that determines the stored data (sim, render, data generation).

    Window sizes (K, H, stride), batch size, the channels fed to the model and the renderer's
    memory chunk do not change what is stored, so a dataset serves any of them.
    """
    render = to_dict(config.render)
    render.pop("chunk")
    render.pop("channels")
    data = to_dict(config.data)
    ident = {"sim": to_dict(config.sim), "render": render,
             "data": {k: data[k] for k in ("n_traj", "n_frames", "shard_traj", "eval_traj",
                                           "seed")}}
    return json.loads(json.dumps(ident))  # tuples -> lists, as read back from JSON


def check_identity(manifest: Mapping[str, Any], config: Config, where: Path) -> None:
    """Raises ManifestMismatchError if `manifest` was made with a different dataset identity."""
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ManifestMismatchError(
            f"{where}: not a {FORMAT} v{FORMAT_VERSION} manifest (format="
            f"{manifest.get('format')!r}, version={manifest.get('format_version')!r}); a "
            f"dataset of another version is generated or labelled again, into a new directory")
    want = dataset_identity(config)
    have = _with_defaults(manifest.get("identity"))
    if have != want:
        diffs = _diff(have if isinstance(have, Mapping) else {}, want)
        raise ManifestMismatchError(
            f"{where}: the dataset there was generated with a different configuration; "
            f"differences (stored vs requested): {'; '.join(diffs[:8])}"
            f"{' ...' if len(diffs) > 8 else ''}. Use another directory (datasets are not mixed)")


def _with_defaults(identity: Any) -> Any:
    """A stored identity with the sim fields it predates at their defaults (an object config
    written before `ObjectConfig.shape` existed is a single-geom object, as today's default)."""
    if not (isinstance(identity, Mapping) and isinstance(identity.get("sim"), Mapping)):
        return identity
    try:
        sim = to_dict(from_dict(SimConfig, identity["sim"]))
    except (ValueError, TypeError, KeyError):
        return identity  # not a SimConfig: reported as a difference below
    return json.loads(json.dumps({**identity, "sim": sim}))


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} vs {b!r}"]


# ---------------------------------------------------------------------------- contact truth


def has_contact_truth(manifest: Mapping[str, Any]) -> bool:
    """Whether a dataset's contact_true holds the simulator's geometric contact (False for a
    recording's labels, whose contact_true is CONTACT_UNKNOWN)."""
    return manifest.get("contact_truth") == TRUTH_SIMULATOR


def contact_agreement(contact: Any, contact_true: Any) -> tuple[int, int] | None:
    """(frames where the label equals the geometric contact, frames), or None where the truth
    is unknown: a metric against truth is not reported for a dataset without it.

    Args:
      contact, contact_true: [...] uint8 or bool (contact_true may hold CONTACT_UNKNOWN).
    """
    truth = np.asarray(contact_true)
    if truth.size and np.any(truth == CONTACT_UNKNOWN):
        return None
    return int((np.asarray(contact).astype(bool) == truth.astype(bool)).sum()), int(truth.size)


# ---------------------------------------------------------------------------- atomic files


def shard_name(split: str, index: int) -> str:
    return f"{split}_{index:05d}.npz"


def _check_fields(record: Mapping[str, Any]) -> None:
    missing = set(RECORD_DTYPES) - set(record)
    unknown = set(record) - set(RECORD_DTYPES)
    if missing or unknown:
        raise ValueError(f"record: missing fields {sorted(missing)}, unknown fields "
                         f"{sorted(unknown)}; expected {sorted(RECORD_DTYPES)}")


def _write_npz(f: Any, record: Mapping[str, np.ndarray]) -> None:
    # Like np.savez, but with a fixed timestamp so that equal data give equal bytes (and
    # checksums) whenever the shard is written.
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for k in sorted(RECORD_DTYPES):
            arr = np.ascontiguousarray(np.asarray(record[k]).astype(RECORD_DTYPES[k],
                                                                     copy=False))
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with z.open(info, "w", force_zip64=True) as g:
                np.lib.format.write_array(g, arr, allow_pickle=False)


def encode_shard(record: Mapping[str, np.ndarray]) -> bytes:
    """The .npz bytes of a trajectory record, fields cast to their stored dtypes.

    Raises:
      ValueError: if a field is missing or unknown.
    """
    _check_fields(record)
    buf = io.BytesIO()
    _write_npz(buf, record)
    return buf.getvalue()


def _sha256_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 24):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def write_shard(path: Path, record: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Writes one shard atomically: a temporary file, fsync, rename, fsync of the directory.

    The checksum is computed from the bytes read back from the temporary file, so it describes
    what is on disk. Streams to the file (no in-memory copy of the shard).

    Returns:
      its manifest entry {"file", "bytes", "sha256", "n_traj"}.
    Raises:
      ValueError: if a field is missing or unknown.
    """
    _check_fields(record)
    path = Path(path)
    with atomic_open(path) as f:
        _write_npz(f, record)
        f.flush()
        digest, nbytes = _sha256_file(Path(f.name))
    return {"file": path.name, "bytes": nbytes, "sha256": digest,
            "n_traj": int(np.asarray(record["status"]).shape[0])}


def read_shard(path: Path, entry: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Reads and verifies one shard against its manifest entry (size, then sha256).

    Raises:
      CorruptShardError: naming the file, if it is missing, has the wrong size or checksum,
        or cannot be decoded.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise CorruptShardError(f"shard {path}: {size} bytes but the manifest records "
                                    f"{entry['bytes']} (truncated or overwritten)")
        digest, _ = _sha256_file(path)
    except OSError as e:
        raise CorruptShardError(f"shard {path}: cannot be read ({e})") from e
    if digest != entry["sha256"]:
        raise CorruptShardError(f"shard {path}: sha256 {digest} does not match the manifest's "
                                f"{entry['sha256']} (corrupted)")
    try:
        with np.load(path, allow_pickle=False) as z:
            rec = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, KeyError) as e:
        raise CorruptShardError(f"shard {path}: cannot be decoded ({e})") from e
    if set(rec) != set(RECORD_DTYPES):
        raise CorruptShardError(f"shard {path}: fields {sorted(rec)}, expected "
                                f"{sorted(RECORD_DTYPES)}")
    return rec


# ---------------------------------------------------------------------------- manifest


def load_manifest(out_dir: Path) -> dict[str, Any] | None:
    """The manifest of `out_dir`, or None if there is none.

    Raises:
      ManifestMismatchError: if the file exists but is not valid JSON.
    """
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ManifestMismatchError(f"{path}: not valid JSON ({e})") from e


def save_manifest(out_dir: Path, manifest: Mapping[str, Any]) -> None:
    atomic_write_bytes(Path(out_dir) / MANIFEST,
                       json.dumps(manifest, indent=2, sort_keys=True).encode())


# ---------------------------------------------------------------------------- reader


def windows_from_record(rec: Mapping[str, np.ndarray], traj: np.ndarray, t0: np.ndarray,
                        data: DataConfig, channels: tuple[str, ...], dt: float) -> Batch:
    """Host numpy windows of one record (an implementation independent of `gather_windows`).

    Args:
      rec: a trajectory record (fields of RECORD_DTYPES), [n, T, ...].
      traj, t0: [B] int, trajectory index within `rec` and window start.
      data, channels, dt: window sizes, frame channels, seconds per frame.
    Returns:
      a Batch of numpy float32 arrays.
    """
    S = data.stride
    fo = frame_offsets(data)
    out: dict[str, list[np.ndarray]] = {k: [] for k in Batch._fields if k != "dt"}
    for n, t in zip(np.asarray(traj).tolist(), np.asarray(t0).tolist(), strict=True):
        f = t + fo
        lab = slice(t, t + data.H * S + 1, S)
        chans = []
        for ch in channels:
            if ch == "rgb":
                chans.append(rec["rgb"][n, f].astype(np.float32) * RGB_SCALE)
            else:
                chans.append(rec["depth"][n, f].astype(np.float32)[..., None])
        out["frames"].append(np.concatenate(chans, axis=-1))
        for k in ("mask_m", "mask_e", "contact"):
            out[k].append(rec[k][n, lab].astype(np.float32))
        for k in ("flow_m", "flow_e"):
            out[k].append(rec[k][n, lab].astype(np.float32) * np.float32(S))
        out["u"].append(rec["ctrl"][n, t:t + data.H * S].astype(np.float32))
    return Batch(**{k: np.stack(v) for k, v in out.items()}, dt=np.float32(dt))


class DiskDataset:
    """A generated dataset directory, opened for reading one split.

    Args:
      out_dir: the directory `generate_dataset` wrote.
      config: the configuration it must have been generated with (its dataset identity, see
        `dataset_identity`); K, H, stride, batch size and channels are taken from it.
      split: "train" or "eval".
    Raises:
      FileNotFoundError: if there is no manifest.
      ManifestMismatchError: if the dataset was made with another configuration.
      ValueError: if the split is unknown or the dataset is incomplete.
    """

    def __init__(self, out_dir: str | Path, config: Config, split: str = "train"):
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is unknown; expected one of {SPLITS}")
        self.out_dir = Path(out_dir)
        manifest = load_manifest(self.out_dir)
        if manifest is None:
            raise FileNotFoundError(f"{self.out_dir / MANIFEST}: no dataset manifest here")
        check_identity(manifest, config, self.out_dir / MANIFEST)
        self.manifest = manifest
        self.config = config
        self.split = split
        plan = manifest["splits"][split]
        entries = {e["index"]: e for e in manifest["shards"].values() if e["split"] == split}
        missing = [i for i in range(plan["n_shards"]) if i not in entries]
        if missing:
            raise ValueError(f"{self.out_dir}: split {split!r} is incomplete: shards {missing} "
                             f"are not in the manifest (resume generate_dataset first)")
        self.entries = [entries[i] for i in range(plan["n_shards"])]
        self.n_traj = int(plan["n_traj"])
        self.dt = float(manifest["dt"])
        self.n_frames = int(manifest["identity"]["data"]["n_frames"])
        start_range(self.n_frames, config.data)

    def read(self, index: int) -> dict[str, np.ndarray]:
        """Shard `index` of this split, verified."""
        e = self.entries[index]
        return read_shard(self.out_dir / e["file"], e)

    def records(self) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """(first trajectory index, record) of every shard, in order, verified."""
        for i, e in enumerate(self.entries):
            yield e["traj_start"], self.read(i)

    def windows(self, traj: np.ndarray, t0: np.ndarray) -> Batch:
        """The windows at global trajectory indices `traj` and starts `t0` (numpy Batch)."""
        traj = np.asarray(traj)
        t0 = np.asarray(t0)
        if traj.ndim != 1 or t0.shape != traj.shape:
            raise ValueError(f"traj, t0: expected two [B] arrays of equal length, got shapes "
                             f"{traj.shape} and {t0.shape}")
        lo, hi = start_range(self.n_frames, self.config.data)
        if traj.size and (traj.min() < 0 or traj.max() >= self.n_traj or t0.min() < lo
                          or t0.max() > hi):
            raise ValueError(f"traj, t0: expected traj in [0, {self.n_traj}) and t0 in "
                             f"[{lo}, {hi}]")
        sh = self.config.data.shard_traj
        shard = traj // sh
        recs = {int(i): self.read(int(i)) for i in np.unique(shard)}
        return self._mixed(recs, shard, traj - shard * sh, t0)

    def batches(self, seed: int = 0, *, epochs: int | None = 1, shards_in_memory: int = 2,
                drop_last: bool = True, to_device: bool = False) -> Iterator[Batch]:
        """Shuffled numpy Batches of `config.data.batch_size` windows.

        Each epoch visits every valid window of the split's non-diverged trajectories once: the
        shard order is shuffled, `shards_in_memory` shards are loaded (and verified) at a time,
        and their windows are shuffled together.

        Args:
          seed: numpy RNG seed of the shuffle.
          epochs: passes over the data; None for endless.
          shards_in_memory: shards mixed in one shuffle buffer.
          drop_last: drop the final short batch of each buffer.
          to_device: yield jax arrays on the default device (`jax.device_put`) instead of numpy.
        Raises:
          CorruptShardError: naming the file, if a shard fails verification.
          ValueError: if every trajectory of the split is flagged by the sim.
        """
        if not isinstance(shards_in_memory, int) or shards_in_memory < 1:
            raise ValueError(f"shards_in_memory={shards_in_memory!r}: expected an int >= 1")
        data = self.config.data
        if sum(e["n_ok"] for e in self.entries) == 0:
            raise ValueError(f"{self.out_dir}: every trajectory of split {self.split!r} is "
                             f"flagged by the sim (diverged); nothing to read")
        rng = np.random.default_rng(seed)
        epoch = 0
        while epochs is None or epoch < epochs:
            epoch += 1
            order = rng.permutation(len(self.entries)).tolist()
            for g in range(0, len(order), shards_in_memory):
                recs = [self.read(i) for i in order[g:g + shards_in_memory]]
                idx = [(j, *all_windows(r["status"] == 0, self.n_frames, data))
                       for j, r in enumerate(recs)]
                src = np.concatenate([np.full(tr.size, j) for j, tr, _ in idx])
                tr = np.concatenate([tr for _, tr, _ in idx])
                t0 = np.concatenate([t for _, _, t in idx])
                perm = rng.permutation(src.size)
                B = data.batch_size
                stop = src.size - (src.size % B if drop_last else 0)
                for b in range(0, stop, B):
                    sel = perm[b:b + B]
                    b = self._mixed(recs, src[sel], tr[sel], t0[sel])
                    yield jax.device_put(b) if to_device else b

    def _mixed(self, recs, src, tr, t0) -> Batch:
        """A Batch whose window b comes from record recs[src[b]], trajectory tr[b], start t0[b]."""
        parts = [(np.flatnonzero(src == j), j) for j in np.unique(src).tolist()]
        built = [(sel, windows_from_record(recs[j], tr[sel], t0[sel], self.config.data,
                                           self.config.render.channels, self.dt))
                 for sel, j in parts]
        out = {}
        for k in Batch._fields[:-1]:
            first = getattr(built[0][1], k)
            arr = np.empty((src.size, *first.shape[1:]), first.dtype)
            for sel, b in built:
                arr[sel] = getattr(b, k)
            out[k] = arr
        return Batch(**out, dt=np.float32(self.dt))

    def to_pool(self) -> Pool:
        """All of this split as a host-numpy `Pool` (move it with `jax.device_put`)."""
        recs = [r for _, r in self.records()]
        cat = {k: np.concatenate([r[k] for r in recs]) for k in RECORD_DTYPES}
        return pool_from_record(cat, self.config.render.channels, self.dt)


def pool_from_record(rec: Mapping[str, Any], channels: tuple[str, ...], dt: float) -> Pool:
    """A Pool of a trajectory record (numpy or jax arrays, compact dtypes)."""
    return Pool(
        rgb=rec["rgb"] if "rgb" in channels else None,
        depth=rec["depth"] if "depth" in channels else None,
        mask_m=rec["mask_m"], mask_e=rec["mask_e"], flow_m=rec["flow_m"], flow_e=rec["flow_e"],
        contact=rec["contact"], ctrl=rec["ctrl"], ok=rec["status"] == 0, status=rec["status"],
        visible=rec["visible"].astype(bool), dt=np.float32(dt), channels=tuple(channels))


def open_dataset(out_dir: str | Path, config: Config, split: str = "train") -> DiskDataset:
    """Opens a generated dataset for reading (see `DiskDataset`)."""
    return DiskDataset(out_dir, config, split)


__all__ = ["CONTACT_UNKNOWN", "CorruptShardError", "DiskDataset", "FORMAT_VERSION",
           "ManifestMismatchError", "RECORD_DTYPES", "TRUTH_ABSENT", "TRUTH_SIMULATOR",
           "check_identity", "contact_agreement", "dataset_identity", "has_contact_truth",
           "load_manifest", "open_dataset",
           "pool_from_record", "read_shard", "save_manifest", "shard_name",
           "windows_from_record", "write_shard"]
