"""Closed loop: the oracle solves a tiny reach task; a learned model's bookkeeping against an
independent recomputation with the public model API; the costs against hand-written formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax.config import CostConfig, ModelConfig, PlannerConfig, TaskConfig
from contactjax.control import closed_loop, latent, oracle, tasks
from contactjax.control import env as envlib

REACH = TaskConfig(name="reach", episodes=2, goal_frames=10, candidates=2, seed=1,
                   time_limit_frames=36)
SMALL = PlannerConfig(kind="cem", horizon=4, action_repeat=2, samples=32, elites=4,
                      iterations=3)


@pytest.fixture(scope="module")
def reach_episodes(env):
    return tasks.evaluation_set(env, REACH)


def test_oracle_solves_a_tiny_reach_task_in_closed_loop(env, reach_episodes):
    out = closed_loop.run_episodes(env, closed_loop.Controller("oracle", REACH, SMALL),
                                   reach_episodes, jax.random.key(0))
    for r in out.records:
        assert r["success"], r
        assert r["final_pusher_pos_err_m"] <= REACH.pos_tol_m
        assert r["time_to_success_s"] <= REACH.time_limit_frames * env.frame_dt
    assert len(out.plan_ms) >= 1 and out.compile_s > 0
    # holding still does not solve it: the goals are away from the start
    hold = closed_loop.run_episodes(env, closed_loop.Controller("hold", REACH, SMALL),
                                    reach_episodes, jax.random.key(0))
    assert not any(r["success"] for r in hold.records)


@pytest.fixture(scope="module")
def tiny_model(cfg):
    mc = ModelConfig(latent_dim=4, enc_channels=(4, 8), dec_channels=(8, 4), mlp_width=16,
                     mlp_depth=1, classifier_width=8)
    return cj.init_model(jax.random.key(3), cfg.replace(model=mc))


def test_latent_controller_bookkeeping(env, tiny_model, push_episodes):
    """The executed actions are the plan's first action held action_repeat frames; the
    predicted latent is cj.rollout of them from the encoded frames; the next step's
    prediction error is measured against the encoding of the frames observed there."""
    model = tiny_model
    task = TaskConfig(name="push", episodes=3, time_limit_frames=4)
    p = PlannerConfig(kind="cem", horizon=2, action_repeat=2, samples=8, elites=2,
                      iterations=1)
    ctrl = closed_loop.Controller("latent", task, p)
    state, obs = envlib.reset_to(env, push_episodes.start)
    cs = closed_loop.init_controller(ctrl, env, model, push_episodes, jax.random.key(0))
    np.testing.assert_allclose(cs.goal.x, cj.encode(model, push_episodes.goal_frames),
                               atol=1e-6)
    actions, cs1, masks = closed_loop.plan_step(ctrl, env, model, state, cs)
    assert actions.shape == (3, 2, 5)
    np.testing.assert_array_equal(actions[:, 0], actions[:, 1])
    x0 = cj.encode(model, obs.frames)
    ts = jnp.array([0.0, 2 * env.frame_dt])
    x1 = cj.rollout(model, x0, actions[:, :1], ts).x[:, 1]
    np.testing.assert_allclose(cs1.pred_x, x1, rtol=1e-4, atol=1e-5)
    dec = cj.decode(model, x1)
    np.testing.assert_allclose(masks[:, 1], dec.mask_e, atol=1e-5)
    np.testing.assert_array_equal(cs1.pred_n, 0.0)
    tracker = closed_loop.init_tracker(3)
    state1, tracker = closed_loop.execute(task, env, state, push_episodes, actions, tracker)
    _, cs2, _ = closed_loop.plan_step(ctrl, env, model, state1, cs1)
    x_obs = cj.encode(model, envlib.observe(env, state1).frames)
    np.testing.assert_allclose(cs2.pred_err, np.mean((x_obs - x1) ** 2, axis=-1), rtol=1e-3,
                               atol=1e-7)
    np.testing.assert_array_equal(cs2.mean[:, -1], cs2.mean[:, -2])  # shifted warm start
    np.testing.assert_array_equal(tracker.frames, [2, 2, 2])


def test_latent_cost_matches_its_formula(tiny_model):
    model = tiny_model
    rng = np.random.default_rng(0)
    n, t, d = 5, 3, model.spec.latent_dim
    x = rng.standard_normal((n, t + 1, 2 * d)).astype(np.float32)
    u = rng.uniform(-1, 1, (n, t, 5)).astype(np.float32)
    g = rng.standard_normal(2 * d).astype(np.float32)
    cost = CostConfig(w_m=0.3, w_e=2.0, terminal_weight=4.0, action_weight=0.01)
    goal = latent.LatentGoal(x=jnp.asarray(g), mask_m=None, mask_e=None)
    got = latent.cost_fn_of(model, cost)(jnp.asarray(x), jnp.asarray(u), goal)
    w = np.array([1.0, 1.0, 4.0]) / 6.0
    dm = ((x[:, 1:, :d] - g[:d]) ** 2).sum(-1)
    de = ((x[:, 1:, d:] - g[d:]) ** 2).sum(-1)
    want = ((0.3 * dm + 2.0 * de) / d) @ w + 0.01 * (u ** 2).mean(axis=(1, 2))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_mask_cost_adds_the_decoded_mask_difference(tiny_model):
    model = tiny_model
    rng = np.random.default_rng(1)
    n, t, d = 3, 2, model.spec.latent_dim
    x = jnp.asarray(rng.standard_normal((n, t + 1, 2 * d)), jnp.float32)
    u = jnp.asarray(rng.uniform(-1, 1, (n, t, 5)), jnp.float32)
    gm, ge = (jnp.asarray(rng.uniform(0, 1, (16, 16)), jnp.float32) for _ in range(2))
    goal = latent.LatentGoal(x=jnp.zeros(2 * d), mask_m=gm, mask_e=ge)
    cost = CostConfig(w_m=0.5, w_e=1.0, mask_weight=2.0)
    with_mask = latent.cost_fn_of(model, cost)(x, u, goal)
    without = latent.cost_fn_of(model, CostConfig(w_m=0.5, w_e=1.0))(x, u, goal)
    dec = cj.decode(model, x[:, -1])
    want = 2.0 * (0.5 * np.mean((np.asarray(dec.mask_m) - np.asarray(gm)) ** 2, axis=(1, 2))
                  + np.mean((np.asarray(dec.mask_e) - np.asarray(ge)) ** 2, axis=(1, 2)))
    np.testing.assert_allclose(with_mask - without, want, rtol=1e-4)


def test_oracle_pose_cost():
    task = TaskConfig(name="push_pose", pos_tol_m=0.02, yaw_tol_deg=15.0)
    cost = CostConfig(w_m=0.5, w_e=1.0)
    goal = oracle.PoseGoal(pose=tasks.Pose(jnp.zeros(2), jnp.asarray(0.3), jnp.zeros(2),
                                           jnp.asarray(0.0), jnp.asarray(0.0)),
                           yaw_period=jnp.asarray(math.pi))
    pose = lambda xy, yaw, pxy: tasks.Pose(jnp.asarray(xy), jnp.asarray(yaw),  # noqa: E731
                                           jnp.asarray(pxy), jnp.asarray(0.0),
                                           jnp.asarray(0.0))
    c = lambda *a: float(oracle.pose_cost(task, cost, pose(*a), goal))  # noqa: E731
    assert c([0.0, 0.0], 0.3, [0.0, 0.0]) == pytest.approx(0.0, abs=1e-12)
    assert c([0.02, 0.0], 0.3, [0.0, 0.0]) == pytest.approx(1.0, rel=1e-5)
    assert c([0.0, 0.0], 0.3 + math.pi, [0.0, 0.0]) == pytest.approx(0.0, abs=1e-9)
    assert c([0.0, 0.0], 0.3, [0.0, 0.04]) == pytest.approx(0.5 * 4.0, rel=1e-5)
    small = math.radians(15.0) * 0.01  # near 0 the smooth yaw error is the yaw error
    assert c([0.0, 0.0], 0.3 + small, [0.0, 0.0]) == pytest.approx(1e-4, rel=1e-3)


def test_controller_errors(env, push_episodes, cfg):
    with pytest.raises(ValueError, match="Controller.kind='mpc' is invalid"):
        closed_loop.Controller("mpc", TaskConfig())
    with pytest.raises(TypeError, match="Controller.task: expected a TaskConfig"):
        closed_loop.Controller("oracle", "push")
    with pytest.raises(ValueError, match="the oracle cannot use the 'grad' planner"):
        closed_loop.Controller("oracle", TaskConfig(), PlannerConfig(kind="grad"))
    ctrl = closed_loop.Controller("latent", TaskConfig())
    with pytest.raises(ValueError, match="a latent controller needs a contactjax.Model"):
        closed_loop.run_episodes(env, ctrl, push_episodes, jax.random.key(0))
    other = cj.init_model(jax.random.key(0), cj.preset("quick"))  # 32x32 frames
    with pytest.raises(ValueError, match=r"model: its frames are \(3, 32, 32, 4\)"):
        closed_loop.run_episodes(env, ctrl, push_episodes, jax.random.key(0), model=other)
