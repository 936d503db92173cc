"""Failure diagnosis (control/diagnose.py): mask positions against the camera's own projection,
the model's predicted outcome against a rollout by hand, the failure classes' rules, and the
fields a learned model's episodes carry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax.config import ModelConfig, PlannerConfig, TaskConfig
from contactjax.control import closed_loop, diagnose
from contactjax.render.camera import project


def _splat(uv, width, height):
    """[H, W] weights on the 4 pixels around uv whose weighted centre is exactly uv."""
    x, y = uv[0] - 0.5, uv[1] - 0.5  # pixel (i, j) is centred at (j + 0.5, i + 0.5)
    j, i = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - j, y - i
    m = np.zeros((height, width), np.float32)
    m[i, j], m[i, j + 1] = (1 - fx) * (1 - fy), fx * (1 - fy)
    m[i + 1, j], m[i + 1, j + 1] = (1 - fx) * fy, fx * fy
    return m


def test_mask_xy_inverts_the_camera_projection_onto_a_plane(env):
    cam = env.render.camera
    points = np.array([[0.03, -0.05, 0.02], [-0.08, 0.06, 0.05], [0.0, 0.0, 0.0]], np.float32)
    uv, _ = project(cam, jnp.asarray(points))
    masks = np.stack([_splat(np.asarray(u), cam.width, cam.height) for u in uv])
    xy = diagnose.mask_xy(cam, jnp.asarray(masks), jnp.asarray(points[:, 2]))
    np.testing.assert_allclose(xy, points[:, :2], atol=1e-4)
    empty = diagnose.mask_xy(cam, jnp.zeros((cam.height, cam.width)), jnp.float32(0.0))
    assert np.all(np.isnan(empty))


@pytest.mark.parametrize("record, oracle, expected", [
    ({"success": True, "status": 0}, False, None),
    ({"success": False, "status": 2, "model_goal_err_m": 0.0}, True, "sim"),
    ({"success": False, "status": 0, "model_goal_err_m": 0.0}, None, "unknown"),
    ({"success": False, "status": 0, "model_goal_err_m": 0.0}, False, "task"),
    ({"success": False, "status": 0, "model_outcome_err_m": 0.021}, True, "model"),
    ({"success": False, "status": 0, "model_outcome_err_m": 0.019}, True, "planner"),
    ({"success": False, "status": 0, "model_outcome_err_m": None}, True, "unknown"),
])
def test_failure_classes(record, oracle, expected):
    assert diagnose.failure_class(record, oracle, 0.02) == expected


def test_classify_counts_failures_against_the_oracle_by_episode():
    recs = [{"index": 0, "success": True, "status": 0},
            {"index": 1, "success": False, "status": 0, "model_outcome_err_m": 0.05},
            {"index": 2, "success": False, "status": 0, "model_outcome_err_m": 0.01},
            {"index": 3, "success": False, "status": 0, "model_outcome_err_m": 0.05}]
    counts = diagnose.classify(recs, {1: True, 2: True, 3: False}, 0.02)
    assert counts == {"sim": 0, "task": 1, "model": 1, "planner": 1, "unknown": 0}


@pytest.fixture(scope="module")
def tiny_model(cfg):
    mc = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                     mlp_depth=1, classifier_width=8)
    return cj.init_model(jax.random.key(3), cfg.replace(model=mc))


def test_predicted_outcome_is_the_decoded_rollout_at_each_final_frame(env, tiny_model):
    model, cam = tiny_model, env.render.camera
    b, length = 2, 5
    x0 = jax.random.normal(jax.random.key(0), (b, model.state_dim)) * 0.1
    goal = jax.random.normal(jax.random.key(1), (b, model.state_dim)) * 0.1
    actions = jax.random.uniform(jax.random.key(2), (b, length, 5), minval=-1, maxval=1)
    frames, z = np.array([3, 0]), jnp.array([0.02, 0.03])
    xy, goal_xy = diagnose.predicted_outcome(model, cam, x0, actions, jnp.asarray(frames),
                                             goal, z, env.frame_dt)
    for i in range(b):  # one episode at a time, on its own time grid up to its final frame
        f = int(frames[i])
        x = x0[i:i + 1]
        if f > 0:
            ts = jnp.arange(f + 1, dtype=jnp.float32) * env.frame_dt
            x = cj.rollout(model, x, actions[i:i + 1, :f], ts).x[:, -1]
        want = diagnose.mask_xy(cam, cj.decode(model, x).mask_e[0], z[i])
        np.testing.assert_allclose(xy[i], want, atol=2e-4)
        want_goal = diagnose.mask_xy(cam, cj.decode(model, goal[i:i + 1]).mask_e[0], z[i])
        np.testing.assert_allclose(goal_xy[i], want_goal, atol=1e-5)


def test_learned_episodes_carry_the_diagnosis(env, tiny_model, push_episodes):
    task = TaskConfig(name="push", episodes=3, time_limit_frames=4)
    p = PlannerConfig(kind="cem", horizon=2, action_repeat=2, samples=8, elites=2,
                      iterations=1)
    out = closed_loop.run_episodes(env, closed_loop.Controller("latent", task, p),
                                   push_episodes, jax.random.key(0), model=tiny_model)
    for r in out.records:
        for k in ("model_outcome_err_m", "model_goal_err_m", "goal_decode_err_m",
                  "step_obj_err_m"):
            assert k in r and (r[k] is None or r[k] >= 0.0)
        # the true mask's centroid lands near the object's centre (a few pixels of 16x16)
        assert r["mask_xy_err_m"] is not None and r["mask_xy_err_m"] < 0.03, r


def test_one_step_object_error_is_the_distance_to_the_true_object(env, push_episodes):
    from contactjax.control import env as envlib

    state, _ = envlib.reset_to(env, push_episodes.start)
    masks = jnp.stack([state.view.mask_m, state.view.mask_e], axis=1).astype(jnp.float32)
    a = env.facts.object_qpos_adr[0]
    q = np.asarray(state.data.qpos)
    want = np.linalg.norm(np.asarray(diagnose.mask_xy(env.render.camera, masks[:, 1],
                                                      q[:, a + 2])) - q[:, a:a + 2], axis=-1)
    np.testing.assert_allclose(closed_loop._object_error(env, masks, state), want, atol=1e-6)
