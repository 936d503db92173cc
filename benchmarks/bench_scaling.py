"""Data-parallel scaling of training: windows/s on 1, 2, 4, 8 devices of one mesh.

Weak scaling: each device keeps the preset's per-device batch (`--per-device-batch`, default the
preset's batch size), so n devices train a global batch n times larger; efficiency(n) =
windows_per_s(n) / (n * windows_per_s(1)). Every row is the trainer's own call
(`step.make_call` with a `parallel.make_mesh` mesh over the first n devices: batch sharded over
the data axis, parameters replicated, gradients all-reduced by XLA) on the synthetic on-device
pool of bench_train.py. Device counts above `jax.device_count()` are skipped.

    python benchmarks/bench_scaling.py [--size small|full] [--out FILE] [--devices 1,2,4,8]
        [--per-device-batch B] [--steps-per-call N] [--repeats N]

small = the quick preset (CPU; run with XLA_FLAGS=--xla_force_host_platform_device_count=4 to
check the program, not the speed: host "devices" share the same cores); full = paper (GPUs).
Goal (issue 8): >= 90% efficiency at 8 GPUs for the paper preset.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C
from benchmarks.bench_train import synthetic_pool

COLUMNS = ["devices", "global_batch", "per_device_batch", "compile_s", "step_ms",
           "windows_per_s", "efficiency"]


def measure(config: Any, n_devices: int, per_device_batch: int, steps_per_call: int,
            repeats: int) -> dict[str, Any]:
    """Compiles and times the trainer's call on a data-parallel mesh of `n_devices`."""
    import jax
    import jax.numpy as jnp

    from contactjax import parallel
    from contactjax.train import step as program
    from contactjax.train import trainer

    batch = per_device_batch * n_devices
    cfg = config.replace(data=dataclasses.replace(config.data, batch_size=batch))
    mesh = parallel.make_mesh(1, jax.devices()[:n_devices])
    pool = jax.device_put(synthetic_pool(jax.random.PRNGKey(7), 64, cfg),
                          parallel.replicated(mesh))
    task = trainer.model_task(cfg)
    opt = trainer.make_optimizer(cfg.train)
    state = parallel.put_state(trainer.fresh_state(task, opt, [cfg], False), mesh, False)
    inner = steps_per_call if program.fuse_default() else 1
    call = jax.jit(program.make_call(task, opt, inner, mesh), donate_argnums=(0,))
    total = jnp.asarray(cfg.train.steps, jnp.int32)
    t0 = time.perf_counter()
    compiled = call.lower(state, pool, None, total).compile()
    compile_s = time.perf_counter() - t0
    state, m = compiled(state, pool, None, total)  # warm-up
    C.block(m)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps_per_call // inner):
            state, m = compiled(state, pool, None, total)
        C.block(m)
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times) / steps_per_call
    return {"devices": n_devices, "global_batch": batch, "per_device_batch": per_device_batch,
            "compile_s": compile_s, "step_ms": 1e3 * step_s, "windows_per_s": batch / step_s}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import jax

    from contactjax.config import preset

    p = C.parser(__doc__.split("\n")[0])
    p.add_argument("--devices", default="1,2,4,8", help="device counts (default 1,2,4,8)")
    p.add_argument("--per-device-batch", type=int, default=None)
    p.add_argument("--steps-per-call", type=int, default=None)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    size = C.resolve_size(args.size)
    cfg = preset("quick" if size == "small" else "paper")
    per_dev = args.per_device_batch or (4 if size == "small" else cfg.data.batch_size)
    spc = args.steps_per_call or (2 if size == "small" else 10)
    counts = [int(c) for c in args.devices.split(",") if c.strip()]
    rows, skipped = [], []
    for n in counts:
        if n > jax.device_count():
            skipped.append(n)
            continue
        rows.append(measure(cfg, n, per_dev, spc, args.repeats))
    base = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["efficiency"] = (r["windows_per_s"] / (r["devices"] * base["windows_per_s"])
                           if base else None)
    notes = [f"size={size}: preset {'quick' if size == 'small' else 'paper'}, weak scaling with "
             f"{per_dev} windows per device, steps_per_call {spc}"]
    if skipped:
        notes.append(f"skipped device counts {skipped}: only {jax.device_count()} visible")
    return C.report("scaling: data-parallel training", rows, args.out, notes=notes,
                    columns=COLUMNS)


if __name__ == "__main__":
    main()
