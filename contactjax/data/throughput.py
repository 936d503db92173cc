"""Benchmark hook: end-to-end labelled windows per second (sim + render + window sampling).

`measure_throughput(config)` times, on the default device, with compile timed apart
(`.lower().compile()`), warm-up and the median of repeats:
  - the chunk program (MJX rollout + rasterizer + labels + compaction) for
    `DataConfig.shard_traj` trajectories of `n_frames` frames: trajectories/s and frames/s;
  - `sample_batch` on the resulting pool (gather + float32 conversion): windows/s;
  - end to end: the distinct labelled windows one chunk holds (usable trajectories x valid
    starts) divided by the time to make the chunk plus the time to sample that many windows.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import jax

from contactjax.config import Config
from contactjax.data.device import chunk_keys, record_chunk_jit
from contactjax.data.shards import pool_from_record
from contactjax.data.windows import pool_counts, sample_batch, start_range


def _median_time(fn: Callable[[], Any], repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure_throughput(config: Config, *, repeats: int = 3, warmup: int = 1,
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


__all__ = ["measure_throughput"]
