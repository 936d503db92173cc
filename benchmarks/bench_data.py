"""End-to-end labelled training windows per second: MJX sim + render + labels + window sampling.

Rows (one per size), from `contactjax.data.throughput.measure_throughput`:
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

import sys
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


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.add_argument("--repeats", type=int, default=None, help="timed chunk calls (default 3/5)")
    args = p.parse_args(argv)
    import jax

    if args.device != "auto":
        jax.config.update("jax_platforms", args.device if args.device == "cpu" else "cuda")
    from contactjax.data.throughput import measure_throughput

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
