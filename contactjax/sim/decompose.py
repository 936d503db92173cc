"""Convex parts of a mesh: as it is when convex, else a CoACD decomposition or the convex hull.

MJX collides every mesh geom as its convex hull (MJX-NOTES.md), so a non-convex object must be
split into convex parts to keep its concavities (the inside of a T's corner, a mug's handle).
`convex_parts` does it with CoACD (Wei, Liu, Mu, Shi & Mu, "Approximate convex decomposition for
3D meshes with collision-aware concavity and tree search", SIGGRAPH 2022), with the part count
capped, or returns the convex hull when the settings ask for it.

Decompositions take seconds to minutes, so they are cached on disk: one `.npz` per (mesh, settings)
in `$CONTACTJAX_MESH_CACHE` (default `~/.cache/contactjax/meshes`), named by the sha256 of the
mesh's vertices and faces, the settings and CoACD's version. Writes are atomic, and a cache
file that does not read back is recomputed.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from contactjax._files import atomic_write_bytes

EXTRA_HINT = "pip install 'contactjax[mesh]'"
_CACHE_ENV = "CONTACTJAX_MESH_CACHE"
# A part whose hull encloses less than this fraction of the mesh's volume is a sliver that
# CoACD can leave at a cut: dropped, since an MJX mesh geom costs the same whatever its size.
_SLIVER = 1e-4


class MissingExtraError(ImportError, ValueError):
    """An optional dependency is not installed (a ValueError too, so the CLI prints one line)."""


def cache_dir() -> Path:
    """Where decompositions are cached: $CONTACTJAX_MESH_CACHE or ~/.cache/contactjax/meshes."""
    env = os.environ.get(_CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "contactjax" / "meshes"


def _coacd() -> Any:
    try:
        import coacd
    except ImportError as e:
        raise MissingExtraError(f"decomposing a non-convex mesh needs CoACD, which is not "
                                f"installed: {EXTRA_HINT} (or set decomposition.method='hull')",
                                name="coacd") from e
    return coacd


def cache_key(vertices: np.ndarray, faces: np.ndarray, settings: Any, version: str) -> str:
    """sha256 of the mesh (float64 vertices, int64 faces), the settings and the tool's version."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    fields = {k: getattr(settings, k) for k in ("method", "max_parts", "threshold",
                                                "max_part_vertices", "preprocess", "seed")}
    h.update(json.dumps({"settings": fields, "version": version}, sort_keys=True).encode())
    return h.hexdigest()


def _read_cache(path: Path) -> list[tuple[np.ndarray, np.ndarray]] | None:
    try:
        with np.load(path) as z:
            n = int(z["n_parts"])
            return [(z[f"vertices_{k}"], z[f"faces_{k}"]) for k in range(n)]
    except (OSError, KeyError, ValueError):
        return None


def _write_cache(path: Path, parts: list[tuple[np.ndarray, np.ndarray]]) -> None:
    buf = io.BytesIO()
    arrays = {"n_parts": np.array(len(parts))}
    for k, (v, f) in enumerate(parts):
        arrays[f"vertices_{k}"], arrays[f"faces_{k}"] = v, f
    np.savez(buf, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def _hull(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    hull = trimesh.convex.convex_hull(np.asarray(vertices, np.float64))
    return np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64)


def _run_coacd(vertices: np.ndarray, faces: np.ndarray, settings: Any
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    coacd = _coacd()
    coacd.set_log_level("error")
    out = coacd.run_coacd(coacd.Mesh(np.asarray(vertices, np.float64),
                                     np.asarray(faces, np.int32)),
                          threshold=settings.threshold, max_convex_hull=settings.max_parts,
                          preprocess_mode=settings.preprocess, decimate=True,
                          max_ch_vertex=settings.max_part_vertices, seed=settings.seed)
    return [_hull(v) for v, _ in out]


def _clean(parts: list[tuple[np.ndarray, np.ndarray]], mesh_volume: float, index: int,
           settings: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """Drops slivers; checks the cap and that every part is a closed convex solid."""
    import trimesh

    kept = []
    for v, f in parts:
        with np.errstate(invalid="ignore", divide="ignore"):  # a flat part: volume 0 or nan
            volume = trimesh.Trimesh(v, f, process=False).volume
        if volume > _SLIVER * mesh_volume:
            kept.append((v, f))
    if not kept:
        raise ValueError(f"objects[{index}]: the decomposition has no part of positive volume; "
                         "is the mesh closed?")
    if len(kept) > settings.max_parts:
        raise ValueError(f"objects[{index}]: CoACD returned {len(kept)} parts, more than "
                         f"decomposition.max_parts={settings.max_parts}")
    for k, (v, f) in enumerate(kept):
        m = trimesh.Trimesh(v, f, process=False)
        if not (m.is_convex and m.is_watertight and len(f) >= 4):
            raise ValueError(f"objects[{index}]: decomposition part {k} is not a closed convex "
                             "mesh")
    return kept


def convex_parts(mesh: Any, settings: Any, index: int = 0, cache: Path | None = None
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The convex parts of a mesh, each as (vertices [V, 3] float64, faces [F, 3] int64).

    A convex mesh is returned as it is (one part). A non-convex one is decomposed by
    `settings.method`: "coacd" (cached on disk, at most `settings.max_parts` parts, slivers
    dropped), "hull" (its convex hull) or "none" (an error).

    Args:
      mesh: a trimesh.Trimesh.
      settings: a config.DecompositionConfig.
      index: the object's index, for error messages.
      cache: the cache directory (default `cache_dir()`).

    Raises:
      ValueError: method "none" with a non-convex mesh, or a decomposition that fails its checks.
      MissingExtraError (an ImportError and a ValueError): CoACD is needed but not installed.
    """
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if mesh.is_convex:
        return [(vertices, faces)]
    if settings.method == "none":
        raise ValueError(f"objects[{index}]: mesh is not convex (MJX collides a mesh as its "
                         "convex hull); set decomposition.method='coacd' to split it into convex "
                         "parts or 'hull' to use its convex hull")
    if settings.method == "hull":
        return [_hull(vertices)]
    try:
        version = importlib.metadata.version("coacd")
    except importlib.metadata.PackageNotFoundError:
        _coacd()  # raises MissingExtraError
        version = "unknown"  # pragma: no cover - importable but without metadata
    path = (cache or cache_dir()) / f"{cache_key(vertices, faces, settings, version)}.npz"
    parts = _read_cache(path)
    if parts is None:
        parts = _clean(_run_coacd(vertices, faces, settings), abs(float(mesh.volume)), index,
                       settings)
        _write_cache(path, parts)
    return parts


__all__ = ["EXTRA_HINT", "MissingExtraError", "cache_dir", "cache_key", "convex_parts"]
