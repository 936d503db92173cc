"""The closed-loop environment: functional `reset_to` / `step` over `sim` + `render`, batched.

    env = make_env(config)                        # a Config: sim, render, data.K / data.stride
    state, obs = reset_to(env, start)             # start: TrajParams [B] (tasks.Episode.start)
    state, obs = step(env, state, action)         # action [B, 5] in [-1, 1], held one frame
    obs.frames                                    # [B, K, H, W, C], the model's encoder input

`tasks.reset(env, key, task, B)` samples a task's start/goal pairs and starts them here.

The physics is the dataset's: each step is one `sim.rollout.step_frame` (frame_skip MJX steps
with the action held, the finger's sensors, the contact label), and each frame is rendered by
`render.labels.render_frame` and turned into the model's channels by `image_channels`. So
stepping the env with some actions equals `sim.rollout.rollout` of a plan that replays them,
frame for frame (tests/control/test_control_env.py).

Timing: state t is the simulator state at frame t; `step` applies the action from frame t to
t + 1 and returns the observation of frame t + 1. `Obs.contact` is the contact label of
frame t under that action (the sim's convention: the F/T sensor reads during the action).
The observation holds the last K frames spaced DataConfig.stride apart, as the model was
trained on; before the first step the history is the start frame repeated (the scene at rest,
which it is: every start has zero velocity).

`EnvState.data`, `.params` and `.view` are privileged (true state, per-episode physics, true
masks): the oracle, the metrics and the videos read them; no planner of a learned model does.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from contactjax._types import Array
from contactjax.config import Config
from contactjax.render.labels import (
    FrameState,
    RenderScene,
    image_channels,
    make_render_scene,
    render_frame,
)
from contactjax.sim import rollout as ro
from contactjax.sim.facts import SceneFacts, scene_facts
from contactjax.sim.scene import N_CTRL, build_scene


@dataclasses.dataclass(frozen=True)
class Env:
    """The static description of the environment and its device arrays (a pytree).

    Fields:
      mx: the nominal MJX model (per-episode object fields come from EnvState.params).
      render: the RenderScene of the dataset's camera.
      config: (static) the Config: sim, render, data.K and data.stride.
      facts: (static) the scene's SceneFacts (`sim.facts`): addresses, kinds, layouts.
      root_ids: (static) body_rootid of the scene's MjModel.
    """

    mx: mjx.Model
    render: RenderScene
    config: Config = dataclasses.field(metadata=dict(static=True))
    facts: SceneFacts = dataclasses.field(metadata=dict(static=True))
    root_ids: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def history(self) -> int:
        """Rendered frames kept: (K - 1) * stride + 1."""
        return (self.config.data.K - 1) * self.config.data.stride + 1

    @property
    def frame_dt(self) -> float:
        return self.config.sim.frame_dt

    @property
    def frame_shape(self) -> tuple[int, int, int, int]:
        """(K, H, W, C) of Obs.frames (per episode)."""
        r = self.config.render
        return (self.config.data.K, r.height, r.width, r.n_channels)


jax.tree_util.register_dataclass(Env, data_fields=["mx", "render"],
                                 meta_fields=["config", "facts", "root_ids"])


class Obs(NamedTuple):
    """What a learned controller sees ([B] leading).

    Fields:
      frames: [B, K, H, W, C] float32, the last K rendered frames (stride apart), channels in
        RenderConfig.channels order (rgb in [0, 1], depth in metres).
      contact: [B] bool, the contact label of the frame just left.
    """

    frames: Array
    contact: Array


class View(NamedTuple):
    """The true picture of the current frame, for videos: rgb [B, H, W, 3] uint8, mask_m and
    mask_e [B, H, W] bool."""

    rgb: Array
    mask_m: Array
    mask_e: Array


class EnvState(NamedTuple):
    """The environment's state, [B] episodes.

    Fields:
      data: mjx.Data [B] at frame t (privileged).
      params: sim.rollout.TrajParams [B] of each episode (object sizes, masses, frictions;
        qpos0/qvel0 of the start; plan None) (privileged).
      history: [B, (K-1) stride + 1, H, W, C] float32 rendered frames, the newest last.
      view: View of frame t (privileged).
      contact: [B] bool, the contact label of frame t - 1 (False at reset).
      t: [B] int32 frames since reset.
      status: [B] int32 sim.rollout.STATUS_* bits seen so far (NaN, blow-up, off the table).
    """

    data: mjx.Data
    params: ro.TrajParams
    history: Array
    view: View
    contact: Array
    t: Array
    status: Array


@functools.lru_cache(maxsize=8)
def make_env(config: Config) -> Env:
    """The environment of a run's Config (cached per config).

    Raises:
      TypeError: config is not a contactjax Config.
      ValueError: the scene cannot be built (see sim.scene.build_scene).
    """
    if not isinstance(config, Config):
        raise TypeError(f"config: expected a contactjax.Config, got {type(config).__name__}")

    with jax.ensure_compile_time_eval():
        scene = build_scene(config.sim)
        rscene = make_render_scene(scene.model, scene.geoms, scene.camera_name, config.render)
        mx = mjx.put_model(scene.model)
    return Env(mx=mx, render=rscene, config=config, facts=scene_facts(scene),
               root_ids=tuple(int(b) for b in scene.model.body_rootid))


# ---------------------------------------------------------------------------- one episode


def _render(env: Env, m_i: mjx.Model, d: mjx.Data) -> tuple[Array, View]:
    """(image [H, W, C] in the model's channels, View) of state d."""
    kin = ro.frame_kinematics(m_i, d, np.asarray(env.root_ids))
    fs = FrameState(geom_xpos=kin["geom_xpos"], geom_xmat=kin["geom_xmat"],
                    geom_size=m_i.geom_size, xpos=kin["xpos"], lin_vel=kin["lin_vel"],
                    ang_vel=kin["ang_vel"])
    fr = render_frame(env.render, fs)
    return (image_channels(fr, env.config.render.channels),
            View(rgb=fr.rgb, mask_m=fr.mask_m, mask_e=fr.mask_e))


def _obs(env: Env, history: Array, contact: Array) -> Obs:
    return Obs(frames=history[..., ::env.config.data.stride, :, :, :], contact=contact)


def _reset_one(env: Env, start: ro.TrajParams) -> EnvState:
    m_i, d = ro.init_data(env.mx, env.facts, start)
    image, view = _render(env, m_i, d)
    return EnvState(data=d, params=start,
                    history=jnp.broadcast_to(image, (env.history, *image.shape)),
                    view=view, contact=jnp.zeros((), bool), t=jnp.zeros((), jnp.int32),
                    status=ro.status_flags(env.facts, start.qpos0, start.qvel0))


def _step_one(env: Env, s: EnvState, action: Array) -> EnvState:
    m_i = ro.model_for(env.mx, env.facts, s.params)
    d, rec = ro.step_frame(m_i, env.facts, np.asarray(env.root_ids), s.data,
                           jnp.clip(action, -1.0, 1.0))
    image, view = _render(env, m_i, d)
    history = jnp.concatenate([s.history[1:], image[None]], axis=0)
    return EnvState(data=d, params=s.params, history=history, view=view,
                    contact=rec["contact"], t=s.t + 1,
                    status=s.status | ro.status_flags(env.facts, d.qpos, d.qvel))


# one program each (eagerly, a vmapped step would dispatch hundreds of primitives one by one);
# inside a caller's jit they are inlined
@jax.jit
def _reset_batch(env: Env, start: ro.TrajParams) -> EnvState:
    return jax.vmap(functools.partial(_reset_one, env))(start)


@jax.jit
def _step_batch(env: Env, state: EnvState, action: Array) -> EnvState:
    return jax.vmap(functools.partial(_step_one, env))(state, action)


# ---------------------------------------------------------------------------- the public API


def _check_start(env: Env, start: ro.TrajParams) -> int:
    nq = env.facts.nq
    shape = tuple(np.shape(start.qpos0))
    if len(shape) != 2 or shape[1] != nq:
        raise ValueError(f"start.qpos0: expected shape [B, nq={nq}], got {shape}")
    return shape[0]


def reset_to(env: Env, start: ro.TrajParams) -> tuple[EnvState, Obs]:
    """Starts B episodes at given states (jit-able; shapes checked at trace time).

    Args:
      env: from `make_env`.
      start: TrajParams with leading [B]: object sizes/masses/inertias/frictions and the
        start qpos0/qvel0 (its `plan` is ignored; tasks.Episode.start has None).

    Returns:
      (EnvState, Obs) at frame 0.

    Raises:
      ValueError: start.qpos0 is not [B, nq].
    """
    _check_start(env, start)
    state = _reset_batch(env, start._replace(plan=None))
    return state, _obs(env, state.history, state.contact)


def step(env: Env, state: EnvState, action: Array) -> tuple[EnvState, Obs]:
    """Advances B episodes by one frame (jit-able).

    Args:
      env: from `make_env`.
      state: EnvState [B].
      action: [B, 5] controls (x, y, z, yaw, finger), clipped to [-1, 1], held for one frame
        interval (SimConfig.frame_dt).

    Returns:
      (EnvState, Obs) at frame t + 1.

    Raises:
      ValueError: action is not [B, 5] for B episodes.
    """
    b = int(np.shape(state.t)[0])
    if tuple(np.shape(action)) != (b, N_CTRL):
        raise ValueError(f"action: expected shape [B={b}, {N_CTRL}], got {np.shape(action)}")
    state = _step_batch(env, state, jnp.asarray(action, jnp.float32))
    return state, _obs(env, state.history, state.contact)


def observe(env: Env, state: EnvState) -> Obs:
    """The Obs of a state (what `reset_to` and `step` return with it)."""
    return _obs(env, state.history, state.contact)


def step_many(env: Env, state: EnvState, actions: Array) -> tuple[EnvState, View, Array]:
    """`step` over F frames (lax.scan): actions [B, F, 5]; returns (the final state, the
    View of each new frame with leading [F, B], the qpos [F, B, nq] of each new frame)."""
    def one(s, a):
        s, _ = step(env, s, a)
        return s, (s.view, s.data.qpos)

    state, (views, qpos) = jax.lax.scan(one, state, jnp.swapaxes(actions, 0, 1))
    return state, views, qpos


__all__ = ["Env", "EnvState", "Obs", "View", "make_env", "observe", "reset_to", "step", "step_many"]
