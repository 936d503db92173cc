"""Perception's configs (contactjax/perception): labels from RGB-D + proprioception, a
depth-noise model for simulated frames and the settings of segmentation, ICP and flow."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from contactjax.config._fields import check_fields, choice, flag, integer, real

DEPTH_NOISE_PRESETS = ("none", "kinect")
ICP_METHODS = ("point_to_plane", "point_to_point")
ICP_ASSOCIATIONS = ("nearest", "projective")
CONTACT_ACCELERATIONS = ("model", "fd")


@dataclass(frozen=True)
class DepthNoiseConfig:
    """A depth-sensor noise model for simulated depth (perception/noise.py); off by default.

    axial: sigma_z(z) = axial_a_m + axial_b_per_m * (z - axial_z0_m)^2 metres (Nguyen et al.
      2012 for the Kinect: 0.0012 + 0.0019 (z - 0.4)^2).
    lateral: near depth edges a pixel takes the depth of a neighbour displaced by a Gaussian of
      std lateral_native_px * fy / native_fy_px pixels of this image (a sensor with focal length
      native_fy_px jitters edges by lateral_native_px of its own pixels; Nguyen et al.: ~0.8).
    dropout: each pixel is lost with probability `dropout`, an edge pixel with `edge_dropout`;
      `n_holes` discs of radius hole_radius_px per frame are lost too; hole_radius_px is in
      pixels of an image ref_height_px high and follows the image size (H / ref_height_px).
    quantisation: disparity steps of a structured-light sensor, a depth step of
      disparity_step_per_m * z^2 metres (Khoshelham & Elberink 2012: 1/8 px of disparity at
      b f = 0.075 m * 585 px gives 0.00285), then uniform steps of quant_step_m (a uint16 depth
      map in millimetres: 0.001). 0 turns a term off.
    """

    enabled: bool = flag(False)
    axial_a_m: float = real(0.0012, ge=0.0, le=1.0)
    axial_b_per_m: float = real(0.0019, ge=0.0, le=1.0)
    axial_z0_m: float = real(0.4, ge=0.0, le=100.0)
    lateral_native_px: float = real(0.8, ge=0.0, le=100.0)
    native_fy_px: float = real(585.0, ge=1.0, le=1e5)
    edge_threshold_m: float = real(0.01, gt=0.0, le=10.0)
    dropout: float = real(0.0, ge=0.0, le=1.0)
    edge_dropout: float = real(0.0, ge=0.0, le=1.0)
    n_holes: int = integer(0, ge=0, le=1024)
    hole_radius_px: float = real(1.0, ge=0.0, le=1e3)
    disparity_step_per_m: float = real(0.0, ge=0.0, le=1.0)
    quant_step_m: float = real(0.0, ge=0.0, le=1.0)
    ref_height_px: int = integer(64, ge=1, le=1 << 16)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class PerceptionConfig:
    """Segmentation, ICP and flow of perception labels (contactjax/perception).

    Segmentation: a point is new where it lies farther than change_threshold_m from every
      pre-scan point in its (2 window_px + 1)^2 pixel window and in front of the pre-scan
      surface; points within manip_tol_m of the rendered manipulator belong to it; neighbouring
      pixels join one cluster when their depths differ by less than continuity_m; clusters of
      fewer than min_cluster_px pixels are dropped (keep_largest: only the largest is kept);
      fill_missing adds pixels without a depth return that touch the mask on two sides.
    ICP: at most max_points points per frame, `icp_method` with `association`, correspondences
      farther than max_dist_m rejected, stopped when an update moves less than tol_m and turns
      less than tol_rad or after max_iters; fewer than min_points inliers is a failure.
      (more object pixels than max_points are subsampled evenly).
      point_weight adds that fraction of the point-to-point cost to point-to-plane (it keeps
      directions that no visible plane constrains determined).
    Normals (pointcloud.grid_normals): a pixel's normal is the mean of its grid quadrants',
      kept where at least normal_min_quadrants of them have both neighbours on the surface and
      every two agree within normal_agree_deg. A single quadrant (the default) can give a
      pixel at a box's corner a normal that mixes two faces; two quadrants within 10 deg give
      exact normals on noise-free depth, but the defaults gave the better flow labels over the
      validation set, with Kinect-like noise too (benchmarks/RESULTS.md).
    Pre-scan: prescan_frames noisy frames of the empty workspace, per-pixel median.
    Pixels: window_px and min_cluster_px are given for an image ref_height_px high (the
      defaults were chosen at 64x64) and follow the image size: `at_height(H)` gives window_px
      * H / ref_height_px and min_cluster_px * (H / ref_height_px)^2 (a length and an area),
      rounded, as the labeller uses them. At 32x32 the unscaled 4-pixel minimum dropped the
      small fragments that a box's faces split into, ~3 of its ~24 pixels (issue 32).
    chunk: frames (and frame pairs) labelled per vectorized step (bounds memory).
    Contact (recordings): |F_c| > contact_threshold_n, the finger's acceleration from its
      dynamics model without contact ("model") or from frame-rate finite differences ("fd");
      perception/contact.py.
    """

    change_threshold_m: float = real(0.003, gt=0.0, le=1.0)
    window_px: int = integer(1, ge=0, le=8)
    manip_tol_m: float = real(0.01, ge=0.0, le=1.0)
    continuity_m: float = real(0.03, gt=0.0, le=10.0)
    min_cluster_px: int = integer(4, ge=1, le=1 << 24)
    keep_largest: bool = flag(False)
    fill_missing: bool = flag(True)
    max_points: int = integer(256, ge=8, le=1 << 20)
    icp_method: str = choice("point_to_plane", ICP_METHODS)
    association: str = choice("nearest", ICP_ASSOCIATIONS)
    max_iters: int = integer(30, ge=1, le=10000)
    tol_m: float = real(1e-6, gt=0.0, le=1.0)
    tol_rad: float = real(1e-6, gt=0.0, le=1.0)
    max_dist_m: float = real(0.02, gt=0.0, le=10.0)
    min_points: int = integer(6, ge=3, le=1 << 20)
    point_weight: float = real(0.05, ge=0.0, le=1e3)
    normal_agree_deg: float = real(20.0, gt=0.0, le=90.0)
    normal_min_quadrants: int = integer(1, ge=1, le=4)
    prescan_frames: int = integer(16, ge=1, le=4096)
    chunk: int = integer(1024, ge=1, le=1 << 24)
    contact_accel: str = choice("model", CONTACT_ACCELERATIONS)
    contact_threshold_n: float = real(0.1, gt=0.0, le=100.0)
    ref_height_px: int = integer(64, ge=1, le=1 << 16)

    def at_height(self, height_px: int) -> PerceptionConfig:
        """These settings for images `height_px` high: the pixel parameters scaled (a window's
        half-width as a length, a cluster's size as an area), rounded half up, the cluster
        size at least 1; ref_height_px becomes height_px."""
        if not isinstance(height_px, int) or isinstance(height_px, bool) or height_px < 1:
            raise ValueError(f"height_px={height_px!r} is invalid; expected an integer >= 1")
        s = height_px / self.ref_height_px
        return dataclasses.replace(
            self, window_px=min(8, math.floor(self.window_px * s + 0.5)),
            min_cluster_px=max(1, math.floor(self.min_cluster_px * s * s + 0.5)),
            ref_height_px=height_px)

    def __post_init__(self):
        check_fields(self)


def depth_noise_preset(name: str) -> DepthNoiseConfig:
    """'none' (the default: off) or 'kinect' (a Kinect v1-like sensor, see DepthNoiseConfig).

    Where the kinect numbers come from: the axial and lateral noise from Nguyen et al. 2012's
    measurements and the disparity step from Khoshelham & Elberink 2012 (sources); the
    dropout (0.5% of pixels, 10% at depth edges) and the one hole of radius 1 px (at 64 rows)
    per frame are assumptions, neither from a source nor measured on a sensor
    (tests/perception/test_perception_geometry.py checks that they are applied as stated).
    """
    if name == "none":
        return DepthNoiseConfig()
    if name == "kinect":
        return DepthNoiseConfig(enabled=True, dropout=0.005, edge_dropout=0.1, n_holes=1,
                                hole_radius_px=1.0, disparity_step_per_m=0.00285,
                                quant_step_m=0.001)
    raise ValueError(f"noise={name!r} is unknown; expected one of {list(DEPTH_NOISE_PRESETS)}")


def perception_preset(noise: str) -> PerceptionConfig:
    """The perception settings for depth of the named noise preset ('none' or 'kinect')."""
    depth_noise_preset(noise)  # validates the name
    if noise == "kinect":
        return PerceptionConfig(change_threshold_m=0.008, manip_tol_m=0.015)
    return PerceptionConfig()
