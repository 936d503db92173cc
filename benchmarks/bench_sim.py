"""Physics throughput of contactjax.sim.simulate (MJX, batched) vs MuJoCo's C engine.

Question: how many physics steps per second does the batched MJX rollout of the pusher + box
scene reach at batch 1k / 4k / 16k / 65k (`--size full`; 64 / 256 on CPU with `--size small`),
and how does that compare, in the same run, with MuJoCo's C engine stepping the same scene with
`mujoco.rollout` on all host threads? Compile time is reported apart. The rows also give the
dataset's contact statistics (finger-object contact fraction, label agreement) and the solver
accuracy of the configured iterations (MJX vs C engine with 100 iterations).

MJX rows time `jit(vmap(scan))` of `contactjax.sim.rollout` (recording every frame: poses,
velocities, sensors, contacts), i.e. the real data-generation program, not a bare mjx.step loop.
The C-engine row times open-loop `mujoco.rollout.rollout` of the same scene and controls (no
recording beyond its state/sensor outputs), so the ratio is conservative for MJX.

Prediction (written before the GPU run): on one H100, the single-box scene with 4 solver / 8
line-search iterations reaches ~3e6 steps/s at batch 16k-65k (GPU.md saw 4.9e6 for a bare
mjx.step loop on an H200 with these settings; our rollout adds the rne_postconstraint of the
force/torque sensors and per-frame recording), vs ~1e6 for the C engine on 16 cores: ratio ~3x.

    python benchmarks/bench_sim.py [--size small|full] [--out FILE] [--device auto|cpu|gpu]
                                   [--batches 16384,65536] [--objects box,T]

`--objects box,T` runs one scene per object in the same process (a compound T: two box geoms,
twice the contacts of the box), with vs_first = the T's steps/s over the box's per batch.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np

from benchmarks import _common as C

# n_frames = DataConfig's default, so the contact figures are those of the default dataset
SIZES = {"small": {"batches": [32, 128], "n_frames": 40, "c_batch": 32, "repeats": 2},
         "full": {"batches": [1024, 4096, 16384, 65536], "n_frames": 40, "c_batch": 4096,
                  "repeats": 3}}


def _device(name: str):
    if name == "auto":
        return jax.devices()[0]
    platform = {"gpu": "gpu", "cpu": "cpu"}[name]
    try:
        return jax.devices(platform)[0]
    except RuntimeError as e:
        raise ValueError(f"--device {name}: no such JAX device ({e})") from e


def _c_engine(scene, params, ctrl_frames: np.ndarray, frame_skip: int, nthread: int
              ) -> dict[str, float]:
    """mujoco.rollout of the nominal scene: B trajectories, controls held for frame_skip steps."""
    import mujoco
    from mujoco import rollout

    m = scene.model
    b = ctrl_frames.shape[0]
    control = np.repeat(ctrl_frames, frame_skip, axis=1).astype(np.float64)  # [B, steps, nu]
    nstep = control.shape[1]
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((b, mujoco.mj_stateSize(m, spec)))
    qpos0, qvel0 = np.asarray(params.qpos0, np.float64), np.asarray(params.qvel0, np.float64)
    for i in range(b):
        d.qpos[:], d.qvel[:] = qpos0[i], qvel0[i]
        mujoco.mj_getState(m, d, init[i], spec)
    datas = [mujoco.MjData(m) for _ in range(nthread)]

    def run():
        rollout.rollout(m, datas, init, control, persistent_pool=True)

    t = C.time_fn(run, repeats=3, warmup=1)
    return {"steps": b * nstep, "median_s": t["median_s"]}


def _accuracy(scene, params, qpos: np.ndarray, ctrl: np.ndarray, frame_skip: int, n: int,
              horizon: int) -> dict[str, float]:
    """Max |qpos| difference after `horizon` frames: C engine with the configured iterations vs
    MJX, and vs the C engine with 100 solver iterations (same controls, same initial state)."""
    import mujoco

    from contactjax.sim.rollout import mj_model_for

    diffs_mjx, diffs_it = [], []
    for i in range(n):
        m = mj_model_for(scene, params, i)
        m100 = mj_model_for(scene, params, i)
        m100.opt.iterations, m100.opt.ls_iterations = 100, 50
        out = []
        for model in (m, m100):
            d = mujoco.MjData(model)
            d.qpos[:] = np.asarray(params.qpos0[i])
            for t in range(horizon):
                d.ctrl[:] = ctrl[i, t]
                for _ in range(frame_skip):
                    mujoco.mj_step(model, d)
            out.append(d.qpos.copy())
        q_mjx = qpos[i, horizon] if horizon < qpos.shape[1] else None
        if q_mjx is not None:
            diffs_mjx.append(np.abs(q_mjx - out[0]).max())
        diffs_it.append(np.abs(out[0] - out[1]).max())
    return {"c_vs_mjx": float(np.median(diffs_mjx)) if diffs_mjx else float("nan"),
            "iters_vs_100": float(np.median(diffs_it))}


def _prepare(cfg: Any, batches: list[int], n_frames: int, dev: Any) -> dict[str, Any]:
    """One object's scene: its programs, and per batch the sampled params and the compiled
    rollout with its compile time."""
    from contactjax.sim import rollout as ro

    with jax.default_device(dev):
        scene, _, sampler, roll, mx = ro._programs(cfg, n_frames)
        per_batch = {}
        for b in batches:
            params = jax.block_until_ready(sampler(jax.random.split(jax.random.key(b), b)))
            compiled, t_compile = C.compile_time(roll, mx, params)
            per_batch[b] = (params, compiled, t_compile)
    return {"scene": scene, "mx": mx, "batches": per_batch}


def _mjx_rows(objects: dict[str, Any], prepared: dict[str, Any], sz: dict, dev: Any
              ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """MJX rows, the objects timed in turn at each batch; and each object's last output."""
    rows, last = [], {}
    n_frames = sz["n_frames"]
    for b in sz["batches"]:
        fns = {}
        for name, prep in prepared.items():
            params, compiled, _ = prep["batches"][b]
            fns[name] = lambda f=compiled, x=params, mx=prep["mx"]: C.block(f(mx, x))
        with jax.default_device(dev):
            times = C.time_interleaved(fns, repeats=sz["repeats"], warmup=1)
        for name, prep in prepared.items():
            params, compiled, t_compile = prep["batches"][b]
            out = compiled(prep["mx"], params)
            contact_true = np.asarray(out["contact_true"])
            label = np.asarray(out["contact"])
            rows.append({
                "engine": "mjx (contactjax.sim)", "object": name, "device": dev.device_kind,
                "batch": b,
                "steps_per_s": b * n_frames * objects[name].frame_skip / times[name]["median_s"],
                "compile_s": t_compile, "run_s": times[name]["median_s"],
                "contact_frac": float(contact_true.mean()),
                "label_agree": float((contact_true == label).mean()),
                "flagged": int((np.asarray(out["status"]) != 0).sum()),
                "peak_mem_gb": (C.peak_memory_bytes() or 0) / 1e9 or None,
            })
            last[name] = (params, out)
    return rows, last


def _c_rows(name: str, cfg: Any, scene: Any, last: tuple, sz: dict, nthread: int
            ) -> tuple[dict[str, Any], dict[str, float]]:
    """The C-engine row of one object's scene and its accuracy figures."""
    params, out = last
    cb = min(sz["c_batch"], sz["batches"][-1])
    sub = jax.tree.map(lambda x: np.asarray(x[:cb]), params)
    c = _c_engine(scene, sub, np.asarray(out["ctrl"][:cb]), cfg.frame_skip, nthread)
    row = {"engine": f"mujoco C rollout ({nthread} threads)", "object": name,
           "device": "host CPU", "batch": cb, "steps_per_s": c["steps"] / c["median_s"],
           "compile_s": 0.0, "run_s": c["median_s"]}
    n_frames = sz["n_frames"]
    acc = _accuracy(scene, jax.tree.map(lambda x: np.asarray(x[:8]), params),
                    np.asarray(out["qpos"][:8]), np.asarray(out["ctrl"][:8]),
                    cfg.frame_skip, 8, min(8, n_frames - 1))
    return row, acc


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.split("\n")[0])
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.add_argument("--batches", default=None,
                   help="comma-separated MJX batch sizes overriding --size's list")
    p.add_argument("--objects", default="box",
                   help="comma-separated objects, each its own scene, e.g. box,T (the first is "
                        "the reference of the vs_first column)")
    args = p.parse_args(argv)
    size = C.resolve_size(args.size)
    sz = dict(SIZES[size])
    if args.batches:
        try:
            sz["batches"] = [int(x) for x in args.batches.split(",")]
        except ValueError:
            p.error(f"--batches: expected comma-separated integers, got {args.batches!r}")
        if min(sz["batches"]) < 1:
            p.error(f"--batches: sizes must be >= 1, got {args.batches!r}")
    try:
        objects = C.object_configs(args.objects)
    except ValueError as e:
        p.error(str(e))
    dev = _device(args.device)

    from contactjax.config import SimConfig

    n_frames = sz["n_frames"]
    nthread = C._cpu_count()
    cfgs = {name: SimConfig(objects=(obj,)) for name, obj in objects.items()}
    prepared = {name: _prepare(cfg, sz["batches"], n_frames, dev) for name, cfg in cfgs.items()}
    rows, last = _mjx_rows(cfgs, prepared, sz, dev)
    notes: list[str] = []
    for name, cfg in cfgs.items():
        c_row, acc = _c_rows(name, cfg, prepared[name]["scene"], last[name], sz, nthread)
        mjx_rows = [r for r in rows if r["object"] == name]
        for r in mjx_rows:
            r["vs_C"] = r["steps_per_s"] / c_row["steps_per_s"]
        rows.append(c_row)
        best = max(mjx_rows, key=lambda r: r["steps_per_s"])
        notes += [
            f"{name}: best MJX {best['steps_per_s']:.3g} steps/s at batch {best['batch']} = "
            f"{best['vs_C']:.2f}x the C engine ({c_row['steps_per_s']:.3g} steps/s on "
            f"{nthread} threads); finger-object contact in {best['contact_frac']:.3f} of "
            f"frames, F/T label agrees on {best['label_agree']:.4f}",
            f"{name}: accuracy after {min(8, n_frames - 1)} frames (median max|dqpos|, 8 traj): "
            f"C vs MJX {acc['c_vs_mjx']:.2e}; C {cfg.solver_iterations} vs 100 iterations "
            f"{acc['iters_vs_100']:.2e}",
        ]
    # the cost of each object against the first, batch by batch, in this run
    first = {r["batch"]: r["steps_per_s"] for r in rows
             if r["object"] == next(iter(objects)) and r["engine"].startswith("mjx")}
    for r in rows:
        if r["engine"].startswith("mjx") and r["batch"] in first:
            r["vs_first"] = r["steps_per_s"] / first[r["batch"]]
    cfg = SimConfig()
    notes += [
        f"scenes: pusher + 1 object ({', '.join(objects)}), timestep {cfg.timestep}s, "
        f"frame_skip {cfg.frame_skip}, {n_frames} frames = {n_frames * cfg.frame_skip} physics "
        f"steps per trajectory, solver iterations {cfg.solver_iterations} / ls "
        f"{cfg.ls_iterations}; vs_first: steps/s over the first object's at the same batch, "
        "the objects' programs timed in turn (a, b, a, b, ...)",
        "prediction (H100, before running): ~3e6 steps/s at 16k-65k, ~3x the C engine on 16 "
        "cores",
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
    ]
    return C.report("sim", rows, args.out, notes=notes,
                    columns=["engine", "object", "device", "batch", "steps_per_s", "vs_C",
                             "vs_first", "compile_s", "run_s", "contact_frac", "label_agree",
                             "flagged", "peak_mem_gb"])


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"  total {time.perf_counter() - t0:.1f}s")
