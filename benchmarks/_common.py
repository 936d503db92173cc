"""Shared benchmark plumbing: timing, environment facts, the table and the JSON file.

Every `benchmarks/bench_*.py` script exposes `main(argv=None) -> dict` and a command line
`python benchmarks/bench_X.py [--size small|full] [--out FILE]`; the dict it returns (and writes)
has the schema of `report()`: {"benchmark", "env", "rows": [{column: value}], "notes"}.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def parser(description: str) -> argparse.ArgumentParser:
    """The common command line of every benchmark script."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--size", choices=("small", "full"), default=None,
                   help="problem sizes: small (CPU, seconds) or full (the issue's sizes); "
                        "default: full on GPU, small on CPU")
    p.add_argument("--out", type=Path, default=None, help="write the JSON report here")
    return p


def _t_of_meshes() -> Any:
    """The T of `config.SHAPES` with its two boxes as convex mesh parts (8 vertices each, files
    in the temporary directory) at the fixed size 0.04 m: what MJX's mesh collisions cost."""
    import tempfile

    import trimesh

    from contactjax.config import SHAPES, ObjectConfig, PartConfig

    folder = Path(tempfile.gettempdir()) / "contactjax-bench-t-mesh"
    folder.mkdir(exist_ok=True)
    parts = []
    for k, p in enumerate(SHAPES["T"]):
        path = folder / f"t_part{k}.stl"
        trimesh.creation.box(extents=[2 * x for x in p.size]).export(path)
        parts.append(PartConfig("mesh", pos=p.pos, mesh_file=str(path)))
    return ObjectConfig(kind="compound", parts=tuple(parts), size_range=(0.04, 0.04))


def object_configs(text: str) -> dict[str, Any]:
    """{name: ObjectConfig} of `--objects`, comma-separated names: "box" (SimConfig's default
    object), "sphere", "capsule", a compound shape of `config.SHAPES` ("T", "L"), or "T-mesh"
    (the T made of two convex mesh parts).

    Raises:
      ValueError: an unknown name, or none.
    """
    from contactjax.config import SHAPES, ObjectConfig

    known = {"box": ObjectConfig, "sphere": lambda: ObjectConfig(kind="sphere"),
             "capsule": lambda: ObjectConfig(kind="capsule"), "T-mesh": _t_of_meshes,
             **{k: (lambda k=k: ObjectConfig(kind="compound", shape=k)) for k in SHAPES}}
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise ValueError(f"--objects {text!r}: expected comma-separated names from "
                         f"{sorted(known)}")
    return {n: known[n]() for n in names}


def resolve_size(size: str | None) -> str:
    """'full' on an accelerator, 'small' on CPU, unless asked."""
    if size is not None:
        return size
    import jax

    return "small" if jax.default_backend() == "cpu" else "full"


def env() -> dict[str, Any]:
    """Device and versions, printed with every table."""
    import jax

    info: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d"),
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host_cpus": _cpu_count(),
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a dependency
        pass
    return info


def _cpu_count() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


def block(x: Any) -> Any:
    """Waits for every array in a pytree."""
    import jax

    return jax.block_until_ready(x)


def time_fn(fn: Callable[[], Any], *, repeats: int = 10, warmup: int = 2,
            min_time: float = 0.0) -> dict[str, float]:
    """Median wall time of `fn()` (which must block), after warm-up calls.

    Repeats at least `repeats` times and until `min_time` seconds have been spent.
    """
    for _ in range(warmup):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "n": len(times)}


def time_interleaved(fns: dict[str, Callable[[], Any]], *, repeats: int = 10, warmup: int = 1,
                     min_time: float = 0.0) -> dict[str, dict[str, float]]:
    """`time_fn` for several functions called in turn (a, b, a, b, ...), so that a change in
    the machine's load during the run falls on all of them alike; each `fn()` must block."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    start = time.perf_counter()
    while len(next(iter(times.values()))) < repeats or time.perf_counter() - start < min_time:
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: {"median_s": statistics.median(v), "min_s": min(v), "n": len(v)}
            for k, v in times.items()}


def compile_time(jitted: Callable, *args: Any, **kwargs: Any) -> tuple[Callable, float]:
    """Lowers and compiles `jitted` for these arguments; returns (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args, **kwargs).compile()
    return compiled, time.perf_counter() - t0


def peak_memory_bytes() -> int | None:
    """Peak device memory in bytes where the backend reports it (GPU), else None."""
    import jax

    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None
    return int(stats.get("peak_bytes_in_use", 0)) or None


def fmt(v: Any) -> str:
    if isinstance(v, float):
        if v == 0 or not math.isfinite(v):
            return str(v)
        a = abs(v)
        if a >= 1e5 or a < 1e-3:
            return f"{v:.3g}"
        return f"{v:.4g}"
    return str(v)


def table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A plain-text table of dict rows."""
    if not rows:
        return "(no rows)"
    cols = list(columns) if columns else list(dict.fromkeys(k for r in rows for k in r))
    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join([line, sep, *body])


def report(name: str, rows: list[dict[str, Any]], out: Path | None, *,
           notes: Sequence[str] = (), columns: Sequence[str] | None = None,
           extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Prints the table with the environment line and writes the JSON report if asked;
    `extra` adds entries to the JSON (not printed), e.g. the full measurements behind the rows."""
    result = {"benchmark": name, "env": env(), "rows": rows, "notes": list(notes),
              **(extra or {})}
    e = result["env"]
    print(f"\n== {name} | {e['device']} ({e['backend']}, {e['n_devices']} dev) | jax {e['jax']}"
          f"{' | mujoco ' + e['mujoco'] if 'mujoco' in e else ''} | {e['date']}")
    print(table(rows, columns))
    for n in notes:
        print(f"  note: {n}")
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2, default=str))
    return result
