"""Closed-loop episodes: a controller replans, the environment executes, the task is scored.

    ctrl = Controller(kind="latent", task=TaskConfig(name="push"), planner=PlannerConfig())
    out = run_episodes(env, ctrl, episodes, key, model=model)    # episodes: tasks.Episode [B]
    out.records                                                  # one dict per episode

Controllers (`Controller.kind`):
  latent  a learned model (`api.Model`): the last K frames are encoded, the planner minimises
          the latent cost toward the encoded goal frames (control/latent.py);
  oracle  the same planner with MJX as the model and the cost on the true pose (oracle.py);
          sampling planners only (MJX's solver loop has no reverse-mode gradient);
  hold    the do-nothing baseline: the pusher holds its start position (the centring springs'
          rest control, x / XY_REACH and y / XY_REACH; z, yaw and finger 0);
  random  the random baseline: the dataset's smooth random (OU) controls, open loop.

One replanning step: `plan_step` (jitted, timed on the host) chooses the next
PlannerConfig.frames_per_replan frames of actions for all B episodes; `execute` (jitted) runs
them through `env.step` and scores every new frame. An episode is done at its first successful
frame or at the time limit (TaskConfig.time_limit_frames); its final errors are those of that
frame. Episodes the simulator flags (NaN, blow-up, object off the table) count as failures and
carry their status. The batch stops early when every episode is done.

For a latent controller each step also records the model's one-step prediction: the latent it
predicted for the state after the executed actions, compared with the encoding of the frames
actually observed there (`pred_err`, mean squared latent error), and its decoded masks (videos).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PRNGKey
from contactjax.config import CostConfig, PlannerConfig, TaskConfig
from contactjax.control import diagnose, latent, oracle, planners, tasks
from contactjax.control import env as envlib
from contactjax.control.env import Env, EnvState
from contactjax.model import api
from contactjax.sim import controls
from contactjax.sim import rollout as ro
from contactjax.sim.scene import N_CTRL, XY_REACH

KINDS = ("latent", "oracle", "hold", "random")
# the object's true xy and its true mask's xy (diagnose.mask_xy) at the final frame
FINAL_XY = ("obj_x", "obj_y", "mask_x", "mask_y")
GRADIENT_PLANNERS = ("grad", "cem_grad")  # need the model's reverse-mode gradient


# The planner and cost for learned models, tuned on the cpu models' latents (experiments/
# control_sweep.py; experiments/RESULTS.md, "Control with the cpu models"): one fixed RK4 step
# per planned action keeps a replanning step a fixed, small cost.
LATENT_PLANNER = PlannerConfig(ode="rk4", samples=128, elites=16, iterations=4, init_std=1.0)
LATENT_COST = CostConfig(w_m=0.2)
# The oracle's, tuned on MJX (experiments/RESULTS.md, "the planners on the oracle"): 16 samples
# and 2 iterations solve the push with exact dynamics, at an eighth of the default's cost.
ORACLE_PLANNER = PlannerConfig(samples=16, elites=4, iterations=2)


def default_cost(task: str, kind: str = "oracle") -> CostConfig:
    """The cost weights for a task and controller kind: reach ignores the object (w_e = 0);
    the push tasks weigh the pusher (whose goal is behind the pushed object) below the object,
    at LATENT_COST's weights for a learned model."""
    if task == "reach":
        return CostConfig(w_m=1.0, w_e=0.0)
    return LATENT_COST if kind == "latent" else CostConfig()


@dataclasses.dataclass(frozen=True)
class Controller:
    """How actions are chosen (static, hashable).

    Fields:
      kind: "latent", "oracle", "hold" or "random" (module docstring).
      task: the TaskConfig (the time limit; the oracle's cost).
      planner: the PlannerConfig (baselines use only its frames_per_replan).
      cost: the CostConfig; None: `default_cost(task.name)`.
    """

    kind: str
    task: TaskConfig
    planner: PlannerConfig = PlannerConfig()
    cost: CostConfig | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Controller.kind={self.kind!r} is invalid; expected one of {KINDS}")
        if not isinstance(self.task, TaskConfig):
            raise TypeError(f"Controller.task: expected a TaskConfig, got "
                            f"{type(self.task).__name__}")
        if not isinstance(self.planner, PlannerConfig):
            raise TypeError(f"Controller.planner: expected a PlannerConfig, got "
                            f"{type(self.planner).__name__}")
        if self.kind == "oracle" and self.planner.kind in GRADIENT_PLANNERS:
            raise ValueError(f"Controller: the oracle cannot use the {self.planner.kind!r} "
                             "planner: MJX's constraint solver (more than one iteration) is a "
                             "lax.while_loop, which JAX cannot differentiate in reverse mode")
        if self.cost is None:
            object.__setattr__(self, "cost", default_cost(self.task.name, self.kind))

    @property
    def plans(self) -> bool:
        """Whether a planner runs (latent, oracle)."""
        return self.kind in ("latent", "oracle")

    @property
    def n_replans(self) -> int:
        """Replanning steps that cover the time limit."""
        return math.ceil(self.task.time_limit_frames / self.planner.frames_per_replan)


class CtrlState(NamedTuple):
    """A controller's state, [B] episodes (fields a kind does not use are small zeros).

    Fields:
      mean: [B, T, 5] warm start (the shifted previous plan).
      key: [B] PRNG keys.
      goal: latent.LatentGoal [B] (latent) or oracle.PoseGoal [B] (oracle).
      pred_x: [B, 2d] latent the model predicted for the current state (latent).
      pred_err: [B] sum of squared one-step latent prediction errors; pred_n: [B] their count.
      fixed: [B, L, 5] the baselines' open-loop actions (hold: repeated; random: OU).
      step: [] int32 replanning steps taken.
    """

    mean: Array
    key: Array
    goal: Any
    pred_x: Array
    pred_err: Array
    pred_n: Array
    fixed: Array
    step: Array


class Tracker(NamedTuple):
    """Scoring of [B] episodes: done, t_success (frame of the first success, -1 if none),
    final (tasks.errors dict at the final frame), frames (frames until done)."""

    done: Array
    t_success: Array
    final: dict
    frames: Array


# ---------------------------------------------------------------------------- init


def _baseline_actions(ctrl: Controller, env: Env, episodes: tasks.Episode,
                      keys: Array) -> Array:
    """[B, L, 5] open-loop actions of a baseline, L = n_replans * frames_per_replan."""
    b = episodes.index.shape[0]
    length = ctrl.n_replans * ctrl.planner.frames_per_replan
    if ctrl.kind == "hold":
        px, py = env.facts.pusher_qpos_adr[:2]
        q = episodes.start.qpos0
        u = jnp.zeros((b, N_CTRL)).at[:, 0].set(q[:, px] / XY_REACH).at[:, 1].set(
            q[:, py] / XY_REACH)
        return jnp.broadcast_to(jnp.clip(u, -1, 1)[:, None], (b, length, N_CTRL))
    if ctrl.kind == "random":
        c = env.config.sim.control
        ou = jax.vmap(lambda k: controls.ou_sequence(k, length, env.frame_dt, c.ou_theta,
                                                     c.ou_sigma))(keys)
        return jnp.clip(ou, -1.0, 1.0)
    return jnp.zeros((b, 1, N_CTRL))


def _goal(ctrl: Controller, model: api.Model | None, episodes: tasks.Episode) -> Any:
    if ctrl.kind == "latent":
        return latent.goal_of(model, episodes.goal_frames)
    if ctrl.kind == "oracle":
        return oracle.PoseGoal(pose=episodes.goal, yaw_period=episodes.yaw_period)
    return jnp.zeros(episodes.index.shape)


@functools.partial(jax.jit, static_argnums=0)
def init_controller(ctrl: Controller, env: Env, model: api.Model | None,
                    episodes: tasks.Episode, key: PRNGKey) -> CtrlState:
    """The controller's state for B episodes (the goal encoded once, zero warm starts); each
    episode's noise comes from fold_in(key, its index)."""
    b = episodes.index.shape[0]
    # one key per episode from its index: an episode's noise does not depend on its batch
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i)))(episodes.index)
    d = model.state_dim if ctrl.kind == "latent" else 1
    return CtrlState(mean=jnp.zeros((b, ctrl.planner.horizon, N_CTRL)),
                     key=keys[:, 0], goal=_goal(ctrl, model, episodes),
                     pred_x=jnp.zeros((b, d)), pred_err=jnp.zeros((b,)), pred_n=jnp.zeros((b,)),
                     fixed=_baseline_actions(ctrl, env, episodes, keys[:, 1]),
                     step=jnp.zeros((), jnp.int32))


def init_tracker(b: int) -> Tracker:
    nan = jnp.full((b,), jnp.nan, jnp.float32)
    final = {k: nan for k in ("pos_m", "yaw_rad", "pusher_pos_m", "pusher_yaw_rad",
                              "finger_rad", "coverage", *FINAL_XY)}
    return Tracker(done=jnp.zeros((b,), bool), t_success=jnp.full((b,), -1, jnp.int32),
                   final=final, frames=jnp.zeros((b,), jnp.int32))


# ---------------------------------------------------------------------------- one replan


def _expand(ctrl: Controller, plan: Array) -> Array:
    """[..., T, 5] plan -> [..., execute * repeat, 5] per-frame actions to execute."""
    p = ctrl.planner
    return jnp.repeat(plan[..., :p.execute, :], p.action_repeat, axis=-2)


def _plan_latent(ctrl: Controller, env: Env, model: api.Model, x0: Array, cs: CtrlState
                 ) -> tuple[Array, Array, Array]:
    """(plans [B, T, 5], predicted next latents [B, 2d], predicted masks [B, 2, H, W])."""
    p = ctrl.planner
    model_fn = latent.rollout_fn(latent.with_solver(model, p.ode), p.action_repeat * env.frame_dt)
    cost_fn = latent.cost_fn_of(model, ctrl.cost)

    def one(x, goal, mean, key):
        res = planners.plan(p, planners.make_objective(model_fn, cost_fn, x, goal), mean, key)
        x_next = model_fn(x, res.actions[None])[0, p.execute]
        return res.actions, x_next

    plans, x_next = jax.vmap(one)(x0, cs.goal, cs.mean, cs.key)
    return plans, x_next, latent.predicted_masks(model, x_next)


def _plan_oracle(ctrl: Controller, env: Env, state: EnvState, cs: CtrlState) -> Array:
    p = ctrl.planner
    model_fn = oracle.rollout_fn(env, p.action_repeat)
    cost_fn = oracle.cost_fn_of(ctrl.task, ctrl.cost)

    def one(data, params, goal, mean, key):
        x0 = oracle.OracleState(data=data, params=params)
        return planners.plan(p, planners.make_objective(model_fn, cost_fn, x0, goal), mean,
                             key).actions

    return jax.vmap(one)(state.data, state.params, cs.goal, cs.mean, cs.key)


@functools.partial(jax.jit, static_argnums=0)
def plan_step(ctrl: Controller, env: Env, model: api.Model | None, state: EnvState,
              cs: CtrlState) -> tuple[Array, CtrlState, Array]:
    """One replanning step for B episodes.

    Returns:
      (actions [B, frames_per_replan, 5] to execute, the new CtrlState, the predicted masks
      [B, 2, H, W] of the state after them (zeros unless latent)).
    """
    p = ctrl.planner
    b = state.t.shape[0]
    h, w = env.config.render.height, env.config.render.width
    masks = jnp.zeros((b, 2, h, w))
    keys = jax.vmap(lambda k: jax.random.split(k))(cs.key)
    cs = cs._replace(key=keys[:, 0])
    if ctrl.kind == "latent":
        x0 = api.encode(model, envlib.observe(env, state).frames)
        err = jnp.mean(jnp.square(x0 - cs.pred_x), axis=-1)
        counted = (cs.step > 0).astype(jnp.float32)
        cs = cs._replace(pred_err=cs.pred_err + counted * err, pred_n=cs.pred_n + counted)
        plans, x_next, masks = _plan_latent(ctrl, env, model, x0, cs._replace(key=keys[:, 1]))
        cs = cs._replace(pred_x=x_next)
    elif ctrl.kind == "oracle":
        plans = _plan_oracle(ctrl, env, state, cs._replace(key=keys[:, 1]))
    if ctrl.plans:
        actions = _expand(ctrl, plans)
        cs = cs._replace(mean=jax.vmap(lambda a: planners.shift(a, p.execute))(plans))
    else:
        f = p.frames_per_replan
        actions = jax.lax.dynamic_slice_in_dim(cs.fixed, cs.step * f, f, axis=1)
    return actions, cs._replace(step=cs.step + 1), masks


@functools.partial(jax.jit, static_argnums=0)
def execute(task: TaskConfig, env: Env, state: EnvState, episodes: tasks.Episode,
            actions: Array, tracker: Tracker) -> tuple[EnvState, Tracker]:
    """Runs actions [B, F, 5] through the environment and scores each new frame (one program
    per task, whichever controller chose the actions)."""
    state, views, qpos = envlib.step_many(env, state, actions)
    t0 = state.t - actions.shape[1]
    z_adr = env.facts.object_qpos_adr[0] + 2

    def score(tr, f):
        pose = tasks.pose_of(env.facts, qpos[f])
        err = tasks.errors(pose, episodes.goal, episodes.yaw_period, episodes.footprint)
        m_xy = diagnose.mask_xy(env.render.camera, views.mask_e[f].astype(jnp.float32),
                                qpos[f][:, z_adr])
        err = {**err, "obj_x": pose.obj_xy[:, 0], "obj_y": pose.obj_xy[:, 1],
               "mask_x": m_xy[:, 0], "mask_y": m_xy[:, 1]}
        t = t0 + f + 1
        live = ~tr.done & (t <= task.time_limit_frames)
        ok = tasks.success(task, err) & (state.status == ro.STATUS_OK) & live
        final = {k: jnp.where(live, err[k], v) for k, v in tr.final.items()}
        return Tracker(done=tr.done | ok | (t >= task.time_limit_frames),
                       t_success=jnp.where(ok, t, tr.t_success), final=final,
                       frames=jnp.where(live, t, tr.frames)), None

    tracker, _ = jax.lax.scan(score, tracker, jnp.arange(actions.shape[1]))
    return state, tracker


# ---------------------------------------------------------------------------- episodes


class EpisodeOutput(NamedTuple):
    """`run_episodes`' result: records (one JSON-ready dict per episode), plan_ms (host wall
    time of each replanning step after the first, ms), compile_s (the first step's), and
    video (None, or per replanning step a dict of numpy arrays of the first `video` episodes:
    rgb [g, H, W, 3], mask_m, mask_e [g, H, W], pred [g, 2, H, W])."""

    records: list
    plan_ms: list
    compile_s: float
    video: list | None


def _records(ctrl: Controller, env: Env, episodes: tasks.Episode, tracker: Tracker,
             state: EnvState, cs: CtrlState) -> list[dict]:
    tr = jax.tree.map(np.asarray, tracker)
    status, index = np.asarray(state.status), np.asarray(episodes.index)
    goal_dist = np.asarray(episodes.goal_dist)
    pred = np.asarray(cs.pred_err) / np.maximum(np.asarray(cs.pred_n), 1)
    dt = env.frame_dt
    out = []
    for i in range(index.shape[0]):
        ok = bool(tr.t_success[i] >= 0)
        f = {k: float(v[i]) for k, v in tr.final.items()}
        out.append({
            "index": int(index[i]), "success": ok,
            "time_to_success_s": float(tr.t_success[i] * dt) if ok else None,
            "frames": int(tr.frames[i]), "status": int(status[i]),
            "final_pos_err_m": f["pos_m"], "final_yaw_err_deg": math.degrees(f["yaw_rad"]),
            "final_pusher_pos_err_m": f["pusher_pos_m"],
            "final_pusher_yaw_err_deg": math.degrees(f["pusher_yaw_rad"]),
            "final_finger_err_deg": math.degrees(f["finger_rad"]),
            "final_coverage": f["coverage"] if math.isfinite(f["coverage"]) else None,
            "goal_dist_m": float(goal_dist[i]),
            "pred_err": float(pred[i]) if ctrl.kind == "latent" else None,
        })
    return out


@jax.jit
def _object_error(env: Env, masks: Array, state: EnvState) -> Array:
    """[B] distance from the object's xy in predicted masks [B, 2, H, W] (diagnose.mask_xy) to
    its true xy in `state`."""
    a = env.facts.object_qpos_adr[0]
    q = state.data.qpos
    xy = diagnose.mask_xy(env.render.camera, masks[:, 1], q[:, a + 2])
    return jnp.linalg.norm(xy - q[:, a:a + 2], axis=-1)


def _add_outcomes(records: list[dict], env: Env, model: api.Model, x_first: Array,
                  actions: np.ndarray, episodes: tasks.Episode, tracker: Tracker,
                  goal_x: Array, task: str) -> None:
    """Adds the model's predicted outcome of the executed actions (control/diagnose.py) to
    each record."""
    # an episode ends at frame `frames` (1-based): the rollout's index of that state
    frames = np.clip(np.asarray(tracker.frames), 0, actions.shape[1])
    fields = diagnose.outcome_fields(env, model, x_first, actions, frames, goal_x, episodes,
                                     {k: np.asarray(v) for k, v in tracker.final.items()}, task)
    for rec, f in zip(records, fields, strict=True):
        rec.update(f)


def _checked_model(ctrl: Controller, env: Env, model: api.Model | None) -> api.Model | None:
    """The model a latent controller plans with (checked against the env), else None."""
    if ctrl.kind != "latent":
        return None
    if not isinstance(model, api.Model):
        raise ValueError("model: a latent controller needs a contactjax.Model, got "
                         f"{type(model).__name__}")
    if tuple(model.frame_shape) != env.frame_shape:
        raise ValueError(f"model: its frames are {tuple(model.frame_shape)} (K, H, W, C) "
                         f"but the environment renders {env.frame_shape}")
    return model


def run_episodes(env: Env, ctrl: Controller, episodes: tasks.Episode, key: PRNGKey, *,
                 model: api.Model | None = None, video: int = 0,
                 on_step: Callable[[int], None] | None = None,
                 stop_early: bool = True) -> EpisodeOutput:
    """Runs B episodes in closed loop, batched (host loop over replanning steps).

    Args:
      env: from control.env.make_env.
      ctrl: the Controller.
      episodes: tasks.Episode [B].
      key: PRNG key of the planners' and baselines' noise.
      model: the api.Model of a latent controller (else None).
      video: keep the frames of the first `video` episodes for videos.
      on_step: called with the number of replanning steps done (progress).
      stop_early: stop when every episode is done (False: always run to the time limit, as a
        benchmark of episodes/s should).

    Returns:
      EpisodeOutput.

    Raises:
      ValueError: a latent controller without a model, or a model whose frames do not match
        the environment's.
    """
    model = _checked_model(ctrl, env, model)
    b = int(episodes.index.shape[0])
    state, _ = envlib.reset_to(env, episodes.start)
    cs = init_controller(ctrl, env, model, episodes, key)
    # committed like the jitted steps' outputs, so that the second step reuses the first's
    # program (jit's cache tells committed from uncommitted arrays)
    device = next(iter(jax.tree.leaves(env.mx)[0].devices()))
    state, cs, tracker = jax.device_put((state, cs, init_tracker(b)), device)
    log = _HostLog(b, min(video, b))
    x_first = (api.encode(model, envlib.observe(env, state).frames) if model is not None
               else None)
    for r in range(ctrl.n_replans):
        t0 = time.perf_counter()
        actions, cs, masks = jax.block_until_ready(plan_step(ctrl, env, model, state, cs))
        log.timed(r, time.perf_counter() - t0)
        live = ~np.asarray(tracker.done)
        state, tracker = execute(ctrl.task, env, state, episodes, actions, tracker)
        log.stepped(env, model, actions, live, masks, state)
        if on_step is not None:
            on_step(r + 1)
        if stop_early and bool(np.all(np.asarray(tracker.done))):
            break
    records = _records(ctrl, env, episodes, tracker, state, cs)
    if model is not None:
        for rec, e, n in zip(records, log.step_err, log.step_n, strict=True):
            rec["step_obj_err_m"] = float(e / n) if n else None
        _add_outcomes(records, env, model, x_first, np.concatenate(log.executed, axis=1),
                      episodes, tracker, cs.goal.x, ctrl.task.name)
    return EpisodeOutput(records=records, plan_ms=log.plan_ms, compile_s=log.compile_s,
                         video=log.frames if log.video else None)


class _HostLog:
    """What `run_episodes` keeps on the host step by step: timings, the executed actions,
    the model's one-step object errors (sum and count per episode), video frames."""

    def __init__(self, b: int, video: int):
        self.video = video
        self.plan_ms, self.compile_s, self.frames, self.executed = [], 0.0, [], []
        self.step_err, self.step_n = np.zeros(b), np.zeros(b)

    def timed(self, r: int, seconds: float) -> None:
        if r == 0:
            self.compile_s = seconds  # the first step compiles
        else:
            self.plan_ms.append(1e3 * seconds)

    def stepped(self, env: Env, model: api.Model | None, actions: Array, live: np.ndarray,
                masks: Array, state: EnvState) -> None:
        """After a step: live [B] are the episodes not done before it."""
        self.executed.append(np.asarray(actions))
        if model is not None:  # the model's prediction of this step's outcome, in metres
            e = np.asarray(_object_error(env, masks, state))
            ok = live & np.isfinite(e)
            self.step_err += np.where(ok, e, 0.0)
            self.step_n += ok
        g = self.video
        if g:
            self.frames.append({"rgb": np.asarray(state.view.rgb[:g]),
                                "mask_m": np.asarray(state.view.mask_m[:g]),
                                "mask_e": np.asarray(state.view.mask_e[:g]),
                                "pred": np.asarray(masks[:g])})


__all__ = ["Controller", "CtrlState", "EpisodeOutput", "GRADIENT_PLANNERS", "KINDS",
           "LATENT_COST", "LATENT_PLANNER", "ORACLE_PLANNER", "Tracker",
           "default_cost", "execute", "init_controller", "init_tracker", "plan_step",
           "run_episodes"]
