"""Point clouds, normals, the pre-scan, segmentation, depth noise and flow: against analytic
values, numpy/scipy references and statistics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from contactjax.config import DepthNoiseConfig, PerceptionConfig, depth_noise_preset
from contactjax.perception import noise as N
from contactjax.perception import pointcloud as P
from contactjax.perception import segmentation as S
from contactjax.perception.flow import Motion, object_flow, point_velocity
from contactjax.render.camera import camera_from_pose, project, projection_jacobian

# A camera 1 m above the table looking straight down (MuJoCo: camera axes = world axes).
CAM = camera_from_pose([0.0, 0.0, 1.0], np.eye(3), 50.0, 24, 20)


def _plane_depth(cam, n, d):
    """z-depth of the plane n . p = d seen by `cam` (float64 ray casting)."""
    rot, trans = np.asarray(cam.rot, np.float64), np.asarray(cam.trans, np.float64)
    c = -rot.T @ trans
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    ray_c = np.stack([(jj - float(cam.cx)) / float(cam.fx), (ii - float(cam.cy)) / float(cam.fy),
                      np.ones_like(jj)], -1)
    ray_w = ray_c @ rot
    s = (d - n @ c) / (ray_w @ n)
    return s  # ray_c has z = 1, so the ray parameter is the z-depth


def test_depth_to_points_inverts_projection():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, (20, 24)).astype(np.float32)
    depth[3, 4] = 0.0
    pts, valid = P.depth_to_points(CAM, jnp.asarray(depth))
    uv, z = project(CAM, pts)
    jj, ii = np.meshgrid(np.arange(24) + 0.5, np.arange(20) + 0.5)
    ok = np.asarray(valid)
    assert not ok[3, 4] and ok.sum() == 20 * 24 - 1
    np.testing.assert_allclose(np.asarray(uv)[ok], np.stack([jj, ii], -1)[ok], atol=1e-3)
    np.testing.assert_allclose(np.asarray(z)[ok], depth[ok], rtol=1e-5)


def test_grid_normals_of_a_tilted_plane_are_its_normal():
    n = np.array([0.2, -0.3, 1.0])
    n /= np.linalg.norm(n)
    depth = _plane_depth(CAM, n, 0.05)
    pts, valid = P.depth_to_points(CAM, jnp.asarray(depth, jnp.float32))
    nrm, ok = P.grid_normals(CAM, pts, valid, 0.2)  # pixels are ~5 cm apart here
    ok = np.asarray(ok)
    assert ok.all()  # the border keeps the quadrants inside the image
    np.testing.assert_allclose(np.asarray(nrm)[ok], np.broadcast_to(n, (ok.sum(), 3)), atol=1e-3)


def test_grid_normals_drop_a_crease():
    # a roof: two planes meeting along the image's middle column
    depth = _plane_depth(CAM, np.array([0.0, 0.0, 1.0]), 0.0)
    jj = np.arange(24)[None, :].repeat(20, 0)
    depth = depth - 0.02 * np.abs(jj - 11.5)
    pts, valid = P.depth_to_points(CAM, jnp.asarray(depth, jnp.float32))
    _, ok = P.grid_normals(CAM, pts, valid, 0.2)
    ok = np.asarray(ok)
    assert not ok[5:15, 11:13].any() and ok[5:15, 3:9].all()


def test_grid_normals_need_two_quadrants_to_see_a_crease():
    # issue 32: a pixel whose only usable quadrant spans the crease (its up and left
    # neighbours have no return) got a normal mixing both planes, accepted for lack of a
    # second quadrant to disagree with
    depth = _plane_depth(CAM, np.array([0.0, 0.0, 1.0]), 0.0)
    jj = np.arange(24)[None, :].repeat(20, 0)
    depth = depth - 0.002 * np.abs(jj - 11.5)  # a shallow roof: its planes 8 deg apart
    depth[9, 11] = depth[10, 10] = 0.0
    pts, valid = P.depth_to_points(CAM, jnp.asarray(depth, jnp.float32))
    one_n, one = P.grid_normals(CAM, pts, valid, 0.2, 20.0, min_quadrants=1)
    _, two = P.grid_normals(CAM, pts, valid, 0.2, 20.0, min_quadrants=2)
    left = np.asarray(one_n)[10, 5]  # the left plane's normal, from a pixel inside it
    assert bool(one[10, 11]) and np.degrees(np.arccos(np.clip(
        np.dot(np.asarray(one_n)[10, 11], left), -1, 1))) > 2.0
    assert not bool(two[10, 11])
    assert np.asarray(two)[5:15, 3:9].all()  # inside a plane every quadrant agrees


def test_prescan_median_ignores_missing_returns():
    rng = np.random.default_rng(1)
    d = rng.uniform(0.8, 1.2, (5, 20, 24)).astype(np.float32)
    d[:2, 0, 0] = 0.0  # 3 of 5 returns: the median of those
    d[:3, 1, 1] = 0.0  # 2 of 5: no pre-scan point
    ps = P.prescan_from_depths(CAM, jnp.asarray(d))
    ref = np.median(d, axis=0)
    ref[0, 0] = np.median(d[2:, 0, 0])
    ref[1, 1] = 0.0
    np.testing.assert_allclose(np.asarray(ps.depth_m), ref, rtol=1e-6)
    assert not bool(ps.valid[1, 1]) and bool(ps.valid[0, 0])
    with pytest.raises(ValueError, match=r"depths_m: expected shape \[N, 20, 24\]"):
        P.prescan_from_depths(CAM, jnp.zeros((20, 24)))


def test_connected_components_match_scipy_label():
    rng = np.random.default_rng(2)
    mask = ndimage.binary_opening(rng.uniform(size=(20, 24)) < 0.55)
    pts = jnp.zeros((20, 24, 3))  # one flat point: every neighbour is continuous
    lab, rounds = jax.jit(S.connected_components, static_argnums=2)(jnp.asarray(mask), pts, 0.01)
    lab = np.asarray(lab)
    ref, n = ndimage.label(mask)  # 4-connectivity
    assert n > 3 and int(rounds) >= 1
    for k in range(1, n + 1):
        comp = ref == k
        assert len(np.unique(lab[comp])) == 1
        assert lab[comp][0] == np.flatnonzero(comp.reshape(-1))[0]  # the smallest flat index
    assert (lab[~mask] == 20 * 24).all()
    keep = np.asarray(S.filter_clusters(jnp.asarray(lab), 5, False))
    sizes = ndimage.sum(mask, ref, range(1, n + 1))
    np.testing.assert_array_equal(keep, np.isin(ref, 1 + np.flatnonzero(sizes >= 5)))
    largest = np.asarray(S.filter_clusters(jnp.asarray(lab), 1, True))
    np.testing.assert_array_equal(largest, ref == 1 + np.argmax(sizes))


def test_connected_components_split_at_a_depth_jump():
    mask = np.zeros((20, 24), bool)
    mask[4:12, 4:16] = True
    depth = np.full((20, 24), 1.0, np.float32)
    depth[:, 10:] = 0.9  # the right part 10 cm nearer
    pts, _ = P.depth_to_points(CAM, jnp.asarray(depth))
    lab, _ = S.connected_components(jnp.asarray(mask), pts, 0.08)  # pixels ~5 cm apart
    lab = np.asarray(lab)
    assert len(np.unique(lab[mask])) == 2
    assert len(np.unique(lab[4:12, 4:10])) == 1 and len(np.unique(lab[4:12, 10:16])) == 1


def test_segment_object_finds_a_box_on_the_table_and_not_the_manipulator():
    table = _plane_depth(CAM, np.array([0.0, 0.0, 1.0]), 0.0).astype(np.float32)
    prescan = P.prescan_from_depths(CAM, jnp.asarray(table[None]))
    frame = table.copy()
    frame[6:11, 5:12] = 0.94  # a box top 6 cm above the table
    frame[12:15, 15:19] = 0.9  # the manipulator, rendered from proprioception
    frame[1, 20] = 0.95  # one stray pixel: a cluster too small to keep
    frame[8, 8] = frame[6, 11] = 0.0  # lost returns inside and on the edge of the box
    frame[17, 2] = 0.0  # and one on the table
    manip = np.zeros_like(frame)
    manip[12:15, 15:19] = 0.9
    mpts, mvalid = P.depth_to_points(CAM, jnp.asarray(manip))
    cloud = P.make_cloud(CAM, jnp.asarray(frame), 0.08)
    seg = S.segment_object(cloud, jnp.asarray(frame), prescan, mpts, mvalid,
                           PerceptionConfig(min_cluster_px=3, continuity_m=0.08))
    truth = np.zeros_like(frame, bool)
    truth[6:11, 5:12] = True
    np.testing.assert_array_equal(np.asarray(seg.mask_e), truth)
    assert bool(seg.changed[1, 20]) and not bool(seg.mask_e[1, 20])
    assert not bool(seg.changed[8, 8])  # filled back by fill_missing, not detected
    nofill = S.segment_object(cloud, jnp.asarray(frame), prescan, mpts, mvalid, PerceptionConfig(
        min_cluster_px=3, continuity_m=0.08, fill_missing=False))
    np.testing.assert_array_equal(np.asarray(nofill.mask_e), truth & (frame > 0))
    # a point behind the pre-scan surface (a hole in the table) is not matter in free space
    deeper = table.copy()
    deeper[2:5, 2:5] += 0.05
    seg = S.segment_object(P.make_cloud(CAM, jnp.asarray(deeper), 0.03), jnp.asarray(deeper),
                           prescan, mpts, jnp.zeros_like(mvalid), PerceptionConfig())
    assert not np.asarray(seg.mask_e).any()
    iou = S.mask_iou(jnp.asarray(truth), jnp.asarray(truth))
    assert float(iou) == 1.0


def test_depth_noise_is_keyed_and_off_by_default():
    depth = jnp.full((64, 64), 1.2, jnp.float32)
    np.testing.assert_array_equal(np.asarray(N.add_depth_noise(
        jax.random.key(0), DepthNoiseConfig(), depth, 50.0)), np.asarray(depth))
    cfg = DepthNoiseConfig(enabled=True)
    a = N.noisy_depths(jax.random.key(1), cfg, jnp.broadcast_to(depth, (8, 64, 64)), 50.0)
    b = N.noisy_depths(jax.random.key(1), cfg, jnp.broadcast_to(depth, (8, 64, 64)), 50.0)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    c = N.noisy_depths(jax.random.key(2), cfg, jnp.broadcast_to(depth, (8, 64, 64)), 50.0)
    assert not np.array_equal(np.asarray(a), np.asarray(c))


def _nguyen_axial_sigma_m(z_m):
    """Nguyen, Izadi & Lovell 2012 (3DIMPVT), eq. for the Kinect's axial noise at 10-60 deg:
    sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 metres, typed from the paper, not the config."""
    return 0.0012 + 0.0019 * (np.asarray(z_m) - 0.4) ** 2


@pytest.mark.parametrize("z", [0.6, 1.0, 1.8, 3.0])
def test_kinect_axial_noise_follows_nguyen_et_al_over_depth(z):
    # issue 32: only 1.2 m was checked, against the config's own constants. The kinect
    # preset's axial model without its quantisation (a separate, second term) at 4 depths.
    k = depth_noise_preset("kinect")
    axial = DepthNoiseConfig(enabled=True, axial_a_m=k.axial_a_m, axial_b_per_m=k.axial_b_per_m,
                             axial_z0_m=k.axial_z0_m, lateral_native_px=0.0)
    depth = jnp.full((16, 64, 64), z, jnp.float32)
    a = np.asarray(N.noisy_depths(jax.random.key(5), axial, depth, 50.0), np.float64)
    sigma = _nguyen_axial_sigma_m(z)
    # 65536 samples: the sample std is within 1.5% of sigma with ~99.99% probability
    assert np.std(a) == pytest.approx(sigma, rel=0.015)
    assert abs(np.mean(a) - z) < 4 * sigma / np.sqrt(a.size)


def _rounded_normal_var(sigma):
    """Variance of round(sigma * N(0, 1)) (the jitter's whole-pixel offsets), by summation."""
    from scipy.stats import norm

    k = np.arange(-60, 61)
    p = norm.cdf((k + 0.5) / sigma) - norm.cdf((k - 0.5) / sigma)
    return float(np.sum(p * k ** 2))


@pytest.mark.parametrize("native_px, fy", [(0.8, 585.0), (0.8, 2 * 585.0), (3.0, 50.0)])
def test_lateral_jitter_has_its_stated_sigma(native_px, fy):
    # issue 32: the lateral sigma is lateral_native_px at the sensor's own focal length
    # (Nguyen et al. 2012: ~0.8 of its pixels), scaled by fy / native_fy_px in this image. A
    # ramp of 2 cm per column makes every pixel an edge and turns the column it took its
    # depth from into a depth, so the offsets are read back exactly.
    cfg = DepthNoiseConfig(enabled=True, axial_a_m=0.0, axial_b_per_m=0.0,
                           lateral_native_px=native_px, native_fy_px=585.0)
    w = 96
    ramp = 1.0 + 0.02 * np.arange(w, dtype=np.float32)
    depth = jnp.broadcast_to(jnp.asarray(ramp), (32, 64, w))
    out = np.asarray(N.noisy_depths(jax.random.key(6), cfg, depth, fy), np.float64)
    cols = np.rint((out - 1.0) / 0.02) - np.arange(w)
    margin = 20  # offsets clipped at the border stay out of the sample
    off = cols[..., margin:w - margin]
    sigma = native_px * fy / 585.0
    assert np.var(off) == pytest.approx(_rounded_normal_var(sigma), rel=0.05)


def test_kinect_dropout_and_holes_are_applied_at_their_stated_values():
    # The preset's dropout (0.5% of pixels, 10% at depth edges) and holes (one disc of radius
    # 1 px at 64 rows per frame) are assumptions, not measured on a sensor and not from a
    # source (config.depth_noise_preset says so); this checks they are what is applied.
    k = depth_noise_preset("kinect")
    only = dict(enabled=True, axial_a_m=0.0, axial_b_per_m=0.0, lateral_native_px=0.0)
    flat = jnp.full((64, 64, 64), 1.0, jnp.float32)
    lost = np.asarray(N.noisy_depths(jax.random.key(7), DepthNoiseConfig(
        **only, dropout=k.dropout), flat, 50.0)) == 0
    assert lost.mean() == pytest.approx(k.dropout, rel=0.1)
    step = np.full((64, 64, 64), 1.0, np.float32)
    step[..., 32:] = 0.9  # columns 31 and 32 are depth edges (and the image's border)
    out = (np.asarray(N.noisy_depths(jax.random.key(8), DepthNoiseConfig(
        **only, edge_dropout=k.edge_dropout), jnp.asarray(step), 50.0)) == 0)[:, 1:-1]
    assert out[..., 31:33].mean() == pytest.approx(k.edge_dropout, rel=0.1)
    assert not out[..., 1:31].any() and not out[..., 33:-1].any()
    holes = np.asarray(N.noisy_depths(jax.random.key(9), DepthNoiseConfig(
        **only, n_holes=k.n_holes, hole_radius_px=k.hole_radius_px), flat, 50.0)) == 0
    # a disc of radius r at a uniform position covers pi r^2 pixel centres on average
    assert holes.sum(axis=(1, 2)).mean() == pytest.approx(
        k.n_holes * np.pi * k.hole_radius_px ** 2, rel=0.2)
    # the radius follows the image size: at 32 rows a disc of the preset covers a quarter
    small = np.asarray(N.noisy_depths(jax.random.key(9), DepthNoiseConfig(
        **only, n_holes=k.n_holes, hole_radius_px=4.0), jnp.full((64, 32, 32), 1.0), 50.0)) == 0
    assert small.sum(axis=(1, 2)).mean() == pytest.approx(np.pi * 2.0 ** 2, rel=0.2)


def test_depth_noise_quantises_drops_and_punches_holes():
    depth = jnp.asarray(np.random.default_rng(3).uniform(0.6, 1.0, (64, 64)), jnp.float32)
    q = np.asarray(N.quantise(DepthNoiseConfig(quant_step_m=0.001), depth))
    np.testing.assert_allclose(q * 1000, np.round(q * 1000), atol=1e-3)
    s = 0.00285
    z = np.asarray(N.quantise(DepthNoiseConfig(disparity_step_per_m=s), depth))
    k = 1.0 / (s * z)
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)  # on the disparity grid
    assert np.abs(z - np.asarray(depth)).max() <= 0.5 * s * 1.0 ** 2 * 1.01
    flat = jnp.full((64, 64), 1.0, jnp.float32)
    cfg = DepthNoiseConfig(enabled=True, axial_a_m=0.0, axial_b_per_m=0.0, dropout=0.1)
    out = np.asarray(N.noisy_depths(jax.random.key(2), cfg, jnp.broadcast_to(flat, (8, 64, 64)),
                                    50.0))
    assert (out == 0).mean() == pytest.approx(0.1, abs=0.01)
    holes = DepthNoiseConfig(enabled=True, axial_a_m=0.0, axial_b_per_m=0.0, n_holes=3,
                             hole_radius_px=4.0)
    out = np.asarray(N.add_depth_noise(jax.random.key(3), holes, flat, 50.0))
    assert 0 < (out == 0).sum() <= 3 * np.pi * 4.0 ** 2 + 12
    lost = ndimage.label(out == 0)[1]
    assert 1 <= lost <= 3


def test_lateral_jitter_moves_only_edges():
    depth = np.full((64, 64), 1.0, np.float32)
    depth[20:40, 20:40] = 0.9
    cfg = DepthNoiseConfig(enabled=True, axial_a_m=0.0, axial_b_per_m=0.0,
                           lateral_native_px=3.0, native_fy_px=50.0)
    out = np.asarray(N.add_depth_noise(jax.random.key(4), cfg, jnp.asarray(depth), 50.0))
    changed = out != depth
    edges = np.asarray(N.depth_edges(jnp.asarray(depth), 0.01))
    assert changed.any() and not (changed & ~edges).any()
    assert set(np.unique(out).tolist()) <= {np.float32(0.9).item(), 1.0}  # depths only move


def test_noise_presets():
    assert not depth_noise_preset("none").enabled and depth_noise_preset("kinect").enabled
    with pytest.raises(ValueError, match="noise='sony' is unknown"):
        depth_noise_preset("sony")
    with pytest.raises(ValueError, match=r"DepthNoiseConfig.dropout=1.5 is invalid"):
        DepthNoiseConfig(dropout=1.5)
    with pytest.raises(ValueError, match=r"PerceptionConfig.icp_method='p2p' is invalid"):
        PerceptionConfig(icp_method="p2p")


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_central_difference_velocity_of_a_rotating_body():
    # constant spin w about z through c: the central difference is exact for the translation
    # part and second-order for the rotation, v = w x (p - c)
    w, dt, c = 2.0, 0.01, np.array([0.1, 0.0, 0.0])
    rot = _rot_z(w * dt)
    mot = Motion(rot=jnp.asarray(rot, jnp.float32), trans=jnp.asarray(c - rot @ c, jnp.float32),
                 ok=jnp.asarray(True))
    p = np.random.default_rng(5).normal(size=(10, 3)) * 0.05
    v, ok = point_velocity(jnp.asarray(p, jnp.float32), mot, mot, dt)
    ref = np.cross([0.0, 0.0, w], p - c)
    np.testing.assert_allclose(np.asarray(v), ref * np.sin(w * dt) / (w * dt), atol=1e-4)
    none = Motion(rot=jnp.eye(3), trans=jnp.zeros(3), ok=jnp.asarray(False))
    v, ok = point_velocity(jnp.asarray(p, jnp.float32), none, none, dt)
    assert not bool(ok) and not np.asarray(v).any()


def test_object_flow_is_the_projected_point_velocity_per_frame():
    table = _plane_depth(CAM, np.array([0.0, 0.0, 1.0]), 0.0).astype(np.float32)
    pts, _ = P.depth_to_points(CAM, jnp.asarray(table))
    mask = np.zeros((20, 24), bool)
    mask[5:9, 6:10] = True
    dt = 0.02
    shift = np.array([0.004, -0.002, 0.0])
    mot = Motion(rot=jnp.eye(3), trans=jnp.asarray(shift, jnp.float32), ok=jnp.asarray(True))
    flow, ok = object_flow(CAM, pts, jnp.asarray(mask), mot, mot, dt)
    flow = np.asarray(flow)
    # finite difference of the projection (a pure translation: exact up to curvature)
    uv0, _ = project(CAM, pts)
    uv1, _ = project(CAM, pts + jnp.asarray(shift * 1e-3, jnp.float32))
    ref = (np.asarray(uv1) - np.asarray(uv0)) * 1e3
    np.testing.assert_allclose(flow[mask], ref[mask], rtol=2e-2, atol=1e-3)
    assert not flow[~mask].any() and bool(ok)
    jac = np.asarray(projection_jacobian(CAM, pts))
    np.testing.assert_allclose(flow[mask], (jac @ shift)[mask], rtol=1e-4)
