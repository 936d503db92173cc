"""Perception labelling throughput: labelled 64x64 frame pairs per second, ICP iteration counts,
and Open3D's ICP on the CPU on the same point sets as the reference.

Question: how many frame pairs per second does `perception.label_trajectories` label (manipulator
mask and flow from proprioception, change detection, clusters, ICP, object flow) on one device,
at N trajectories x T frames of the default pusher scene (`--size full`: one paper-preset shard,
256 x 100; `--size small`: 4 x 20 on CPU)? The issue's goal is >= 10,000 pairs/s on one H100.
Rows:
- label: the whole jitted labelling program (compile timed apart), pairs/s and ICP iterations.
- icp (contactjax): only the ICP of every pair, vmapped, on the object point sets the labelling
  extracted (the previous pair's motion is not used as the guess here: identity, as Open3D).
- icp (open3d): Open3D's `registration_icp` (point-to-plane, the same normals, correspondence
  distance and iteration cap) on the same point sets, one pair after another on the host CPU;
  skipped when open3d is not importable.

    python benchmarks/bench_perception.py [--size small|full] [--out FILE] [--noise none|kinect]
"""

from __future__ import annotations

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

SIZES = {"small": {"n_traj": 4, "n_frames": 20, "repeats": 3, "o3d_pairs": 64},
         "full": {"n_traj": 256, "n_frames": 100, "repeats": 3, "o3d_pairs": 2000}}


def _inputs(size: dict[str, int], noise_name: str):
    from contactjax.config import (
        Config,
        DataConfig,
        RenderConfig,
        depth_noise_preset,
        perception_preset,
    )
    from contactjax.perception.manipulator import make_rig
    from contactjax.perception.noise import noisy_depths
    from contactjax.perception.pipeline import make_labeler
    from contactjax.perception.relabel import joint_addresses, simulated_prescan
    from contactjax.perception.validate import simulate_truth

    config = Config(render=RenderConfig(width=64, height=64, chunk=4096),
                    data=DataConfig(n_traj=size["n_traj"], n_frames=size["n_frames"]))
    noise, pcfg = depth_noise_preset(noise_name), perception_preset(noise_name)
    scene, rscene, traj, frames = simulate_truth(config, size["n_traj"], 0)
    key = jax.random.key(1)
    prescan = simulated_prescan(key, rscene, scene.model, noise, pcfg.prescan_frames)
    lab = make_labeler(make_rig(scene, rscene), prescan, pcfg, config.sim.frame_dt)
    adr, dof = joint_addresses(scene)
    depth = noisy_depths(jax.random.fold_in(key, 1), noise, frames.depth_m, rscene.camera.fy)
    args = (jnp.asarray(depth, jnp.float32), jnp.asarray(traj.qpos[..., adr], jnp.float32),
            jnp.asarray(traj.qvel[..., dof], jnp.float32))
    return lab, args


def _point_sets(lab, depth, mask_e):
    """Object PointSets and Clouds [N, T] of labelled frames (as the labeller builds them)."""
    from contactjax.perception.icp import select_points
    from contactjax.perception.pointcloud import make_cloud

    def one(d, m):
        cloud = make_cloud(lab.camera, d, lab.cfg.continuity_m)
        return select_points(m, cloud, lab.cfg.max_points), cloud

    return jax.jit(jax.vmap(jax.vmap(one)))(depth, mask_e)


def _icp_rows(lab, depth, pl, size, repeats) -> list[dict[str, Any]]:
    from contactjax.perception import icp as I

    ps, cloud = _point_sets(lab, depth, pl.mask_e)
    n, t = pl.mask_e.shape[:2]
    pair = lambda tree, s: jax.tree.map(lambda a: a[:, s].reshape(-1, *a.shape[2:]), tree)  # noqa
    src, tgt = pair(ps, slice(0, t - 1)), pair(ps, slice(1, t))
    tcl, tmask = pair(cloud, slice(1, t)), pl.mask_e[:, 1:].reshape(-1, *pl.mask_e.shape[2:])
    m = src.points.shape[0]
    eye, zero = jnp.broadcast_to(jnp.eye(3), (m, 3, 3)), jnp.zeros((m, 3))
    run = jax.jit(jax.vmap(lambda a, b, c, k, r, s: I.icp(lab.cfg, lab.camera, a, b, c, k, r, s)))
    compiled, t_compile = C.compile_time(run, src, tgt, tcl, tmask, eye, zero)
    tm = C.time_fn(lambda: C.block(compiled(src, tgt, tcl, tmask, eye, zero)), repeats=repeats,
                   warmup=1)
    res = compiled(src, tgt, tcl, tmask, eye, zero)
    ok = np.asarray(src.count >= lab.cfg.min_points) & np.asarray(tgt.count >= lab.cfg.min_points)
    iters = np.asarray(res.iterations)[ok]
    rows = [{"what": "icp (contactjax, jit vmap)", "device": jax.devices()[0].device_kind,
             "pairs": int(m), "pairs_per_s": m / tm["median_s"], "compile_s": t_compile,
             "run_s": tm["median_s"], "icp_iters_mean": float(iters.mean()),
             "icp_iters_max": int(iters.max()),
             "converged": float(np.mean(np.asarray(res.status)[ok] == I.STATUS_CONVERGED))}]
    rows.append(_open3d_row(lab, src, tgt, ok, res, size["o3d_pairs"]))
    return rows


def _open3d_row(lab, src, tgt, ok, ours, n_pairs) -> dict[str, Any]:
    try:
        import open3d as o3d
    except (ImportError, OSError) as e:
        return {"what": "icp (open3d)", "device": "host CPU", "note": f"skipped: {e}"}
    reg = o3d.pipelines.registration
    idx = np.flatnonzero(ok)[:n_pairs]
    to_np = lambda a: np.asarray(a, np.float64)  # noqa: E731
    sp, sv, tp, tv, tn = (to_np(src.points), np.asarray(src.valid), to_np(tgt.points),
                          np.asarray(tgt.valid), to_np(tgt.normals))
    clouds = []
    for i in idx:
        a, b = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
        a.points = o3d.utility.Vector3dVector(sp[i][sv[i]])
        b.points = o3d.utility.Vector3dVector(tp[i][tv[i]])
        nb = tn[i][tv[i]]
        # Open3D needs a normal on every target point: the grid normal, or +z where none
        nb = np.where(np.linalg.norm(nb, axis=-1, keepdims=True) > 0.5, nb, [0.0, 0.0, 1.0])
        b.normals = o3d.utility.Vector3dVector(nb)
        clouds.append((a, b))
    crit = reg.ICPConvergenceCriteria(1e-6, 1e-6, lab.cfg.max_iters)
    est = reg.TransformationEstimationPointToPlane()
    t0 = time.perf_counter()
    out = [reg.registration_icp(a, b, lab.cfg.max_dist_m, np.eye(4), est, crit)
           for a, b in clouds]
    wall = time.perf_counter() - t0
    ours_t = np.asarray(ours.trans)[idx]
    diff = [np.linalg.norm(r.transformation[:3, 3] - ours_t[k]) for k, r in enumerate(out)]
    return {"what": "icp (open3d point-to-plane, 1 pair at a time)", "device": "host CPU",
            "pairs": int(len(idx)), "pairs_per_s": len(idx) / wall, "run_s": wall,
            "median_trans_diff_mm": float(np.median(diff) * 1000)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.split("\n")[0])
    p.add_argument("--noise", choices=("none", "kinect"), default="none")
    args = p.parse_args(argv)
    size_name = C.resolve_size(args.size)
    size = SIZES[size_name]
    from contactjax.perception import icp as I
    from contactjax.perception.pipeline import _label

    lab, (depth, qpos, qvel) = _inputs(size, args.noise)
    n, t = depth.shape[:2]
    compiled, t_compile = C.compile_time(_label, lab, depth, qpos, qvel)
    tm = C.time_fn(lambda: C.block(compiled(lab, depth, qpos, qvel)), repeats=size["repeats"],
                   warmup=1)
    pl = compiled(lab, depth, qpos, qvel)
    status = np.asarray(pl.icp_status)
    run = status != I.STATUS_TOO_FEW
    iters = np.asarray(pl.icp_iters)[run]
    pairs = n * (t - 1)
    rows = [{"what": f"label (N={n} x T={t}, noise {args.noise})",
             "device": jax.devices()[0].device_kind, "pairs": pairs,
             "pairs_per_s": pairs / tm["median_s"], "compile_s": t_compile,
             "run_s": tm["median_s"], "icp_iters_mean": float(iters.mean()) if iters.size else 0,
             "icp_iters_max": int(iters.max()) if iters.size else 0,
             "converged": float(np.mean(status[run] == I.STATUS_CONVERGED)) if run.any() else 0,
             "peak_mem_gb": (C.peak_memory_bytes() or 0) / 1e9 or None}]
    rows += _icp_rows(lab, depth, pl, size, size["repeats"])
    notes = [f"64x64 frames, default pusher + box scene, PerceptionConfig for noise "
             f"{args.noise!r}: {lab.cfg.icp_method}, {lab.cfg.association} association, "
             f"max {lab.cfg.max_points} points, max_iters {lab.cfg.max_iters}",
             "goal: >= 10,000 labelled frame pairs/s on one H100 (issue 26)"]
    return C.report("perception", rows, args.out, notes=notes,
                    columns=["what", "device", "pairs", "pairs_per_s", "compile_s", "run_s",
                             "icp_iters_mean", "icp_iters_max", "converged",
                             "median_trans_diff_mm", "peak_mem_gb", "note"])


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"  total {time.perf_counter() - t0:.1f}s")
