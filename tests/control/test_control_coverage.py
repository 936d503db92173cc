"""Push-T's coverage rule: footprints against analytic overlaps and a Monte Carlo estimate."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import Config, ObjectConfig, RenderConfig, SimConfig, TaskConfig
from contactjax.control import env as envlib
from contactjax.control import tasks
from contactjax.control.tasks import Pose
from contactjax.sim import rollout as ro

TOL = 1.2 / tasks.FOOTPRINT_GRID  # the grid's resolution along one side


def _pose(x, y, yaw):
    z = jnp.zeros(())
    return Pose(obj_xy=jnp.asarray([x, y]), obj_yaw=jnp.asarray(yaw), pusher_xy=jnp.zeros(2),
                pusher_yaw=z, finger=z)


def _footprint(parts):
    """A Footprint from parts [(cx, cy, part yaw, hx, hy)] in the body frame."""
    rows = [(cx, cy, math.cos(py), math.sin(py), hx, hy) for cx, cy, py, hx, hy in parts]
    return tasks.footprint_of(jnp.asarray(rows, jnp.float32))


def test_a_box_moved_along_its_sides_covers_the_analytic_overlap():
    hx, hy, yaw = 0.03, 0.02, 0.4
    fp = _footprint([(0.0, 0.0, 0.0, hx, hy)])
    goal = _pose(0.1, 0.2, yaw)
    ax, ay = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    for d in (0.0, 0.01, 0.025):
        for axis, h in ((ax, hx), (ay, hy)):
            x, y = np.array([0.1, 0.2]) + d * axis
            got = float(tasks.coverage(fp, _pose(x, y, yaw), goal))
            assert got == pytest.approx(1 - d / (2 * h), abs=TOL), (d, h)
    # turned by 180 degrees a box covers itself; moved off it covers nothing
    assert float(tasks.coverage(fp, _pose(0.1, 0.2, yaw + math.pi), goal)) == pytest.approx(1.0)
    assert float(tasks.coverage(fp, _pose(0.3, 0.2, yaw), goal)) == 0.0


def _inside_t(parts, pose, pts):
    """Independent point-in-T test in numpy: pts [N, 2] world, parts in the body frame."""
    x, y, yaw = pose
    c, s = math.cos(-yaw), math.sin(-yaw)
    b = (pts - (x, y)) @ np.array([[c, s], [-s, c]])
    inside = np.zeros(len(pts), bool)
    for cx, cy, py, hx, hy in parts:
        cc, ss = math.cos(-py), math.sin(-py)
        loc = (b - (cx, cy)) @ np.array([[cc, ss], [-ss, cc]])
        inside |= (np.abs(loc[:, 0]) <= hx) & (np.abs(loc[:, 1]) <= hy)
    return inside


def test_a_t_covers_what_a_monte_carlo_estimate_says():
    s = 0.03  # the T preset's layout: a bar on a stem, in units of the object's size
    parts = [(0.0, 0.75 * s, 0.0, 1.0 * s, 0.25 * s), (0.0, 0.0, 0.0, 0.25 * s, 0.5 * s),
             (0.02, -0.01, 0.6, 0.2 * s, 0.2 * s)]  # and a turned square: parts may overlap
    goal = (0.05, -0.02, 0.3)
    fp = _footprint(parts)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.15, (400_000, 2))
    in_goal = _inside_t(parts, goal, pts)
    for pose in ((0.05, -0.02, 0.3), (0.06, -0.015, 0.5), (0.05, -0.02, 0.3 + math.pi / 2),
                 (0.03, 0.0, -0.2)):
        want = (in_goal & _inside_t(parts, pose, pts)).sum() / in_goal.sum()
        got = float(tasks.coverage(fp, _pose(*pose), _pose(*goal)))
        assert got == pytest.approx(want, abs=0.02), pose
    # the weighted grid holds the shape's area (the Monte Carlo box is 0.25 m square)
    cell = np.prod(np.asarray(fp.points[tasks.FOOTPRINT_GRID + 1] - fp.points[0]))
    assert float(fp.weight.sum()) * cell == pytest.approx(in_goal.mean() * 0.25 ** 2, rel=0.03)


def test_the_episodes_carry_their_boxs_footprint(env, push_episodes):
    fp = push_episodes.footprint
    n = push_episodes.index.shape[0]
    assert fp.parts.shape == (n, 1, 6) and fp.points.shape[1] == tasks.FOOTPRINT_GRID ** 2
    half = np.asarray(push_episodes.start.obj_size[:, 0, :2])  # the sampled box half sizes
    np.testing.assert_allclose(np.asarray(fp.parts[:, 0, 4:]), half, rtol=1e-6)
    goal = push_episodes.goal
    np.testing.assert_allclose(np.asarray(tasks.coverage(fp, goal, goal)), 1.0)
    err = tasks.errors(goal, goal, push_episodes.yaw_period, fp)
    assert np.all(np.asarray(tasks.success(TaskConfig(name="push_pose", coverage=0.95), err)))


def test_the_coverage_rule_and_its_settings():
    err = {"coverage": jnp.asarray([0.96, 0.9]), "pos_m": jnp.asarray([1.0, 0.0]),
           "yaw_rad": jnp.asarray([3.0, 0.0])}
    got = tasks.success(TaskConfig(name="push_pose", coverage=0.95), err)
    assert np.asarray(got).tolist() == [True, False]  # coverage alone decides
    with pytest.raises(ValueError, match=r"TaskConfig.coverage=0.9 is invalid; expected 0 "
                                         r"unless name='push_pose'"):
        TaskConfig(name="push", coverage=0.9)
    with pytest.raises(ValueError, match=r"TaskConfig.coverage=1.5 is invalid"):
        TaskConfig(name="push_pose", coverage=1.5)


def test_the_t_presets_footprint_at_its_sampled_size():
    """The T's parts as the simulator scales them: its area 1.75 s^2 (config.SHAPES), and a
    shift d along the bar costs 2 d s of overlap (bar 0.5 s tall, stem 1.5 s tall)."""
    sim = SimConfig(objects=(ObjectConfig(kind="compound", shape="T"),))
    env = envlib.make_env(Config(sim=sim, render=RenderConfig(width=16, height=16)))
    start = ro.sample_batch(jax.random.key(1), sim, 3, 2)
    fp = tasks._footprints(env, start, TaskConfig(name="push_pose", coverage=0.95))
    scale = np.asarray(start.obj_size[:, 0, 0])
    cell = np.prod(np.asarray(fp.points[:, tasks.FOOTPRINT_GRID + 1] - fp.points[:, 0]), -1)
    np.testing.assert_allclose(np.asarray(fp.weight.sum(-1)) * cell, 1.75 * scale ** 2,
                               rtol=0.03)
    for i in range(3):
        one = jax.tree.map(lambda x, i=i: x[i], fp)
        goal = _pose(0.02, 0.01, 0.7)
        d = 0.2 * scale[i]
        moved = _pose(0.02 + d * math.cos(0.7), 0.01 + d * math.sin(0.7), 0.7)
        assert float(tasks.coverage(one, moved, goal)) == pytest.approx(
            1 - 2 * d / (1.75 * scale[i]), abs=TOL)
