"""Perception labels against the analytic labels on simulated data, noise-free and with noise.

`validate(config, pcfg, noise, n_traj, seed)` simulates and renders trajectories (analytic
masks, flow, object poses, the F/T sensor), optionally adds depth noise (perception/noise.py),
relabels them from depth + proprioception + the F/T sensor alone (pipeline.py, contact.py) and
returns the metrics of `compare`:
- mask_iou: the object mask's IoU, pooled over every frame (sum of intersections over sum of
  unions, as dataset-level IoU is usually reported), and its per-frame mean over frames where
  either mask is non-empty; manip_iou the same for the manipulator.
- flow_epe_px: the end-point error of the object's flow label (as stored: zero outside the
  perceived mask) over the analytic object pixels, pooled; flow_epe_common_px: over pixels in
  both masks (the flow itself, without mask errors).
- pose: the error of each ICP motion t -> t+1 against the simulator's object poses, over pairs
  where ICP succeeded and the object is visible in both frames: the displacement error of the
  object's body origin (mm) and the rotation error angle(R_icp R_true^T) (deg); mean, median,
  95th percentile.
- contact: agreement with the geometric finger-object contact of the F/T labels: the
  simulator's (carried by `contactjax label --from-dataset`), and the ones computed here from
  the sensor and proprioception with the model's free acceleration and with frame-rate finite
  differences (contact.py).
- flow_epe_fd_truth_px: the EPE of the same central differences applied to the simulator's
  exact poses, on the analytic mask and clean depth: the part of the flow error that comes
  from finite differences at the frame rate, not from perception.

`compare_datasets(src, relabelled)` measures a dataset relabelled by `contactjax label
--from-dataset` against its source's analytic masks (the same pooled and per-frame IoU, the
pixels missed per visible frame, and the frames whose perceived mask is empty while the object
is visible).

`benchmarks/bench_perception_labels.py` (`contactjax bench --only perception_labels`) runs
`validate` for each noise preset and image size and tabulates `goal_rows`, or, with
`--datasets SRC RELABELLED`, runs `compare_datasets`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.config import (
    Config,
    DataConfig,
    DepthNoiseConfig,
    PerceptionConfig,
    RenderConfig,
    from_dict,
)
from contactjax.data import shards as sh
from contactjax.perception import icp as icp_mod
from contactjax.perception.contact import contact_from_ft, fd_acceleration, free_acceleration
from contactjax.perception.flow import Motion, apply, identity_motion, object_flow
from contactjax.perception.manipulator import joint_addresses, make_rig
from contactjax.perception.noise import noisy_depths
from contactjax.perception.pipeline import PerceptionLabels, label_trajectories, make_labeler
from contactjax.perception.pointcloud import (
    depth_to_points,
)
from contactjax.perception.relabel import simulated_prescan
from contactjax.render.labels import make_render_scene, render_trajectories
from contactjax.sim.rollout import simulate
from contactjax.sim.scene import build_scene

GOALS = {"none": {"mask_iou": 0.97, "flow_epe_px": 0.1, "pose_mm": 1.0, "pose_deg": 0.5},
         "kinect": {"mask_iou": 0.9, "flow_epe_px": 0.5, "pose_mm": 3.0, "pose_deg": 2.0}}
# The finite-difference F/T label's threshold: frame-rate accelerations miss ~0.1-0.3 N of the
# finger's inertial force, so 0.1 N (the simulator's) would flag free motion as contact.
FD_THRESHOLD_N = 0.3
SIZES = {"small": {"n_traj": 8, "n_frames": 40}, "full": {"n_traj": 64, "n_frames": 100}}


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz unit quaternions -> [..., 3, 3] rotation matrices (float64)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def true_motions(xpos: np.ndarray, xquat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object's motion t -> t+1 from its body poses: (rot [N, T-1, 3, 3], trans [N, T-1, 3])
    with p_{t+1} = rot p_t + trans (xpos [N, T, 3], xquat [N, T, 4] wxyz)."""
    r = _quat_to_mat(np.asarray(xquat, np.float64))
    x = np.asarray(xpos, np.float64)
    rot = r[:, 1:] @ np.swapaxes(r[:, :-1], -1, -2)
    trans = x[:, 1:] - np.einsum("ntij,ntj->nti", rot, x[:, :-1])
    return rot, trans


def _pose_errors(pl: PerceptionLabels, xpos, xquat, visible_true, ok_traj) -> dict[str, Any]:
    rot_t, _ = true_motions(xpos, xquat)
    x = np.asarray(xpos, np.float64)
    est = Motion(rot=np.asarray(pl.motion.rot, np.float64),
                 trans=np.asarray(pl.motion.trans, np.float64), ok=np.asarray(pl.motion.ok))
    moved = np.asarray(apply(jax.tree.map(jnp.asarray, est), jnp.asarray(x[:, :-1])))
    err_mm = 1000.0 * np.linalg.norm(moved - x[:, 1:], axis=-1)
    rel = np.asarray(est.rot) @ np.swapaxes(rot_t, -1, -2)
    err_deg = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    vis = np.asarray(visible_true)
    use = est.ok & vis[:, :-1] & vis[:, 1:] & ok_traj[:, None]
    both = vis[:, :-1] & vis[:, 1:] & ok_traj[:, None]
    status = np.asarray(pl.icp_status)[both]
    iters = np.asarray(pl.icp_iters)[both]

    def stats(a):
        a = a[use]
        if a.size == 0:
            return {"mean": float("nan"), "median": float("nan"), "p95": float("nan")}
        return {"mean": float(a.mean()), "median": float(np.median(a)),
                "p95": float(np.percentile(a, 95))}

    # where the error comes from: fast turns, and frames whose visible part changes (occlusion
    # by the pusher, the view's edge) against the rest
    turn = np.degrees(np.arccos(np.clip((np.trace(rot_t, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    px = np.asarray(pl.n_points).astype(np.float64)
    change = np.abs(px[:, 1:] - px[:, :-1]) / np.maximum(np.maximum(px[:, 1:], px[:, :-1]), 1)
    groups = {"turn_lt_1deg": turn < 1.0, "turn_ge_1deg": turn >= 1.0,
              "px_change_gt_10pct": change > 0.1, "px_change_le_10pct": change <= 0.1}
    split = {name: {"pairs": int((use & g).sum()),
                    "mm_mean": float(err_mm[use & g].mean()) if (use & g).any() else float("nan"),
                    "deg_mean": float(err_deg[use & g].mean()) if (use & g).any()
                    else float("nan")} for name, g in groups.items()}
    return {"pose_mm": stats(err_mm), "pose_deg": stats(err_deg), "pose_split": split,
            "pairs": int(use.sum()),
            "pairs_visible": int(both.sum()),
            "icp_status": {name: int((status == code).sum())
                           for code, name in icp_mod.STATUS_NAMES.items()},
            "icp_iters_mean": float(iters.mean()) if iters.size else float("nan"),
            "icp_iters_max": int(iters.max()) if iters.size else 0}


def _iou(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    inter = (pred & truth).sum(axis=(-2, -1))
    union = (pred | truth).sum(axis=(-2, -1))
    seen = union > 0
    return {"pooled": float(inter.sum() / max(union.sum(), 1)),
            "frame_mean": float((inter[seen] / union[seen]).mean()) if seen.any() else 1.0}


def compare(pl: PerceptionLabels, truth: dict[str, np.ndarray], ok_traj: np.ndarray
            ) -> dict[str, Any]:
    """Metrics of perception labels against analytic ones (see the module docstring).

    Args:
      pl: the perception labels [N, T].
      truth: analytic "mask_m", "mask_e" [N, T, H, W] bool, "flow_e" [N, T, H, W, 2] px per
        frame, object body "xpos" [N, T, 3] and "xquat" [N, T, 4], "contact" (the simulator's
        label), "contact_true" (geometric, or None where there is none: the contact
        metrics are then "n/a"), "contact_model" and "contact_fd" (F/T labels computed
        here) [N, T] bool.
      ok_traj: [N] bool, trajectories the simulator did not flag.

    Returns:
      A JSON-ready dict.
    """
    ok = np.asarray(ok_traj, bool)
    me_t, me_p = np.asarray(truth["mask_e"])[ok], np.asarray(pl.mask_e)[ok]
    mm_t, mm_p = np.asarray(truth["mask_m"])[ok], np.asarray(pl.mask_m)[ok]
    fe_t, fe_p = np.asarray(truth["flow_e"], np.float64)[ok], np.asarray(pl.flow_e)[ok]
    epe = np.linalg.norm(fe_p - fe_t, axis=-1)
    common = me_t & me_p
    vis = np.asarray(truth["mask_e"]).any(axis=(-2, -1))
    # agreement with the geometric contact only where there is one (none: "n/a")
    geo = None if truth.get("contact_true") is None else np.asarray(truth["contact_true"])[ok]
    agree = {k: "n/a" if geo is None else float((np.asarray(truth[k])[ok] == geo).mean())
             for k in ("contact", "contact_model", "contact_fd")}
    return {
        "mask_iou": _iou(me_p, me_t), "manip_iou": _iou(mm_p, mm_t),
        "flow_epe_px": float(epe[me_t].mean()) if me_t.any() else float("nan"),
        "flow_epe_common_px": float(epe[common].mean()) if common.any() else float("nan"),
        "flow_mean_px": float(np.linalg.norm(fe_t, axis=-1)[me_t].mean()) if me_t.any()
        else float("nan"),
        **_pose_errors(pl, truth["xpos"], truth["xquat"], vis, ok),
        "contact_agree": agree, "contact_rate": "n/a" if geo is None else float(geo.mean()),
        "object_px_max": int(np.asarray(pl.n_points)[ok].max()),
        "object_px_true_max": int(me_t.sum(axis=(-2, -1)).max()),
        "n_traj": int(ok.sum()), "frames": int(ok.sum() * me_t.shape[1]),
    }


def simulate_truth(config: Config, n_traj: int, seed: int):
    """(scene, rscene, traj, frames) of `n_traj` simulated and rendered trajectories."""
    scene = build_scene(config.sim)
    rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
    traj = simulate(jax.random.key(seed), config.sim, n_traj, config.data.n_frames,
                    on_failure="ignore")
    return scene, rscene, traj, render_trajectories(rscene, traj)


def validate(config: Config, pcfg: PerceptionConfig, noise: DepthNoiseConfig, n_traj: int,
             seed: int = 0) -> dict[str, Any]:
    """Simulates, relabels from depth + proprioception + F/T, and compares (one object).

    Returns:
      `compare`'s metrics plus "timing_s" {"simulate", "label"}.

    Raises:
      ValueError: if the scene has more than one object (the labeller tracks one rigid body).
    """
    if len(config.sim.objects) != 1:
        raise ValueError(f"config.sim.objects: perception labels track one object, the config "
                         f"has {len(config.sim.objects)}")
    t0 = time.perf_counter()
    scene, rscene, traj, frames = simulate_truth(config, n_traj, seed)
    jax.block_until_ready(frames.depth_m)
    t_sim = time.perf_counter() - t0
    cam = rscene.camera
    key = jax.random.key(seed + 1)
    k_scan, k_frames = jax.random.split(key)
    prescan = simulated_prescan(k_scan, rscene, scene.model, noise, pcfg.prescan_frames)
    depth = noisy_depths(k_frames, noise, frames.depth_m, cam.fy)
    rig = make_rig(scene, rscene)
    lab = make_labeler(rig, prescan, pcfg, config.sim.frame_dt)
    adr, dadr = joint_addresses(scene)
    t1 = time.perf_counter()
    pl = label_trajectories(lab, depth, traj.qpos[..., adr], traj.qvel[..., dadr])
    jax.block_until_ready(pl.flow_e)
    t_label = time.perf_counter() - t1
    b = int(scene.object_bodies[0])
    dt = config.sim.frame_dt
    mass = float(scene.model.body_mass[scene.finger_body])
    acc = jax.jit(jax.vmap(jax.vmap(lambda q, v, u: free_acceleration(rig, q, v, u))))(
        traj.qpos[..., adr], traj.qvel[..., dadr], traj.ctrl)
    truth = {"mask_m": frames.mask_m, "mask_e": frames.mask_e,
             "flow_e": np.asarray(frames.flow_e_px_per_s) * dt,
             "xpos": np.asarray(traj.xpos[:, :, b]), "xquat": np.asarray(traj.xquat[:, :, b]),
             "contact": traj.contact, "contact_true": traj.contact_true,
             "contact_model": contact_from_ft(traj.force, pl.site_xmat, acc, mass,
                                              pcfg.contact_threshold_n),
             "contact_fd": contact_from_ft(traj.force, pl.site_xmat,
                                           fd_acceleration(pl.finger_com_vel, dt), mass,
                                           FD_THRESHOLD_N)}
    ok = np.asarray(traj.status) == 0
    out = compare(pl, truth, ok)
    out["flow_epe_fd_truth_px"] = _fd_truth_epe(cam, frames, truth, ok, dt)
    out["timing_s"] = {"simulate": t_sim, "label": t_label}
    return out


def _fd_truth_epe(cam, frames, truth, ok, dt: float) -> float:
    """EPE of central differences of the exact poses (clean depth, analytic mask)."""
    rot, trans = true_motions(truth["xpos"], truth["xquat"])
    n, t = rot.shape[0], rot.shape[1] + 1
    known = Motion(jnp.asarray(rot, jnp.float32), jnp.asarray(trans, jnp.float32),
                   jnp.ones((n, t - 1), bool))
    none = identity_motion((n, 1))
    cat = lambda a, b: jnp.concatenate([a, b], axis=1)  # noqa: E731
    prev, nxt = jax.tree.map(cat, none, known), jax.tree.map(cat, known, none)
    pts, _ = depth_to_points(cam, frames.depth_m)
    mask = jnp.asarray(truth["mask_e"])
    flow, _ = jax.jit(jax.vmap(jax.vmap(
        lambda p, m, a, b: object_flow(cam, p, m, a, b, dt))))(pts, mask, prev, nxt)
    m = np.asarray(mask)[ok]
    err = np.linalg.norm(np.asarray(flow)[ok] - np.asarray(truth["flow_e"])[ok], axis=-1)
    return float(err[m].mean()) if m.any() else float("nan")


def validation_config(size: str, resolution: int = 64) -> Config:
    """The validation's Config: default sim, resolution x resolution frames, SIZES[size]
    trajectories."""
    sz = SIZES[size]
    return Config(render=RenderConfig(width=resolution, height=resolution, chunk=1024),
                  data=DataConfig(n_traj=sz["n_traj"], n_frames=sz["n_frames"]))


def compare_datasets(src_dir: str | Path, relabelled_dir: str | Path) -> dict[str, Any]:
    """The object masks of a relabelled dataset against its source's analytic ones.

    Args:
      src_dir: a dataset of `contactjax generate`; relabelled_dir: `contactjax label
        --from-dataset src_dir` of it.

    Returns:
      {"mask_iou": {"pooled", "frame_mean"}, "frames", "visible_frames", "object_px_mean"
      (analytic pixels per visible frame), "missed_px_per_visible_frame",
      "extra_px_per_visible_frame", "empty_where_visible"} over the trajectories the simulator
      did not flag, both splits.

    Raises:
      FileNotFoundError / ManifestMismatchError / CorruptShardError: as the dataset reader.
    """
    src = sh.load_manifest(Path(src_dir))
    if src is None:
        raise FileNotFoundError(f"{Path(src_dir) / sh.MANIFEST}: no dataset manifest here")
    config = from_dict(Config, src["config"])
    truth, mine = [], []
    for split in sh.SPLITS:
        if src["splits"][split]["n_traj"] == 0:
            continue
        for (_, a), (_, b) in zip(sh.open_dataset(src_dir, config, split).records(),
                                  sh.open_dataset(relabelled_dir, config, split).records(),
                                  strict=True):
            ok = a["status"] == 0
            truth.append(a["mask_e"][ok].astype(bool))
            mine.append(b["mask_e"][ok].astype(bool))
    t, m = np.concatenate(truth), np.concatenate(mine)
    t, m = t.reshape(-1, *t.shape[2:]), m.reshape(-1, *m.shape[2:])
    vis = t.any(axis=(-2, -1))
    n_vis = max(int(vis.sum()), 1)
    return {"mask_iou": _iou(m, t), "frames": int(t.shape[0]), "visible_frames": int(vis.sum()),
            "object_px_mean": float(t.sum(axis=(-2, -1))[vis].mean()) if vis.any() else 0.0,
            "missed_px_per_visible_frame": float((t & ~m).sum() / n_vis),
            "extra_px_per_visible_frame": float((m & ~t).sum() / n_vis),
            "empty_where_visible": int((vis & ~m.any(axis=(-2, -1))).sum())}


def goal_rows(results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per noise setting (keys "none", "kinect", or "none@32" at another image size):
    the measured values next to the issue's goals."""
    rows = []
    for name, r in results.items():
        noise, _, res = name.partition("@")
        g = GOALS.get(noise, {})
        row = {"noise": noise, "res": res or "64", "mask_iou": r["mask_iou"]["pooled"],
               "mask_iou_frame": r["mask_iou"]["frame_mean"],
               "manip_iou": r["manip_iou"]["pooled"], "flow_epe_px": r["flow_epe_px"],
               "epe_common_px": r["flow_epe_common_px"], "pose_mm": r["pose_mm"]["mean"],
               "pose_mm_p95": r["pose_mm"]["p95"], "pose_deg": r["pose_deg"]["mean"],
               "pose_deg_p95": r["pose_deg"]["p95"], "icp_iters": r["icp_iters_mean"],
               "epe_fd_truth_px": r["flow_epe_fd_truth_px"],
               "contact_model": r["contact_agree"]["contact_model"],
               "contact_sim": r["contact_agree"]["contact"]}
        if g:
            row["goals_met"] = (row["mask_iou"] >= g["mask_iou"]
                                and row["flow_epe_px"] <= g["flow_epe_px"]
                                and row["pose_mm"] <= g["pose_mm"]
                                and row["pose_deg"] <= g["pose_deg"])
        rows.append(row)
    return rows

