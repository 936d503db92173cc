"""contactjax.render: labelled RGB-D frames of the MJX pusher scene, rasterized in pure JAX.

Typical use (the data stage):

    from contactjax.render import make_render_scene, render_trajectories
    rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
    frames = render_trajectories(rscene, traj)   # traj: sim.rollout.Trajectories [N, T]
    frames.rgb              # [N, T, H, W, 3] uint8
    frames.depth_m          # [N, T, H, W] float32 z-depth (m), 0 = no surface
    frames.mask_m, mask_e   # [N, T, H, W] bool: manipulator / object masks (I_m^s, I_e^s)
    frames.flow_m_px_per_s  # [N, T, H, W, 2] (du, dv) px/s inside mask_m (I_m^f), else 0
    frames.flow_px_per_frame(config.sim.frame_dt)   # (flow_m, flow_e) in px per frame
    frames.contact          # [N, T] bool, carried from the simulator

Modules: camera (pinhole model, projections, projection Jacobian), meshes (size-linear triangle
table), raster (homogeneous z-buffer rasterizer, Lambert shading), labels (masks, flow, batching).
"""

from contactjax.render.camera import (
    Camera,
    backproject,
    camera_from_model,
    camera_from_pose,
    project,
    projection_jacobian,
)
from contactjax.render.labels import (
    Frames,
    FrameState,
    RenderScene,
    frame_state_from_mjdata,
    image_channels,
    make_render_scene,
    object_visibility,
    render_frame,
    render_states,
    render_trajectories,
)
from contactjax.render.meshes import MeshTable, build_mesh_table

__all__ = [
    "Camera", "FrameState", "Frames", "MeshTable", "RenderScene", "backproject",
    "build_mesh_table", "camera_from_model", "camera_from_pose", "frame_state_from_mjdata",
    "image_channels", "make_render_scene", "object_visibility", "project", "projection_jacobian",
    "render_frame", "render_states", "render_trajectories",
]
