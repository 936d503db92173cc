"""The environment against the dataset's simulator and renderer; goals reachable by
construction; the task's pose errors against hand-computed values; bad inputs."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import TaskConfig
from contactjax.control import env as envlib
from contactjax.control import tasks
from contactjax.render.labels import image_channels, render_trajectories
from contactjax.sim import rollout as ro


def _same_frames(got, want):
    """Depth equal to float32 round-off (the env's own kinematics pass vs the step's forward
    pass); rgb equal but for pixels on a silhouette edge that the round-off can flip."""
    got, want = np.asarray(got), np.asarray(want)
    np.testing.assert_allclose(got[..., 3], want[..., 3], atol=1e-4)
    differ = np.any(np.abs(got[..., :3] - want[..., :3]) > 1e-6, axis=-1)
    assert differ.mean() < 0.01, differ.mean()


def test_env_steps_equal_sim_rollouts_of_the_same_actions(env, cfg, step_jit, push_episodes,
                                                         push_task):
    """Stepping the env with some actions = sim.rollout of a plan replaying them, then the
    dataset's renderer: states, contact labels and every observed frame. The actions are the
    goal pushes' (the finger meets the object, so the contact label is exercised)."""
    ep = push_episodes
    n_frames = push_task.goal_frames + 1  # the goal sets' rollout program, compiled once
    actions = jnp.concatenate([ep.goal_actions, ep.goal_actions[:, -1:]], axis=1)
    plan = ro.sample_batch(jax.random.key(1), cfg.sim, 3, n_frames).plan
    plan = plan._replace(scripted=jnp.zeros(3, bool), ou=actions)
    traj = ro.rollout(cfg.sim, ep.start._replace(plan=plan), n_frames)
    img = image_channels(render_trajectories(env.render, traj), cfg.render.channels)
    assert np.asarray(traj.contact).any(), "no contact: the test would not check the label"

    state, obs = envlib.reset_to(env, ep.start)
    _same_frames(obs.frames, jnp.stack([img[:, 0]] * 3, axis=1))
    for t in range(n_frames - 1):
        state, obs = step_jit(env, state, actions[:, t])
        np.testing.assert_allclose(state.data.qpos, traj.qpos[:, t + 1], atol=1e-4)
        np.testing.assert_array_equal(obs.contact, traj.contact[:, t])
        want = img[:, max(t - 1, 0):t + 2]
        if t == 0:  # the history before the start is the start frame repeated
            want = jnp.concatenate([img[:, :1], want], axis=1)
        _same_frames(obs.frames, want)
    np.testing.assert_array_equal(state.t, [n_frames - 1] * 3)
    np.testing.assert_array_equal(state.status, traj.status)


def test_goals_are_reachable_by_construction(env, push_task, push_episodes, step_jit):
    """Replaying an episode's goal controls from its start reaches its goal (success at the
    last frame), and the goal is not met at the start."""
    ep = push_episodes
    state, _ = envlib.reset_to(env, ep.start)
    start_err = tasks.errors(tasks.pose_of(env.facts, state.data.qpos), ep.goal, ep.yaw_period)
    for t in range(push_task.goal_frames):
        state, _ = step_jit(env, state, ep.goal_actions[:, t])
    err = tasks.errors(tasks.pose_of(env.facts, state.data.qpos), ep.goal, ep.yaw_period)
    assert np.all(np.asarray(err["pos_m"]) < 1e-3), err["pos_m"]
    assert np.all(np.asarray(tasks.success(push_task, err)))
    np.testing.assert_allclose(start_err["pos_m"], ep.goal_dist, rtol=1e-5)
    moved = np.asarray(ep.goal_dist)
    assert np.all(moved >= push_task.min_goal_dist_m), moved
    assert not np.any(np.asarray(tasks.success(push_task, start_err)))
    # the goal frames are the goal scene: K copies of one frame, the object where the goal is
    assert ep.goal_frames.shape == (3, 3, 16, 16, 4)
    np.testing.assert_array_equal(ep.goal_frames[:, 0], ep.goal_frames[:, 2])
    assert np.all(np.asarray(ep.goal_mask_e).sum(axis=(1, 2)) > 0)


def test_reset_from_a_key_samples_the_tasks_episodes(env, push_task, push_episodes):
    """reset(env, key, task, B) = the episodes sample_episodes draws from that key, started."""
    state, obs, eps = tasks.reset(env, jax.random.key(push_task.seed), push_task, 3)
    jax.tree.map(np.testing.assert_array_equal, eps, push_episodes)
    np.testing.assert_array_equal(state.data.qpos, push_episodes.start.qpos0)
    assert obs.frames.shape == (3, 3, 16, 16, 4) and not np.asarray(obs.contact).any()


def test_evaluation_set_is_seeded(env, push_task, push_episodes):
    again = tasks.evaluation_set(env, push_task)
    jax.tree.map(np.testing.assert_array_equal, again, push_episodes)
    other = tasks.evaluation_set(env, TaskConfig(**{**push_task.__dict__, "seed": 6}))
    assert not np.allclose(other.goal_qpos, push_episodes.goal_qpos)


def test_yaw_errors_modulo_symmetry():
    box = jnp.array([[0.03, 0.04, 0.03], [0.035, 0.035, 0.02]])
    np.testing.assert_allclose(tasks.yaw_period("box", box), [math.pi, math.pi / 2])
    assert float(tasks.yaw_period("sphere", box[:1])[0]) == 0.0
    assert float(tasks.yaw_period("capsule", box[:1])[0]) == pytest.approx(math.pi)
    d = jnp.radians(jnp.array([10.0, 170.0, 190.0, -100.0, 95.0]))
    np.testing.assert_allclose(np.degrees(tasks.wrap_angle(d, jnp.asarray(math.pi))),
                               [10.0, -10.0, 10.0, 80.0, -85.0], atol=1e-4)
    np.testing.assert_allclose(np.degrees(tasks.wrap_angle(d, jnp.asarray(math.pi / 2))),
                               [10.0, -10.0, 10.0, -10.0, 5.0], atol=1e-4)
    np.testing.assert_array_equal(tasks.wrap_angle(d, jnp.asarray(0.0)), 0.0)
    # quaternion of a yaw of 2.5 rad about z
    q = jnp.array([math.cos(1.25), 0.0, 0.0, math.sin(1.25)])
    assert float(tasks.quat_yaw(q)) == pytest.approx(2.5, abs=1e-6)


def test_success_rules():
    task = TaskConfig(name="push_pose", pos_tol_m=0.02, yaw_tol_deg=15.0)
    err = {"pos_m": jnp.array([0.019, 0.019, 0.021]),
           "yaw_rad": jnp.radians(jnp.array([14.0, 16.0, 1.0])),
           "pusher_pos_m": jnp.zeros(3), "pusher_yaw_rad": jnp.zeros(3),
           "finger_rad": jnp.zeros(3)}
    np.testing.assert_array_equal(tasks.success(task, err), [True, False, False])
    push = TaskConfig(name="push")
    np.testing.assert_array_equal(tasks.success(push, err), [True, True, False])
    reach = TaskConfig(name="reach")
    err_r = {**err, "pusher_pos_m": jnp.array([0.01, 0.03, 0.01]),
             "finger_rad": jnp.radians(jnp.array([5.0, 5.0, 20.0]))}
    np.testing.assert_array_equal(tasks.success(reach, err_r), [True, False, False])


def test_bad_inputs_raise(env, push_episodes):
    state, _ = envlib.reset_to(env, push_episodes.start)
    with pytest.raises(ValueError, match=r"action: expected shape \[B=3, 5\], got \(3, 4\)"):
        envlib.step(env, state, jnp.zeros((3, 4)))
    bad = push_episodes.start._replace(qpos0=push_episodes.start.qpos0[0])
    with pytest.raises(ValueError, match=r"start.qpos0: expected shape \[B, nq="):
        envlib.reset_to(env, bad)
    with pytest.raises(TypeError, match="expected a contactjax.Config"):
        envlib.make_env("quick")
    with pytest.raises(ValueError, match="n=0 is invalid"):
        tasks.sample_episodes(env, TaskConfig(), jax.random.key(0), 0)
    with pytest.raises(TypeError, match="task: expected a TaskConfig"):
        tasks.sample_episodes(env, "push", jax.random.key(0), 2)


@pytest.mark.parametrize("bad, match", [
    (dict(name="stack"), "name"), (dict(pos_tol_m=0.0), "pos_tol_m"),
    (dict(yaw_tol_deg=200.0), "yaw_tol_deg"), (dict(episodes=0), "episodes"),
    (dict(candidates=0), "candidates"), (dict(time_limit_frames=0), "time_limit_frames")])
def test_bad_task_config_raises(bad, match):
    with pytest.raises(ValueError, match=f"TaskConfig.{match}="):
        TaskConfig(**bad)
