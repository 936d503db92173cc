"""Labelled 64x64 frames per second: contactjax.render vs MuJoCo's renderer, and sim + render.

A labelled frame is RGB + depth + manipulator and object masks + manipulator and object optical
flow (+ the contact flag carried along), rendered by `render.labels.render_states` from the
pusher scene of `sim.scene.build_scene(SimConfig())` at 64x64. Rows:

  contactjax     batch B of distinct states (64 states from C MuJoCo, cycled), jitted, chunked
                 (RenderConfig.chunk = min(B, --chunk)); compile timed apart (lower + compile).
  mujoco         mujoco.Renderer on one thread, same scene and states: update_scene + RGB +
                 depth + segmentation render per frame (no flow: MuJoCo cannot produce it, so the
                 comparison favours MuJoCo). Two settings: "default" (shadows, reflections,
                 multisampling as the model says) and "fast" (all three off). MUJOCO_GL comes from
                 the environment (egl on the GPU machine, osmesa on CPU).
  end-to-end     sim.rollout.simulate (MJX) + render_trajectories for N trajectories x T frames,
                 warm (second call, new key): frames / (sim time + render time).

Ratios are measured in the same run: speedup = contactjax frames/s / mujoco frames/s.

    python benchmarks/bench_render.py [--size small|full] [--out FILE] [--chunk N] [--no-e2e]
                                      [--objects box,T]

`--objects box,T` adds the scene of a compound T (two box geoms: 12 more faces) beside the
box's, every row per object, with vs_first = the T's frames/s over the box's per batch.
"""

from __future__ import annotations

import copy
import os
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _common as C

H = W = 64
N_STATES = 64
SIZES = {
    "small": {"batches": [16, 64], "chunk": 64, "mujoco_frames": 60, "e2e": (4, 16),
              "repeats": 3, "min_time": 0.5},
    # chunk 4096: even if XLA did not fuse the [pixels, faces] argmax, a chunk's key block would
    # be 4096 x 4096 x 128 x 4 B = 8.6 GB; fused (as on CPU) a chunk needs ~2.6 GB.
    "full": {"batches": [1024, 4096, 16384, 65536], "chunk": 4096, "mujoco_frames": 2000,
             "e2e": (4096, 32), "repeats": 10, "min_time": 2.0},
}
# Written before any GPU run (2026-12-13, from the CPU profile and the H100 numbers in GPU.md);
# printed with every report so that the measured rows can be held against it.
PREDICTION = (
    "prediction for one H100 (full size): contactjax 2e5-5e5 labelled frames/s at B >= 16384 "
    "(~7 Mflop/frame in the fused face test + ~1 MB/frame of per-pixel traffic); MuJoCo EGL "
    "fast ~2k labelled frames/s (its rgb 11k, depth 7.9k, seg 4.8k per channel in GPU.md), so "
    "~100x; end to end ~5e4-8e4 frames/s, bounded by MJX (~1.2e5 frames/s at 4096 traj, "
    "frame_skip 5)")


def _states(scene: Any, n: int, seed: int = 0) -> list[Any]:
    """`n` MjData of the pusher scene at random pusher / finger / object poses and velocities."""
    import mujoco

    rng = np.random.default_rng(seed)
    model = scene.model
    out = []
    for _ in range(n):
        d = mujoco.MjData(model)
        d.qpos[:] = model.qpos0
        pa = np.asarray(scene.pusher_qpos_adr)
        d.qpos[pa[:2]] += rng.uniform(-0.1, 0.1, 2)
        d.qpos[pa[3]] += rng.uniform(-1.0, 1.0)
        d.qpos[np.asarray(scene.finger_qpos_adr).ravel()] += rng.uniform(-0.4, 0.4)
        for adr in np.asarray(scene.object_qpos_adr).ravel():
            d.qpos[adr:adr + 2] += rng.uniform(-0.06, 0.06, 2)
            yaw = rng.uniform(-np.pi, np.pi)
            d.qpos[adr + 3:adr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        d.qvel[:] = rng.normal(0, 0.3, model.nv)
        mujoco.mj_forward(model, d)
        out.append(d)
    return out


def bench_ours(scenes: dict[str, tuple[Any, list[Any]]], batches: list[int], chunk: int,
               size: dict) -> list[dict[str, Any]]:
    """contactjax rows: per batch, every object's compiled program timed in turn."""
    from contactjax.config import RenderConfig
    from contactjax.render.labels import _render_flat, frame_state_from_mjdata, make_render_scene

    pools = {}
    for name, (scene, datas) in scenes.items():
        one = [frame_state_from_mjdata(scene.model, d) for d in datas]
        pools[name] = jax.tree.map(lambda *a: jnp.stack(a), *one)
    rows = []
    for b in batches:
        cfg = RenderConfig(width=W, height=H, chunk=min(b, chunk))
        progs = {}
        for name, (scene, datas) in scenes.items():
            rs = make_render_scene(scene.model, scene.geoms, scene.camera_name, cfg)
            idx = jnp.arange(b) % len(datas)
            states = jax.tree.map(lambda a, i=idx: jnp.take(a, i, axis=0), pools[name])
            contact = jnp.zeros((b,), bool)
            compiled, t_compile = C.compile_time(_render_flat, rs, states, contact)
            progs[name] = (compiled, (rs, states, contact), t_compile, rs.table.n_faces)
        times = C.time_interleaved(
            {name: (lambda f=f, a=a: C.block(f(*a))) for name, (f, a, _, _) in progs.items()},
            repeats=size["repeats"], warmup=1, min_time=size["min_time"])
        for name, (_, _, t_compile, faces) in progs.items():
            t = times[name]
            rows.append({"renderer": "contactjax", "object": name,
                         "setting": f"chunk {cfg.chunk}", "batch": b,
                         "frames_per_s": b / t["median_s"], "ms_per_batch": 1e3 * t["median_s"],
                         "compile_s": t_compile, "faces": faces,
                         "peak_mem_gb": (C.peak_memory_bytes() or 0) / 1e9 or None})
        del progs
    return rows


def bench_mujoco(name: str, scene: Any, datas: list[Any], n_frames: int
                 ) -> list[dict[str, Any]]:
    import mujoco

    rows = []
    for setting in ("default", "fast"):
        model = scene.model
        if setting == "fast":
            model = copy.deepcopy(scene.model)
            model.vis.quality.offsamples = 0
        r = mujoco.Renderer(model, H, W)
        if setting == "fast":
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        try:
            def frame(d: Any, r: Any = r) -> None:
                r.update_scene(d, scene.camera_name)
                r.render()
                r.enable_depth_rendering()
                r.render()
                r.disable_depth_rendering()
                r.enable_segmentation_rendering()
                r.render()
                r.disable_segmentation_rendering()

            for d in datas[:5]:
                frame(d)
            t0 = time.perf_counter()
            for i in range(n_frames):
                frame(datas[i % len(datas)])
            dt = time.perf_counter() - t0
        finally:
            r.close()
        rows.append({"renderer": "mujoco", "object": name, "setting": setting, "batch": 1,
                     "frames_per_s": n_frames / dt, "ms_per_batch": 1e3 * dt / n_frames})
    return rows


def bench_e2e(name: str, config: Any, scene: Any, n_traj: int, n_frames: int, chunk: int
              ) -> dict[str, Any]:
    from contactjax.config import RenderConfig
    from contactjax.render.labels import make_render_scene, render_trajectories
    from contactjax.sim.rollout import simulate

    rs = make_render_scene(scene.model, scene.geoms, scene.camera_name,
                           RenderConfig(width=W, height=H, chunk=min(n_traj * n_frames, chunk)))

    def run(seed: int) -> tuple[float, float]:
        t0 = time.perf_counter()
        traj = C.block(simulate(jax.random.key(seed), config, n_traj, n_frames,
                                on_failure="ignore"))
        t1 = time.perf_counter()
        C.block(render_trajectories(rs, traj))
        return t1 - t0, time.perf_counter() - t1

    t_first = sum(run(0))
    t_sim, t_render = run(1)
    frames = n_traj * n_frames
    return {"renderer": "end-to-end", "object": name,
            "setting": f"{n_traj} traj x {n_frames} frames",
            "batch": frames, "frames_per_s": frames / (t_sim + t_render),
            "ms_per_batch": 1e3 * (t_sim + t_render), "compile_s": t_first - t_sim - t_render,
            "sim_frames_per_s": frames / t_sim, "render_frames_per_s": frames / t_render}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--chunk", type=int, default=None, help="max RenderConfig.chunk")
    p.add_argument("--no-e2e", action="store_true", help="skip the sim + render rows")
    p.add_argument("--batches", type=int, nargs="*", default=None, help="override batch sizes")
    p.add_argument("--objects", default="box",
                   help="comma-separated objects, each its own scene, e.g. box,T (the first is "
                        "the reference of the vs_first column)")
    args = p.parse_args(argv)
    size_name = C.resolve_size(args.size)
    size = dict(SIZES[size_name])
    try:
        objects = C.object_configs(args.objects)
    except ValueError as e:
        p.error(str(e))
    from contactjax.config import SimConfig
    from contactjax.sim.scene import build_scene

    configs = {name: SimConfig(objects=(obj,)) for name, obj in objects.items()}
    scenes = {}
    for name, config in configs.items():
        scene = build_scene(config)
        scenes[name] = (scene, _states(scene, N_STATES))
    rows, mj = [], {}
    for name, (scene, datas) in scenes.items():
        mj_rows = bench_mujoco(name, scene, datas, size["mujoco_frames"])
        rows += mj_rows
        mj[name] = {r["setting"]: r["frames_per_s"] for r in mj_rows}
    ours = bench_ours(scenes, args.batches or size["batches"], args.chunk or size["chunk"], size)
    first = {r["batch"]: r["frames_per_s"] for r in ours if r["object"] == next(iter(objects))}
    for r in ours:
        r["x_mujoco_default"] = r["frames_per_s"] / mj[r["object"]]["default"]
        r["x_mujoco_fast"] = r["frames_per_s"] / mj[r["object"]]["fast"]
        r["vs_first"] = r["frames_per_s"] / first[r["batch"]]
    rows += ours
    if not args.no_e2e:
        for name, config in configs.items():
            rows.append(bench_e2e(name, config, scenes[name][0], *size["e2e"],
                                  args.chunk or size["chunk"]))
    notes = [
        f"size={size_name}; {H}x{W}; labelled frame = RGB + depth + 2 masks + 2 flows; "
        f"{N_STATES} distinct C-MuJoCo states cycled; MUJOCO_GL={os.environ.get('MUJOCO_GL')}",
        "mujoco rows: one thread, update_scene + 3 renders (rgb, depth, segmentation) per frame",
        "x_mujoco_*: contactjax frames/s over the mujoco row of that setting and object, same "
        "run; vs_first: frames/s over the first object's at the same batch, the objects' "
        f"programs timed in turn ({', '.join(objects)})",
        "rasterizer: every pixel tests every face (fused argmax over the face axis), so its cost "
        "is ~ pixels x faces; faces = padded face count of the scene; peak_mem_gb is the "
        "process's device peak so far (GPU only)",
        PREDICTION,
    ]
    return C.report("render", rows, args.out, notes=notes,
                    columns=["renderer", "object", "setting", "batch", "frames_per_s",
                             "ms_per_batch", "x_mujoco_default", "x_mujoco_fast", "vs_first",
                             "compile_s", "faces",
                             "peak_mem_gb", "sim_frames_per_s", "render_frames_per_s"])


if __name__ == "__main__":
    main()
