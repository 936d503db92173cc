"""Atomic, checksummed save/load of a pytree of arrays plus JSON metadata.

File layout (format version 1, all integers little-endian):

    b"CJXTREE\\0"                8-byte magic
    uint32 format_version
    uint64 header_nbytes
    header                       UTF-8 JSON: {"format_version", "metadata", "leaves": [
                                   {"path", "keys", "dtype", "shape", "offset", "nbytes"}, ...],
                                   "payload_nbytes"}
    payload                      the leaves' raw C-order bytes, one after another
    sha256                       32 bytes: SHA-256 of everything above

Writes are atomic: the bytes go to a temporary file in the same directory, which is fsync'ed,
renamed over the target (`os.replace`) and the directory fsync'ed, so a crash or an exception
midway leaves the previous file intact. Dtypes are kept bit-exactly (bfloat16, uint32, bool,
float64 ...): leaves come back as numpy arrays with the saved dtype; `jax.device_put` them.

Typed PRNG keys (`jax.random.key`) are not arrays of bytes; store `jax.random.key_data(key)`
(uint32) and rebuild with `jax.random.wrap_key_data(data)`. Saving a typed key raises TypeError.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import sys
from pathlib import Path
from typing import Any, BinaryIO

import jax
import numpy as np

from contactjax._files import atomic_open
from contactjax._types import PyTree

MAGIC = b"CJXTREE\0"
FORMAT_VERSION = 1
_PREFIX = struct.Struct("<8sIQ")
_DIGEST = 32


class CheckpointError(ValueError):
    """A checkpoint file is truncated, corrupted, of an unknown format, or does not match."""


# ---------------------------------------------------------------------------- encoding


def _key_entry(entry: Any) -> list:
    ku = jax.tree_util
    if isinstance(entry, ku.DictKey):
        if not isinstance(entry.key, str | int) or isinstance(entry.key, bool):
            raise TypeError(f"save: dict keys must be str or int, got {entry.key!r}")
        return ["key", entry.key]
    if isinstance(entry, ku.SequenceKey):
        return ["idx", entry.idx]
    if isinstance(entry, ku.GetAttrKey):
        return ["attr", entry.name]
    if isinstance(entry, ku.FlattenedIndexKey):
        return ["idx", entry.key]
    raise TypeError(f"save: unsupported pytree key {entry!r}")


def _leaf_array(path: str, leaf: Any) -> np.ndarray:
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        raise TypeError(f"save: leaf {path} is a typed PRNG key; store "
                        f"jax.random.key_data(key) instead")
    arr = np.asarray(jax.device_get(leaf))
    if arr.dtype.kind in "OUSMm":  # objects, strings, dates: not numeric arrays
        raise TypeError(f"save: leaf {path} is not an array (got {type(leaf).__name__})")
    return arr  # tobytes() below writes C order whatever the strides


def _encode(tree: PyTree, metadata: dict[str, Any] | None) -> list[bytes]:
    if sys.byteorder != "little":  # pragma: no cover - every supported host is little-endian
        raise RuntimeError("save: big-endian hosts are not supported")
    leaves_with_path, _ = jax.tree_util.tree_flatten_with_path(tree)
    entries, chunks, offset = [], [], 0
    for keypath, leaf in leaves_with_path:
        path = jax.tree_util.keystr(keypath)
        arr = _leaf_array(path, leaf)
        data = arr.tobytes()
        entries.append({"path": path, "keys": [_key_entry(k) for k in keypath],
                        "dtype": arr.dtype.name, "shape": list(arr.shape),
                        "offset": offset, "nbytes": len(data)})
        chunks.append(data)
        offset += len(data)
    try:
        header = json.dumps({"format_version": FORMAT_VERSION, "metadata": metadata or {},
                             "leaves": entries, "payload_nbytes": offset},
                            allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise TypeError(f"save: metadata must be JSON-serialisable (finite numbers, str keys): "
                        f"{e}") from e
    prefix = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(header))
    digest = hashlib.sha256(prefix)
    digest.update(header)
    for c in chunks:
        digest.update(c)
    return [prefix, header, *chunks, digest.digest()]


def _write_all(f: BinaryIO, chunks: list[bytes]) -> None:
    """Writes the chunks in order (a seam for the failure-midway test)."""
    for c in chunks:
        f.write(c)


def save(path: str | os.PathLike, tree: PyTree, metadata: dict[str, Any] | None = None) -> Path:
    """Atomically writes `tree` (any pytree of arrays / numbers) and JSON `metadata` to `path`.

    The parent directory is created if missing. Returns the path written.

    Raises:
        TypeError: a leaf is not an array (or is a typed PRNG key), a dict key is not str/int,
            or metadata is not JSON-serialisable.
        OSError: the write failed (the previous file at `path`, if any, is untouched).
    """
    path = Path(path)
    if metadata is not None and not isinstance(metadata, dict):
        raise TypeError(f"save: metadata must be a dict, got {type(metadata).__name__}")
    chunks = _encode(tree, metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as f:
        _write_all(f, chunks)
    return path


# ---------------------------------------------------------------------------- decoding


def _read(path: Path) -> tuple[dict[str, Any], memoryview]:
    """Verifies the file and returns (header, payload)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise
    if len(raw) < _PREFIX.size + _DIGEST:
        raise CheckpointError(f"{path}: truncated ({len(raw)} bytes) or not a checkpoint")
    magic, version, header_nbytes = _PREFIX.unpack_from(raw)
    if magic != MAGIC:
        raise CheckpointError(f"{path}: not a contactjax checkpoint (bad magic {magic!r})")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version} unsupported "
                              f"(this reader knows {FORMAT_VERSION})")
    body, digest = raw[:-_DIGEST], raw[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (file truncated or corrupted)")
    start = _PREFIX.size + header_nbytes
    if start > len(body):
        raise CheckpointError(f"{path}: header length {header_nbytes} exceeds the file")
    try:
        header = json.loads(body[_PREFIX.size:start].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable header ({e})") from e
    payload = memoryview(body)[start:]
    if header.get("payload_nbytes") != len(payload):
        raise CheckpointError(f"{path}: payload is {len(payload)} bytes, header says "
                              f"{header.get('payload_nbytes')}")
    return header, payload


def _leaf_from(path: Path, entry: dict[str, Any], payload: memoryview) -> np.ndarray:
    try:
        dtype = np.dtype(jax.numpy.dtype(entry["dtype"]))
    except TypeError as e:
        raise CheckpointError(f"{path}: leaf {entry['path']} has unknown dtype "
                              f"{entry['dtype']!r}") from e
    shape = tuple(entry["shape"])
    lo, n = entry["offset"], entry["nbytes"]
    if n != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize or lo + n > len(payload):
        raise CheckpointError(f"{path}: leaf {entry['path']} extent inconsistent with its "
                              f"shape {shape} and dtype {dtype}")
    return np.frombuffer(payload[lo:lo + n], dtype=dtype).reshape(shape).copy()


def _rebuild(entries: list[dict[str, Any]], leaves: list[np.ndarray]) -> PyTree:
    """Nested dicts / lists from the saved key paths (no template)."""
    if len(entries) == 1 and not entries[0]["keys"]:
        return leaves[0]
    root: dict = {}
    for entry, leaf in zip(entries, leaves, strict=True):
        node = root
        keys = [tuple(k) for k in entry["keys"]]
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = leaf

    def convert(node: Any) -> Any:
        if not isinstance(node, dict):
            return node
        if node and all(kind == "idx" for kind, _ in node):
            return [convert(node[k]) for k in sorted(node, key=lambda k: k[1])]
        return {value: convert(child) for (_, value), child in node.items()}

    return convert(root)


def load(path: str | os.PathLike, template: PyTree | None = None) -> tuple[PyTree, dict]:
    """Reads a checkpoint written by `save`; returns (tree, metadata).

    Args:
        path: the file.
        template: optional pytree with the expected structure (arrays or
            `jax.ShapeDtypeStruct` leaves). With it, the result has the template's exact
            structure (NamedTuples, dataclasses) and every leaf's path, shape and dtype is
            checked. Without it, dict keys and attribute names become dicts and sequence
            indices become lists; empty subtrees and None are not restored.

    Returns:
        (tree with numpy-array leaves of the saved dtypes, metadata dict).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError (a ValueError): the file is truncated, corrupted or of another format
            (message starts with the file name), or it does not match the template (message
            names the first mismatching leaf path).
    """
    path = Path(path)
    header, payload = _read(path)
    entries = header["leaves"]
    if template is None:
        leaves = [_leaf_from(path, e, payload) for e in entries]
        return _rebuild(entries, leaves), header["metadata"]
    tpl, treedef = jax.tree_util.tree_flatten_with_path(template)
    tpaths = [jax.tree_util.keystr(k) for k, _ in tpl]
    fpaths = [e["path"] for e in entries]
    for i in range(max(len(tpaths), len(fpaths))):
        tp = tpaths[i] if i < len(tpaths) else None
        fp = fpaths[i] if i < len(fpaths) else None
        if tp != fp:
            if fp is None or (tp is not None and tp not in fpaths):
                raise CheckpointError(f"{path}: template leaf {tp} is missing from the file")
            raise CheckpointError(f"{path}: file leaf {fp} is not in the template "
                                  f"(template has {tp} here)")
    leaves = []
    for (_, t), e in zip(tpl, entries, strict=True):
        t_shape = tuple(np.shape(t))
        t_dtype = np.dtype(jax.numpy.dtype(t.dtype)) if hasattr(t, "dtype") \
            else np.asarray(t).dtype
        if tuple(e["shape"]) != t_shape:
            raise CheckpointError(f"{path}: leaf {e['path']} has shape {tuple(e['shape'])}, "
                                  f"template expects {t_shape}")
        if e["dtype"] != t_dtype.name:
            raise CheckpointError(f"{path}: leaf {e['path']} has dtype {e['dtype']}, "
                                  f"template expects {t_dtype.name}")
        leaves.append(_leaf_from(path, e, payload))
    return jax.tree_util.tree_unflatten(treedef, leaves), header["metadata"]


def load_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a checkpoint (the whole file is verified).

    Raises:
        FileNotFoundError, CheckpointError: as `load`.
    """
    path = Path(path)
    header, _ = _read(path)
    return header["metadata"]
