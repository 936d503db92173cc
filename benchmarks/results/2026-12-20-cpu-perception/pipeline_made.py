"""Per-pair ICP errors of the labelling pipeline on the perception tests' hand-made trajectory
(tests/perception/conftest.py: 5 frames at 64x64, the box moving 1.68 mm and turning 0.57 deg
per frame), with the defaults and with point-to-plane alone on cleaner normals, at the box's
starting yaw of 0.1 rad (three faces in view) and 0.3 rad (one side nearly edge-on).

    PYTHONPATH=. python benchmarks/results/2026-12-20-cpu-perception/pipeline_made.py OUT.json
"""
import json
import sys

import numpy as np

from contactjax.config import PerceptionConfig
from contactjax.perception.manipulator import make_rig
from contactjax.perception.pipeline import label_trajectories, make_labeler
from contactjax.perception.pointcloud import prescan_from_depths, render_prescan_depth
from contactjax.perception.validate import true_motions
from tests.perception.conftest import DT, make_trajectory

SETTINGS = {"defaults": {},
            "point_weight 0, >= 2 quadrants within 10 deg":
                {"point_weight": 0.0, "normal_min_quadrants": 2, "normal_agree_deg": 10.0}}


def angle_deg(rot):
    return np.degrees(np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


out = {}
for yaw0 in (0.1, 0.3):
    made = make_trajectory(64, yaw0)
    rig = make_rig(made.scene, made.rscene)
    prescan = prescan_from_depths(rig.rscene.camera, render_prescan_depth(
        made.rscene, made.scene.model)[None])
    rot_t, _ = true_motions(made.obj_xpos[None], made.obj_xquat[None])
    x = made.obj_xpos
    true_mm = 1e3 * np.linalg.norm(x[1:] - x[:-1], axis=-1)
    true_deg = angle_deg(rot_t[0])
    for name, over in SETTINGS.items():
        lab = make_labeler(rig, prescan, PerceptionConfig(**over), DT)
        pl = label_trajectories(lab, made.frames.depth_m[None], made.joints[None],
                                made.joint_vel[None])
        rot = np.asarray(pl.motion.rot[0], np.float64)
        moved = np.einsum("tij,tj->ti", rot, x[:-1]) + np.asarray(pl.motion.trans[0], np.float64)
        err_mm = 1e3 * np.linalg.norm(moved - x[1:], axis=-1)
        err_deg = angle_deg(rot @ np.swapaxes(rot_t[0], -1, -2))
        out[f"yaw0={yaw0}: {name}"] = {
            "settings": over, "true_mm": true_mm.tolist(), "true_deg": true_deg.tolist(),
            "err_mm": err_mm.tolist(), "err_deg": err_deg.tolist(),
            "max_fraction_mm": float((err_mm / true_mm).max()),
            "max_fraction_deg": float((err_deg / true_deg).max())}
        print(f"yaw0={yaw0} {name}: mm {np.round(err_mm, 3)} deg {np.round(err_deg, 3)}",
              flush=True)
json.dump(out, open(sys.argv[1], "w"), indent=2)
