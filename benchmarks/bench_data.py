"""End-to-end labelled training windows per second: MJX sim + render + labels + window sampling.

Rows (one per size), from `measure_throughput` (timed on the default device, compile apart
via `.lower().compile()`, warm-up, median of repeats):
  chunk      `data.device.record_chunk_jit` for `traj` trajectories x `frames` frames: MJX
             rollout, rasterized RGB-D, masks and analytic flow, compacted to uint8 / float16
             (the program `make_pool` and `generate_dataset` run per chunk / shard);
             traj/s and frames/s, compile timed apart.
  sample     `sample_batch` on that pool (gather + float32 conversion), windows/s.
  end2end    distinct labelled windows of the chunk (usable trajectories x valid starts) /
             (chunk time + time to sample that many windows).

    python benchmarks/bench_data.py [--size small|full] [--out FILE] [--device auto|cpu|gpu]
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C

# (shard_traj, n_frames, image size, K, H, stride, batch)
SIZES = {
    "small": [(4, 20, 32, 3, 8, 1, 16), (4, 20, 64, 3, 8, 1, 16)],
    "full": [(256, 40, 64, 3, 8, 1, 256), (1024, 40, 64, 3, 8, 1, 256),
             (256, 100, 64, 3, 40, 1, 256)],
}
COLUMNS = ["traj", "frames", "hw", "K", "H", "batch", "compile_chunk_s", "chunk_s", "traj_per_s",
           "frames_per_s", "sample_windows_per_s", "windows_per_chunk",
           "end_to_end_windows_per_s", "n_excluded"]


def _config(traj: int, frames: int, hw: int, K: int, H: int, stride: int, batch: int):
    from contactjax.config import Config, DataConfig, RenderConfig

    return Config(data=DataConfig(n_traj=traj, n_frames=frames, K=K, H=H, stride=stride,
                                  batch_size=batch, shard_traj=traj, eval_traj=0),
                  render=RenderConfig(width=hw, height=hw, chunk=min(traj * frames, 16384)))


def _median_time(fn: Callable[[], Any], repeats: int, warmup: int) -> float:
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure_throughput(config: Any, *, repeats: int = 3, warmup: int = 1,
                       sample_repeats: int = 20, seed: int = 0) -> dict[str, Any]:
    """Times data production for `config` on the default JAX device.

    Args:
      config: sizes: DataConfig.shard_traj trajectories per chunk, n_frames, K, H, stride,
        batch_size; RenderConfig width/height/chunk/channels; the SimConfig scene.
      repeats: timed chunk calls (each with a new key); warmup: untimed calls first.
      sample_repeats: timed `sample_batch` calls.
      seed: first key.
    Returns:
      a dict row: sizes, compile seconds (chunk, sample), chunk seconds, traj_per_s,
      frames_per_s, sample_windows_per_s, windows_per_chunk, end_to_end_windows_per_s,
      n_excluded (flagged trajectories in the last chunk).
    Raises:
      TypeError: if config is not a Config.
    """
    import jax

    from contactjax.config import Config
    from contactjax.data.device import chunk_keys, record_chunk_jit
    from contactjax.data.shards import pool_from_record
    from contactjax.data.windows import pool_counts, sample_batch, start_range

    if not isinstance(config, Config):
        raise TypeError(f"config: expected a contactjax.config.Config, got "
                        f"{type(config).__name__}")
    d, r = config.data, config.render
    n = d.shard_traj
    keys = chunk_keys(jax.random.key(seed), repeats + warmup + 1)
    t0 = time.perf_counter()
    chunk = record_chunk_jit.trace(keys[0], config, n).lower().compile()
    compile_chunk = time.perf_counter() - t0
    it = iter(range(1, repeats + warmup + 1))
    t_chunk = _median_time(lambda: chunk(keys[next(it)]), repeats, warmup)

    rec = chunk(keys[0])
    pool = pool_from_record(rec, r.channels, config.sim.frame_dt)
    sampler = jax.jit(sample_batch, static_argnums=2)
    skeys = chunk_keys(jax.random.key(seed + 1), sample_repeats + 2)
    t0 = time.perf_counter()
    sampler_c = sampler.trace(pool, skeys[0], d).lower().compile()
    compile_sample = time.perf_counter() - t0
    it2 = iter(range(sample_repeats + 2))
    t_sample = _median_time(lambda: sampler_c(pool, skeys[next(it2)]), sample_repeats, 2)

    counts = pool_counts(pool)
    lo, hi = start_range(d.n_frames, d)
    per_chunk = counts["n_ok"] * (hi - lo + 1)
    sample_rate = d.batch_size / t_sample
    e2e = per_chunk / (t_chunk + per_chunk / sample_rate) if per_chunk else 0.0
    return {
        "traj": n, "frames": d.n_frames, "hw": f"{r.height}x{r.width}",
        "K": d.K, "H": d.H, "stride": d.stride, "batch": d.batch_size,
        "compile_chunk_s": compile_chunk, "compile_sample_s": compile_sample,
        "chunk_s": t_chunk, "traj_per_s": n / t_chunk, "frames_per_s": n * d.n_frames / t_chunk,
        "sample_windows_per_s": sample_rate, "windows_per_chunk": per_chunk,
        "end_to_end_windows_per_s": e2e, "n_excluded": counts["n_excluded"],
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.add_argument("--repeats", type=int, default=None, help="timed chunk calls (default 3/5)")
    args = p.parse_args(argv)
    import jax

    if args.device != "auto":
        jax.config.update("jax_platforms", args.device if args.device == "cpu" else "cuda")
    size = C.resolve_size(args.size)
    repeats = args.repeats or (3 if size == "small" else 5)
    rows = []
    for s in SIZES[size]:
        row = measure_throughput(_config(*s), repeats=repeats)
        rows.append(row)
        print(C.table([row], COLUMNS), flush=True)
    return C.report("data: sim + render + windows", rows, args.out, columns=COLUMNS, notes=[
        "end_to_end = distinct windows per chunk / (chunk time + time to sample them)",
        "chunk = MJX rollout + rasterizer + labels + uint8/float16 compaction, one jit"])


if __name__ == "__main__":
    main()
