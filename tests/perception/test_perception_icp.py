"""ICP against known transforms, scipy's rotation fits and Open3D's registration."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from contactjax.config import PerceptionConfig
from contactjax.perception import icp as I
from contactjax.perception.pointcloud import Cloud
from contactjax.render.camera import camera_from_pose


def _box_surface(rng, n, half=(0.04, 0.03, 0.025)):
    """n points uniformly on the surface of a box (3 visible faces) and their normals."""
    half = np.asarray(half)
    face = rng.integers(0, 3, n)
    p = rng.uniform(-1, 1, (n, 3)) * half
    p[np.arange(n), face] = half[face]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), face] = 1.0
    return p, nrm


def _pointset(p, nrm, n_pad=0):
    n = len(p)
    pad = lambda a: np.concatenate([a, np.zeros((n_pad, 3))])  # noqa: E731
    valid = np.arange(n + n_pad) < n
    return I.PointSet(points=jnp.asarray(pad(p), jnp.float32),
                      normals=jnp.asarray(pad(nrm), jnp.float32),
                      normal_ok=jnp.asarray(valid), valid=jnp.asarray(valid),
                      pixel=jnp.zeros(n + n_pad, jnp.int32), count=jnp.int32(n))


def _motion(rng, angle_deg, shift_m):
    axis = rng.normal(size=3)
    rot = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    return rot, rng.normal(size=3) * shift_m


CAM = camera_from_pose([0.0, 0.0, 1.0], np.eye(3), 45.0, 8, 8)
EMPTY = Cloud(points=jnp.zeros((8, 8, 3)), valid=jnp.zeros((8, 8), bool),
              normals=jnp.zeros((8, 8, 3)), normal_ok=jnp.zeros((8, 8), bool))


@pytest.fixture(scope="module")
def run_icp():
    return jax.jit(I.icp, static_argnums=0)


def test_kabsch_recovers_a_known_transform_and_matches_scipy():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    rot, trans = _motion(rng, 40.0, 0.2)
    dst = src @ rot.T + trans
    w = rng.uniform(0.5, 1.5, 50)
    r, t = I.kabsch(jnp.asarray(src), jnp.asarray(dst), jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(r), rot, atol=1e-5)
    np.testing.assert_allclose(np.asarray(t), trans, atol=1e-5)
    # noisy data: the weighted Wahba solution of scipy on centred points
    noisy = dst + 0.05 * rng.normal(size=dst.shape)
    r, _ = I.kabsch(jnp.asarray(src), jnp.asarray(noisy), jnp.asarray(w))
    cs, cd = w @ src / w.sum(), w @ noisy / w.sum()
    ref, _ = Rotation.align_vectors(noisy - cd, src - cs, weights=w)
    np.testing.assert_allclose(np.asarray(r), ref.as_matrix(), atol=1e-4)


def test_kabsch_reflection_fix_returns_a_proper_rotation():
    # a mirrored target: the unconstrained orthogonal fit is a reflection (det -1)
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])
    r, _ = I.kabsch(jnp.asarray(src), jnp.asarray(dst), jnp.ones(30))
    assert np.linalg.det(np.asarray(r)) == pytest.approx(1.0, abs=1e-5)
    u, _, vt = np.linalg.svd((src - src.mean(0)).T @ (dst - dst.mean(0)))
    assert np.linalg.det(vt.T @ u.T) < 0  # the fix was needed
    ref, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    np.testing.assert_allclose(np.asarray(r), ref.as_matrix(), atol=1e-4)


def test_rodrigues_matches_scipy():
    for v in ([0.3, -0.2, 0.5], [1e-8, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 1.0, -1.0]):
        np.testing.assert_allclose(np.asarray(I.rodrigues(jnp.asarray(v, jnp.float32))),
                                   Rotation.from_rotvec(v).as_matrix(), atol=1e-6)


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_icp_recovers_a_known_motion_of_the_same_points(run_icp, method):
    rng = np.random.default_rng(2)
    p, nrm = _box_surface(rng, 200)
    rot, trans = _motion(rng, 3.0, 0.004)
    src = _pointset(p, nrm, 56)
    tgt = _pointset(p @ rot.T + trans, nrm @ rot.T, 56)
    cfg = PerceptionConfig(icp_method=method, max_iters=50, max_dist_m=0.05)
    res = run_icp(cfg, CAM, src, tgt, EMPTY, jnp.zeros((8, 8), bool), jnp.eye(3), jnp.zeros(3))
    assert int(res.status) == I.STATUS_CONVERGED
    assert 1 < int(res.iterations) < 50
    np.testing.assert_allclose(np.asarray(res.rot), rot, atol=2e-4)
    np.testing.assert_allclose(np.asarray(res.trans), trans, atol=2e-5)


def test_icp_reports_the_iteration_budget_and_too_few_points(run_icp):
    rng = np.random.default_rng(3)
    p, nrm = _box_surface(rng, 100)
    rot, trans = _motion(rng, 5.0, 0.005)
    src, tgt = _pointset(p, nrm), _pointset(p @ rot.T + trans, nrm @ rot.T)
    cfg = PerceptionConfig(max_iters=1, max_dist_m=0.05)
    res = run_icp(cfg, CAM, src, tgt, EMPTY, jnp.zeros((8, 8), bool), jnp.eye(3), jnp.zeros(3))
    assert int(res.status) == I.STATUS_MAX_ITERS and int(res.iterations) == 1
    few = _pointset(p[:4], nrm[:4], 96)
    res = run_icp(PerceptionConfig(), CAM, few, tgt, EMPTY, jnp.zeros((8, 8), bool), jnp.eye(3),
                  jnp.zeros(3))
    assert int(res.status) == I.STATUS_TOO_FEW and int(res.iterations) == 0


def test_icp_initial_guess_matters_beyond_the_rejection_distance(run_icp):
    rng = np.random.default_rng(4)
    p, nrm = _box_surface(rng, 150)
    rot, trans = _motion(rng, 2.0, 0.0)
    trans = trans + np.array([0.03, 0.0, 0.0])  # beyond max_dist_m from the identity
    src, tgt = _pointset(p, nrm), _pointset(p @ rot.T + trans, nrm @ rot.T)
    cfg = PerceptionConfig(max_dist_m=0.01, max_iters=40)
    near = run_icp(cfg, CAM, src, tgt, EMPTY, jnp.zeros((8, 8), bool),
                   jnp.asarray(rot, jnp.float32), jnp.asarray(trans * 0.9, jnp.float32))
    np.testing.assert_allclose(np.asarray(near.trans), trans, atol=1e-4)


def test_select_points_keeps_n_evenly_spread_points():
    mask = np.zeros((16, 16), bool)
    mask[2:12, 3:13] = True  # 100 pixels
    pts = np.random.default_rng(5).normal(size=(16, 16, 3))
    cloud = Cloud(points=jnp.asarray(pts), valid=jnp.ones((16, 16), bool),
                  normals=jnp.zeros((16, 16, 3)), normal_ok=jnp.ones((16, 16), bool))
    ps = I.select_points(jnp.asarray(mask), cloud, 32)
    pix = np.asarray(ps.pixel)
    assert int(ps.count) == 100 and np.asarray(ps.valid).all()
    assert len(set(pix.tolist())) == 32 and mask.reshape(-1)[pix].all()
    np.testing.assert_allclose(np.asarray(ps.points), pts.reshape(-1, 3)[pix], rtol=1e-6)
    ranks = np.searchsorted(np.flatnonzero(mask.reshape(-1)), pix)
    assert np.diff(ranks).min() >= 3  # spread over the whole mask, not its first 32 pixels
    small = I.select_points(jnp.asarray(mask), cloud, 128)
    assert int(np.asarray(small.valid).sum()) == 100


def _o3d_icp(o3d, method, p_src, p_tgt, n_tgt, max_dist, init, criteria=None):
    """Open3D's registration of the two point sets (its default criteria unless given)."""
    reg = o3d.pipelines.registration
    src, tgt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points = o3d.utility.Vector3dVector(p_src)
    tgt.points = o3d.utility.Vector3dVector(p_tgt)
    tgt.normals = o3d.utility.Vector3dVector(n_tgt)
    est = (reg.TransformationEstimationPointToPoint() if method == "point_to_point"
           else reg.TransformationEstimationPointToPlane())
    args = () if criteria is None else (criteria,)
    return reg.registration_icp(src, tgt, max_dist, init, est, *args)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1)))


def _resampled(rng, angle_deg=4.0, shift_m=0.006):
    """Two independent samplings of one box surface, the second moved: no exact pairs."""
    p_src, n_src = _box_surface(rng, 300)
    p_tgt, n_tgt = _box_surface(rng, 300)
    rot, trans = _motion(rng, angle_deg, shift_m)
    return p_src, n_src, p_tgt @ rot.T + trans, n_tgt @ rot.T, rot, trans


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_icp_agrees_with_open3d_on_resampled_surfaces(run_icp, open3d, method):
    p_src, n_src, p_tgt, n_tgt, rot, trans = _resampled(np.random.default_rng(6))
    max_dist = 0.02
    cfg = PerceptionConfig(icp_method=method, max_iters=200, max_dist_m=max_dist,
                           point_weight=0.0, tol_m=1e-9, tol_rad=1e-9)
    res = run_icp(cfg, CAM, _pointset(p_src, n_src), _pointset(p_tgt, n_tgt), EMPTY,
                  jnp.zeros((8, 8), bool), jnp.eye(3), jnp.zeros(3))
    ref = _o3d_icp(open3d, method, p_src, p_tgt, n_tgt, max_dist, np.eye(4),
                   open3d.pipelines.registration.ICPConvergenceCriteria(1e-12, 1e-12, 200)
                   ).transformation
    assert _angle_deg(np.asarray(res.rot, np.float64), ref[:3, :3]) < 0.05
    np.testing.assert_allclose(np.asarray(res.trans), ref[:3, 3], atol=2e-4)
    # both land near the true motion (sampling error of the surfaces)
    assert np.linalg.norm(np.asarray(res.trans) - trans) < 2e-3


def test_icp_at_the_package_defaults_agrees_with_open3d_at_its_defaults(run_icp, open3d):
    # issue 32: only point_weight=0, 200 iterations and tolerance 1e-9 were compared. Here
    # both run their defaults on a frame-to-frame motion: ours point-to-plane, nearest pairs,
    # 30 iterations, tolerance 1e-6, pairs within 2 cm, and 5% of the point-to-point cost
    # (Open3D's point-to-plane has none); Open3D's convergence criteria.
    p_src, n_src, p_tgt, n_tgt, rot, trans = _resampled(np.random.default_rng(16), 1.0, 0.002)
    cfg = PerceptionConfig()
    src, tgt = _pointset(p_src, n_src), _pointset(p_tgt, n_tgt)
    res = run_icp(cfg, CAM, src, tgt, EMPTY, jnp.zeros((8, 8), bool), jnp.eye(3), jnp.zeros(3))
    assert int(res.status) == I.STATUS_CONVERGED and int(res.iterations) < cfg.max_iters
    ref = _o3d_icp(open3d, cfg.icp_method, p_src, p_tgt, n_tgt, cfg.max_dist_m, np.eye(4))
    ours = np.asarray(res.rot, np.float64)
    # the point term pulls towards the two samplings' points, by ~0.1 deg here
    assert _angle_deg(ours, ref.transformation[:3, :3]) < 0.15
    np.testing.assert_allclose(np.asarray(res.trans), ref.transformation[:3, 3], atol=5e-5)
    assert _angle_deg(ours, rot) <= _angle_deg(ref.transformation[:3, :3], rot) + 0.1
    # without it, the same defaults are Open3D's registration
    plane = run_icp(dataclasses.replace(cfg, point_weight=0.0), CAM, src, tgt, EMPTY,
                    jnp.zeros((8, 8), bool), jnp.eye(3), jnp.zeros(3))
    assert _angle_deg(np.asarray(plane.rot, np.float64), ref.transformation[:3, :3]) < 0.02
    np.testing.assert_allclose(np.asarray(plane.trans), ref.transformation[:3, 3], atol=1e-5)


def test_icp_from_identity_fails_where_the_initial_guess_succeeds_as_open3ds(run_icp, open3d):
    # a motion beyond max_dist_m: from the identity no pair is within reach, from the
    # previous frame's motion (the pipeline's guess) the registration succeeds
    rng = np.random.default_rng(26)
    p_src, n_src, p_tgt, n_tgt, rot, trans = _resampled(rng, 3.0, 0.0)
    shift = np.array([0.1, -0.03, 0.0])  # more than the box and max_dist_m
    p_tgt, trans = p_tgt + shift, trans + shift
    guess_rot, guess_trans = _motion(rng, 1.0, 0.0)[0] @ rot, trans + np.array([0.004, 0, 0])
    cfg = PerceptionConfig()
    src, tgt = _pointset(p_src, n_src), _pointset(p_tgt, n_tgt)
    run = lambda r, t: run_icp(cfg, CAM, src, tgt, EMPTY, jnp.zeros((8, 8), bool),  # noqa: E731
                               jnp.asarray(r, jnp.float32), jnp.asarray(t, jnp.float32))
    cold = run(np.eye(3), np.zeros(3))
    assert int(cold.status) == I.STATUS_TOO_FEW
    init = np.eye(4)
    ref_cold = _o3d_icp(open3d, "point_to_plane", p_src, p_tgt, n_tgt, cfg.max_dist_m, init)
    assert ref_cold.fitness == 0.0  # Open3D finds no pair either
    warm = run(guess_rot, guess_trans)
    assert int(warm.status) == I.STATUS_CONVERGED
    init[:3, :3], init[:3, 3] = guess_rot, guess_trans
    ref = _o3d_icp(open3d, "point_to_plane", p_src, p_tgt, n_tgt, cfg.max_dist_m, init)
    assert ref.fitness > 0.9
    # as at the defaults above: within the point term's pull of Open3D's answer
    assert _angle_deg(np.asarray(warm.rot, np.float64), ref.transformation[:3, :3]) < 0.15
    np.testing.assert_allclose(np.asarray(warm.trans), ref.transformation[:3, 3], atol=1e-4)
    assert np.linalg.norm(np.asarray(warm.trans) - trans) < 2e-3


def test_projective_pairs_match_the_pixel_each_point_projects_to():
    cam = camera_from_pose([0.0, 0.0, 1.0], np.eye(3), 60.0, 6, 5)  # looking down
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(5, 6, 3))
    cloud = Cloud(points=jnp.asarray(pts, jnp.float32), valid=jnp.ones((5, 6), bool),
                  normals=jnp.zeros((5, 6, 3)), normal_ok=jnp.ones((5, 6), bool))
    mask = np.ones((5, 6), bool)
    mask[0, 0] = False
    q = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.1], [-2.0, 0.0, 0.0]])  # centre, off-centre, out
    got, _, _, d2 = I.projective_pairs(cam, jnp.asarray(q, jnp.float32), cloud, jnp.asarray(mask))
    fy = 2.5 / np.tan(np.radians(30.0))
    for k, p in enumerate(q):
        z = 1.0 - p[2]
        u, v = fy * p[0] / z + 3.0, fy * -p[1] / z + 2.5
        if 0 <= u < 6 and 0 <= v < 5 and mask[int(v), int(u)]:
            np.testing.assert_allclose(np.asarray(got[k]), pts[int(v), int(u)], rtol=1e-6)
            assert np.isfinite(float(d2[k]))
        else:
            assert np.isinf(float(d2[k]))
