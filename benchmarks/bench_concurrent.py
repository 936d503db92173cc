"""Concurrent training runs on one device: total windows/s of N processes training at once.

A single run's step is bound by kernel launches (the latent ODE's many small kernels), so the
card idles between them; N processes (`contactjax train --sweep ... --processes N`) each have
their own launch stream and overlap. For each N this starts N copies of one training program
(the fused train call of `bench_train.py`, on its synthetic pool), each in its own process with
XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / N. Every child compiles and warms up, then all start
timing together and run calls for `--seconds`; a child reports its steps and seconds.

Columns: processes, step_ms (each child's median time per step), windows_per_s (sum over the
children), speedup (total windows/s over the single process's), efficiency (speedup / N).

    python benchmarks/bench_concurrent.py [--size small|full] [--processes 1,2,3,4]
        [--seconds S] [--model residual|blackbox] [--steps-per-call N] [--set PATH=VALUE]
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C

COLUMNS = ["processes", "model", "batch", "steps_per_call", "step_ms", "windows_per_s",
           "speedup", "efficiency"]
DEFAULTS = {"small": dict(preset="quick", processes="1,2", seconds=20.0, steps_per_call=2),
            "full": dict(preset="paper", processes="1,2,3,4", seconds=30.0, steps_per_call=20)}
WAIT_S = 900.0  # a child's compile on a loaded machine


def _config(size: str, overrides: list[str]) -> Any:
    from contactjax.config import preset, with_overrides

    return with_overrides(preset(DEFAULTS[size]["preset"]), overrides)


def _child(args: Any) -> None:
    """One training process: compile, say ready, wait for go, run calls for `seconds`."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from benchmarks.bench_train import synthetic_pool
    from contactjax.train import step as program
    from contactjax.train import trainer

    cfg = _config(args.size, args.overrides)
    cfg = cfg.replace(model=dataclasses.replace(cfg.model, kind=args.model))
    pool = jax.block_until_ready(synthetic_pool(jax.random.PRNGKey(7), 64, cfg))
    task, opt = trainer.model_task(cfg), trainer.make_optimizer(cfg.train)
    state = trainer.fresh_state(task, opt, [cfg], sweep=False)
    spc = args.steps_per_call
    inner = spc if program.fuse_default() else 1
    total = jnp.asarray(10**9, jnp.int32)
    call = jax.jit(program.make_call(task, opt, inner), donate_argnums=(0,))
    compiled = call.lower(state, pool, None, total).compile()

    def one_call():
        nonlocal state
        for _ in range(spc // inner):
            state, m = compiled(state, pool, None, total)
        C.block(m)

    one_call()  # warm-up
    Path(args.ready).touch()
    while not Path(args.go).exists():
        time.sleep(0.01)
    times, t_end = [], time.perf_counter() + args.seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        one_call()
        times.append(time.perf_counter() - t0)
    Path(args.result).write_text(json.dumps({"calls": len(times), "seconds": sum(times),
                                             "median_call_s": statistics.median(times)}))


def _run(n: int, args: Any, size: str, seconds: float, spc: int) -> list[dict[str, float]]:
    """Starts n children, lets them go together, returns their reports."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / n:.4f}")
        procs = []
        for i in range(n):
            cmd = [sys.executable, __file__, "--child", "--size", size, "--model", args.model,
                   "--seconds", str(seconds), "--steps-per-call", str(spc),
                   "--ready", str(tmp / f"ready{i}"), "--go", str(tmp / "go"),
                   "--result", str(tmp / f"result{i}.json"),
                   *[a for o in args.overrides for a in ("--set", o)]]
            procs.append(subprocess.Popen(cmd, env=env))
        deadline = time.perf_counter() + WAIT_S
        while not all((tmp / f"ready{i}").exists() for i in range(n)):
            if any(p.poll() not in (None, 0) for p in procs) or time.perf_counter() > deadline:
                for p in procs:
                    p.kill()
                raise RuntimeError(f"bench_concurrent: a child of the {n}-process row failed "
                                   f"or did not compile within {WAIT_S:.0f} s")
            time.sleep(0.05)
        (tmp / "go").touch()
        for p in procs:
            if p.wait() != 0:
                raise RuntimeError(f"bench_concurrent: a child exited with {p.returncode}")
        return [json.loads((tmp / f"result{i}.json").read_text()) for i in range(n)]


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--processes", default=None, help="comma-separated process counts")
    p.add_argument("--seconds", type=float, default=None, help="timed seconds per row")
    p.add_argument("--model", choices=("residual", "blackbox"), default="residual")
    p.add_argument("--steps-per-call", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    for name in ("--child", "--ready", "--go", "--result"):  # a child's own arguments
        p.add_argument(name, **({"action": "store_true"} if name == "--child" else {}))
    args = p.parse_args(argv)
    size = C.resolve_size(args.size)
    d = DEFAULTS[size]
    spc = args.steps_per_call or d["steps_per_call"]
    seconds = args.seconds or d["seconds"]
    if args.child:
        args.size, args.steps_per_call, args.seconds = size, spc, seconds
        return _child(args)
    cfg = _config(size, args.overrides)
    batch = cfg.data.batch_size
    rows, base = [], None
    for n in (int(x) for x in (args.processes or d["processes"]).split(",")):
        reports = _run(n, args, size, seconds, spc)
        total = sum(r["calls"] * spc * batch / r["seconds"] for r in reports)
        base = total if base is None else base
        rows.append({"processes": n, "model": args.model, "batch": batch,
                     "steps_per_call": spc,
                     "step_ms": 1e3 * statistics.median(r["median_call_s"] for r in reports) / spc,
                     "windows_per_s": total, "speedup": total / base,
                     "efficiency": total / base / n})
        print(C.table(rows[-1:], COLUMNS), flush=True)
    return C.report(f"concurrent training processes on one device ({d['preset']} preset shapes)",
                    rows, args.out, columns=COLUMNS, notes=[
                        "each process: the fused train call on bench_train's synthetic pool, "
                        "XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / processes",
                        "speedup: total windows/s over the first row's; all processes time the "
                        f"same {seconds:.0f} s after compiling"])


if __name__ == "__main__":
    main()
