"""contactjax.perception: labels from RGB-D + proprioception, for recordings of a real robot.

    from contactjax.perception import make_rig, make_labeler, label_trajectories
    rig = make_rig(scene, rscene)                        # manipulator: meshes + kinematics
    prescan = prescan_from_depths(camera, empty_depths)  # [M, H, W] of the empty workspace
    lab = make_labeler(rig, prescan, PerceptionConfig(), frame_dt)
    pl = label_trajectories(lab, depth, joint_qpos, joint_qvel)   # [N, T, ...]
    pl.mask_m, pl.mask_e, pl.flow_m, pl.flow_e                    # like the analytic labels

Modules: pointcloud (back-projection, normals, pre-scan), segmentation (change detection,
clusters), icp (Kabsch, point-to-plane, correspondences, convergence), flow (motions to image
flow), noise (a Kinect-like depth noise model), manipulator (mask and flow from proprioception),
contact (the F/T contact label), pipeline (all of it over trajectories), recording (the on-disk
format of a recording), relabel (recordings and simulated datasets to shards), validate
(perception vs analytic labels), commands (`contactjax label`).
"""

from contactjax.perception.flow import Motion, object_flow
from contactjax.perception.icp import IcpResult, PointSet, kabsch, select_points
from contactjax.perception.manipulator import ManipulatorRig, forward_kinematics, make_rig
from contactjax.perception.noise import add_depth_noise, noisy_depths
from contactjax.perception.pipeline import (
    Labeler,
    PerceptionLabels,
    label_trajectories,
    make_labeler,
)
from contactjax.perception.pointcloud import (
    Cloud,
    Prescan,
    depth_to_points,
    make_cloud,
    prescan_from_depths,
    render_prescan_depth,
)
from contactjax.perception.recording import Recording, RecordingError, open_recording
from contactjax.perception.segmentation import Segmentation, connected_components, segment_object

__all__ = [
    "Cloud", "IcpResult", "Labeler", "ManipulatorRig", "Motion", "PerceptionLabels", "PointSet",
    "Prescan", "Recording", "RecordingError", "Segmentation", "add_depth_noise",
    "connected_components", "depth_to_points", "forward_kinematics", "kabsch",
    "label_trajectories", "make_cloud", "make_labeler", "make_rig", "noisy_depths",
    "object_flow", "open_recording", "prescan_from_depths", "render_prescan_depth",
    "segment_object", "select_points",
]
