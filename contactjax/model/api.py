"""The public model API (re-exported by `contactjax`): a `Model` pytree and pure functions of it.

    import contactjax as cj
    model = cj.load("runs/quick")                       # config.json + checkpoint.ckpt
    x0 = cj.encode(model, frames)                       # frames [B, K, H, W, C] -> [B, 2d]
    ro = cj.rollout(model, x0, controls, ts)            # controls [B, N-1, 5], ts [N]
    out = cj.decode(model, ro.x)                        # masks / flows at every time
    p = cj.contact_probability(model, ro.x)             # [B, N]
    pred = cj.predict(model, frames, controls, ts)      # all of the above at once

`Model` is a registered pytree: its params are the leaves and its `ModelSpec` (configs and input
geometry, hashable) is static aux data, so a Model can be passed straight into `jax.jit`,
`jax.vmap` (with in_axes=None for the model) and `jax.grad` (gradients come back as a Model).

Every function checks shapes and dtypes eagerly and raises ValueError / TypeError naming the
argument, the expected and the actual shape. Shapes are static under jit, so the same checks run
at trace time inside a user's jitted code. Each function accepts one example (frames [K, H, W, C],
x0 [2d], controls [N-1, control_dim]) or a batch with one leading axis; vmap the unbatched form.

ODE failure: outside jit `rollout` / `predict` raise `contactjax.ode.ODESolveError` when the
solver failed (step budget exhausted, step-size underflow, NaN); inside jit / vmap / grad they
cannot raise, so they return `status` (0 = success, contactjax.ode.STATUS_MESSAGES) and the
times the solver did not reach are NaN: check `status` yourself.

`load(run_dir)` reads a run directory's config.json and checkpoint.ckpt (or best.ckpt), a
contactjax.nn.serialize file whose tree holds "params" as `init_params` makes them (other
entries, such as the optimizer state, are ignored); contactjax/train/checkpoint.py documents
the whole run directory, and `save` here writes the two files `load` needs. `load(NAME)`
reads a model shipped inside the package instead (contactjax/shipped/NAME/, `shipped_models()`).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax import ode
from contactjax._files import atomic_write_text
from contactjax._types import Array, ArrayLike, PRNGKey, PyTree
from contactjax.config import Config
from contactjax.model import dynamics
from contactjax.model import model as _m
from contactjax.model.model import ModelSpec, Rollout
from contactjax.nn import serialize
from contactjax.nn.layers import param_count

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.ckpt"
BEST_FILE = "best.ckpt"
CHECKPOINTS = {"latest": CHECKPOINT_FILE, "best": BEST_FILE}


SHIPPED_DIR = Path(__file__).resolve().parents[1] / "shipped"


def shipped_models() -> tuple[str, ...]:
    """Names of the models inside the package (contactjax/shipped/NAME/config.json + its
    checkpoint), which `load(NAME)` reads; experiments/ship_model.py adds one."""
    if not SHIPPED_DIR.is_dir():
        return ()
    return tuple(sorted(d.name for d in SHIPPED_DIR.iterdir() if (d / CONFIG_FILE).is_file()))


def run_directory(run: str | Path) -> Path:
    """The directory of a run: `run` itself if it is a directory, else the shipped model named
    `run` (a bare name, no path separator).

    Raises:
      FileNotFoundError: neither a directory nor a shipped model's name.
    """
    path = Path(run)
    if path.is_dir():
        return path
    if len(path.parts) == 1 and str(run) in shipped_models():
        return SHIPPED_DIR / str(run)
    names = ", ".join(shipped_models()) or "none in this install"
    raise FileNotFoundError(f"load: {run} is neither a run directory nor a shipped model "
                            f"(shipped: {names})")


def checkpoint_file(which: str) -> str:
    """The file name of a run's "latest" or "best" (lowest held-out loss) checkpoint."""
    if which not in CHECKPOINTS:
        raise ValueError(f"which: expected one of {sorted(CHECKPOINTS)}, got {which!r}")
    return CHECKPOINTS[which]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Model:
    """A trained (or fresh) model: params are pytree leaves, the spec is static.

    Fields:
      params: {"autoencoder": {"encoder", "decoder"}, "dynamics": {"classifier", ...}}.
      spec: ModelSpec (ModelConfig, ODEConfig, K, height, width, channels); static.
    """

    params: PyTree
    spec: ModelSpec = dataclasses.field(metadata=dict(static=True))

    @property
    def frame_shape(self) -> tuple[int, int, int, int]:
        """(K, H, W, C) of one encoder input."""
        return self.spec.frame_shape

    @property
    def state_dim(self) -> int:
        """Size of x = [x_m, x_e]."""
        return self.spec.state_dim


class Decoded(NamedTuple):
    """Decoded latents (any leading axes `...`).

    mask_m, mask_e: [..., H, W] probabilities Î^s in (0, 1); flow_m, flow_e: [..., H, W, 2]
    (du, dv) in pixels per window interval (DataConfig.stride frames).
    """

    mask_m: Array
    flow_m: Array
    mask_e: Array
    flow_e: Array


class Prediction(NamedTuple):
    """`predict`'s output: the rollout, its decoding and ĉ at every time.

    x: [B, N, 2d]; contact: [B, N] probability; mask_m/mask_e: [B, N, H, W]; flow_m/flow_e:
    [B, N, H, W, 2]; status: int32 ODE status. (Without the batch axis for one example.)
    """

    x: Array
    contact: Array
    mask_m: Array
    flow_m: Array
    mask_e: Array
    flow_e: Array
    status: Array


# ---------------------------------------------------------------------------- construction


def init_model(key: PRNGKey, config: Config) -> Model:
    """A freshly initialised Model for a run config (ModelSpec.from_config)."""
    if not isinstance(config, Config):
        raise TypeError(f"config must be a contactjax.Config, got {type(config).__name__}")
    spec = ModelSpec.from_config(config)
    return Model(params=_m.init_params(key, spec), spec=spec)


def save(model: Model, run_dir: str | Path, config: Config) -> Path:
    """Writes run_dir/config.json and run_dir/checkpoint.ckpt ({"params": ...}) for `load`.

    Raises:
      ValueError: if `config` does not describe `model` (another ModelSpec).
    """
    _check_model(model)
    if ModelSpec.from_config(config) != model.spec:
        raise ValueError("config does not match model.spec: ModelSpec.from_config(config)="
                         f"{ModelSpec.from_config(config)} but model.spec={model.spec}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / CONFIG_FILE, config.to_json())
    return serialize.save(run_dir / CHECKPOINT_FILE,
                          {"params": jax.tree_util.tree_map(np.asarray, model.params)},
                          {"model_kind": config.model.kind})


def load(run_dir: str | Path, which: str = "latest") -> Model:
    """Loads a run directory's model (layout in the module docstring).

    Args:
      run_dir: the directory `contactjax train` (or `save`) wrote, or the name of a shipped
        model (`shipped_models()`).
      which: "latest" (checkpoint.ckpt) or "best" (best.ckpt: the parameters at the
        evaluation with the lowest weighted held-out loss).

    Returns:
      Model with float32 device arrays.

    Raises:
      FileNotFoundError: run_dir is neither a directory nor a shipped model's name; no
        config.json or no such checkpoint in it.
      ValueError: an unknown `which`; the checkpoint's parameters do not match the config's
        model (missing leaf, wrong shape or dtype), or the checkpoint is corrupt
        (contactjax.nn.CheckpointError).
    """
    name = checkpoint_file(which)
    run_dir = run_directory(run_dir)
    for f in (CONFIG_FILE, name):
        if not (run_dir / f).is_file():
            why = (" (it is written at the first held-out evaluation)" if f == BEST_FILE
                   else "")
            raise FileNotFoundError(f"load: {run_dir / f} does not exist{why}; a run directory "
                                    f"holds {CONFIG_FILE} and {name}")
    config = Config.load(run_dir / CONFIG_FILE)
    spec = ModelSpec.from_config(config)
    template = jax.eval_shape(lambda k: _m.init_params(k, spec), jax.random.PRNGKey(0))
    tree, _ = serialize.load(run_dir / name)
    if not isinstance(tree, dict) or "params" not in tree:
        raise ValueError(f"load: {run_dir / name} has no 'params' entry; top-level "
                         f"keys: {sorted(tree) if isinstance(tree, dict) else type(tree)}")
    params = _fill(template, tree["params"], str(run_dir / name))
    return Model(params=params, spec=spec)


def _fill(template: PyTree, loaded: Any, where: str) -> PyTree:
    """Rebuilds `template`'s exact structure from the untemplated nested dicts/lists `loaded`.

    (Untemplated loading drops empty subtrees such as parameter-free layers' {}.)
    """
    def leaf(path, t):
        node = loaded
        for k in path:
            key = k.key if isinstance(k, jax.tree_util.DictKey) else k.idx
            try:
                node = node[key]
            except (KeyError, IndexError, TypeError):
                raise ValueError(f"load: {where} has no parameter params"
                                 f"{jax.tree_util.keystr(path)} that the config's model "
                                 "needs (another model kind or size?)") from None
        a = np.asarray(node)
        if a.shape != t.shape or a.dtype != t.dtype:
            raise ValueError(f"load: {where}: params{jax.tree_util.keystr(path)} has shape "
                             f"{a.shape} dtype {a.dtype}; the config's model expects "
                             f"{t.shape} {t.dtype}")
        return jnp.asarray(a)

    return jax.tree_util.tree_map_with_path(leaf, template)


# ---------------------------------------------------------------------------- checks


def _check_model(model: Any) -> None:
    if not isinstance(model, Model):
        raise TypeError(f"model must be a contactjax.Model, got {type(model).__name__}")


def _as_float_array(name: str, v: ArrayLike) -> Array:
    a = v if isinstance(v, jax.Array) else jnp.asarray(v)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise TypeError(f"{name} must be a floating-point array, got dtype {a.dtype} (shape "
                        f"{a.shape})" + ("; convert rgb to float in [0, 1] and depth to metres"
                                         if name == "frames" else ""))
    return a


def _check_frames(model: Model, frames: ArrayLike) -> tuple[Array, bool]:
    """(frames as [B, K, H, W, C], whether a batch axis was given)."""
    f = _as_float_array("frames", frames)
    K, H, W, C = model.spec.frame_shape
    want = f"[B, K={K}, H={H}, W={W}, C={C}] or [K, H, W, C]"
    if f.ndim not in (4, 5):
        raise ValueError(f"frames must have shape {want}; got shape {f.shape}")
    got = f.shape[-4:]
    for name, n, m in (("K (frames per input)", got[0], K), ("H (image height)", got[1], H),
                       ("W (image width)", got[2], W), ("C (channels)", got[3], C)):
        if n != m:
            raise ValueError(f"frames must have shape {want}; got shape {f.shape}: wrong {name}, "
                             f"{n} instead of {m}" + (f" (channels {model.spec.channels})"
                                                       if name.startswith("C") else ""))
    batched = f.ndim == 5
    return (f if batched else f[None]), batched


def _check_state(model: Model, name: str, x: ArrayLike) -> Array:
    a = _as_float_array(name, x)
    if a.ndim < 1 or a.shape[-1] != model.state_dim:
        raise ValueError(f"{name} must have shape [..., {model.state_dim}] (x = [x_m, x_e], "
                         f"2 x latent_dim {model.spec.latent_dim}); got shape {a.shape}")
    return a


def _check_rollout_args(model: Model, x0: ArrayLike, controls: ArrayLike, ts: ArrayLike
                        ) -> tuple[Array, Array, Array, bool]:
    x0 = _check_state(model, "x0", x0)
    if x0.ndim not in (1, 2):
        raise ValueError(f"x0 must have shape [B, {model.state_dim}] or [{model.state_dim}]; "
                         f"got shape {x0.shape}")
    u = _as_float_array("controls", controls)
    ts = _as_float_array("ts", ts)
    if ts.ndim != 1 or ts.shape[0] < 2:
        raise ValueError(f"ts must have shape [N] with N >= 2 save times; got shape {ts.shape}")
    n = ts.shape[0]
    nu = model.spec.control_dim
    batched = x0.ndim == 2
    want = f"[B={x0.shape[0]}, N-1={n - 1}, {nu}]" if batched else f"[N-1={n - 1}, {nu}]"
    expect = (x0.shape[0], n - 1, nu) if batched else (n - 1, nu)
    if u.shape != expect:
        hint = ""
        if u.ndim == len(expect) and u.shape[-2] != n - 1:
            hint = (f": controls has {u.shape[-2]} intervals but ts has {n} times (one control "
                    f"per interval [ts[j], ts[j+1]) is needed)")
        raise ValueError(f"controls must have shape {want} for x0 of shape {x0.shape} and ts "
                         f"of shape {ts.shape}; got shape {u.shape}{hint}")
    if not batched:
        x0, u = x0[None], u[None]
    return x0, u, ts, batched


def _raise_if_failed(status: Array, num_steps: Array, where: str) -> None:
    if isinstance(status, jax.core.Tracer):
        return  # traced: the caller reads status
    st = np.asarray(status)
    if np.all(st == ode.SUCCESS):
        return
    code = int(st.flat[np.flatnonzero(st != ode.SUCCESS)[0]])
    advice = ("Raise ODEConfig.steps_per_interval or set ODEConfig.fixed_fallback=True"
              if code == ode.TOLERANCE_EXCEEDED else
              "Raise ODEConfig.max_steps, loosen rtol/atol, or use method='rk4'")
    raise ode.ODESolveError(
        f"{where}: the latent ODE solve failed: {ode.STATUS_MESSAGES.get(code, code)} (status "
        f"{code}, {np.asarray(num_steps).tolist()} steps). {advice}; inside jit read the "
        "returned status instead.")


# ---------------------------------------------------------------------------- jitted cores
# The public functions check on the host, then call these (spec static): eager calls compile
# once per shape instead of dispatching op by op; under a caller's jit they are inlined.


@functools.partial(jax.jit, static_argnums=1)
def _encode_core(params: PyTree, spec: ModelSpec, frames: Array) -> Array:
    return _m.encode(params, spec, frames)


@functools.partial(jax.jit, static_argnums=1)
def _decode_core(params: PyTree, spec: ModelSpec, x: Array) -> Decoded:
    out = _m.decode(params, spec, x)
    return Decoded(mask_m=jax.nn.sigmoid(out["mask_m"]), flow_m=out["flow_m"],
                   mask_e=jax.nn.sigmoid(out["mask_e"]), flow_e=out["flow_e"])


@functools.partial(jax.jit, static_argnums=1)
def _contact_core(params: PyTree, spec: ModelSpec, x: Array) -> Array:
    return jax.nn.sigmoid(_m.contact_logits(params, spec, x))


@functools.partial(jax.jit, static_argnums=(1, 5))
def _rollout_core(params: PyTree, spec: ModelSpec, x0: Array, u: Array, ts: Array,
                  hard_gate: bool) -> Rollout:
    return _m.rollout(params, spec, x0, u, ts, hard_gate)


# ---------------------------------------------------------------------------- the functions


def encode(model: Model, frames: ArrayLike) -> Array:
    """ψ (eq. 12): x = [x_m, x_e] from K frames.

    Args:
      model: a Model.
      frames: [B, K, H, W, C] or [K, H, W, C] float32, channels in RenderConfig.channels order:
        rgb in [0, 1], depth in metres; the last of the K frames is the time of x.

    Returns:
      x: [B, 2d] (or [2d]) float32; `split_state` gives (x_m, x_e).

    Raises:
      TypeError: non-Model model or non-floating frames.
      ValueError: wrong number of frames K, image size or channels.
    """
    _check_model(model)
    f, batched = _check_frames(model, frames)
    x = _encode_core(model.params, model.spec, f)
    return x if batched else x[0]


def split_state(model: Model, x: ArrayLike) -> tuple[Array, Array]:
    """(x_m, x_e): [..., d] each, from x [..., 2d]."""
    _check_model(model)
    x = _check_state(model, "x", x)
    d = model.spec.latent_dim
    return x[..., :d], x[..., d:]


def decode(model: Model, x: ArrayLike) -> Decoded:
    """φ (eq. 13) of x_m and of x_e with the shared decoder.

    Args:
      x: [..., 2d] latents (e.g. a rollout [B, N, 2d]).

    Returns:
      Decoded(mask_m, flow_m, mask_e, flow_e): masks [..., H, W] probabilities, flows
      [..., H, W, 2] in pixels per window interval.

    Raises:
      ValueError: x's last axis is not 2 * latent_dim.
    """
    _check_model(model)
    x = _check_state(model, "x", x)
    return _decode_core(model.params, model.spec, x)


def contact_probability(model: Model, x: ArrayLike) -> Array:
    """ĉ(x_m, x_e) in (0, 1): x [..., 2d] -> [...].

    Raises:
      ValueError: x's last axis is not 2 * latent_dim.
    """
    _check_model(model)
    x = _check_state(model, "x", x)
    return _contact_core(model.params, model.spec, x)


def rollout(model: Model, x0: ArrayLike, controls: ArrayLike, ts: ArrayLike, *,
            hard_gate: bool = False) -> Rollout:
    """Eq. 18: x̂(ts) from x0 under piecewise-constant controls (contactjax.ode, ODEConfig).

    Args:
      x0: [B, 2d] or [2d] latents at ts[0].
      controls: [B, N-1, control_dim] or [N-1, control_dim], controls[..., j, :] held on
        [ts[j], ts[j+1]) (u in [-1, 1] as in the simulator).
      ts: [N] strictly increasing times in seconds. The simulator holds a control for one
        frame interval (SimConfig.frame_dt), so to replay recorded controls use
        ts = t0 + arange(N) * frame_dt and take every DataConfig.stride-th output as the
        training window times (as `loss_terms` does).
      hard_gate: gate the residual with 1{ĉ > 0.5} instead of ĉ (an evaluation ablation).

    Returns:
      Rollout(x [B, N, 2d] or [N, 2d], status int32, num_steps int32, max_error float).

    Raises:
      ValueError: shapes that do not fit (controls of the wrong length for ts, x0 of the wrong
        size, non-monotone ts).
      contactjax.ode.ODESolveError: outside jit, when the solve failed (inside jit read status).
    """
    _check_model(model)
    x0, u, ts, batched = _check_rollout_args(model, x0, controls, ts)
    if not isinstance(ts, jax.core.Tracer):
        d = np.diff(np.asarray(ts, np.float64))
        if not np.all(d > 0):
            raise ValueError(f"ts must be strictly increasing, got {np.asarray(ts).tolist()}")
    r = _rollout_core(model.params, model.spec, x0, u, ts, hard_gate)
    _raise_if_failed(r.status, r.num_steps, "rollout")
    x = r.x if batched else r.x[0]
    return r._replace(x=x)


def predict(model: Model, frames: ArrayLike, controls: ArrayLike, ts: ArrayLike, *,
            hard_gate: bool = False) -> Prediction:
    """encode -> rollout -> decode and ĉ at every save time.

    Args:
      frames: [B, K, H, W, C] or [K, H, W, C] (see `encode`), the state at ts[0].
      controls: [B, N-1, control_dim] or [N-1, control_dim] (see `rollout`).
      ts: [N] increasing times (s).
      hard_gate: see `rollout`.

    Returns:
      Prediction (see its docstring).

    Raises:
      as `encode` and `rollout`.
    """
    _check_model(model)
    f, batched = _check_frames(model, frames)
    x0 = _encode_core(model.params, model.spec, f)
    if not batched:
        x0 = x0[0]
    r = rollout(model, x0, controls, ts, hard_gate=hard_gate)
    dec = decode(model, r.x)
    return Prediction(x=r.x, contact=contact_probability(model, r.x), mask_m=dec.mask_m,
                      flow_m=dec.flow_m, mask_e=dec.mask_e, flow_e=dec.flow_e, status=r.status)


def param_counts(model_or_config: Model | Config) -> dict[str, int]:
    """Parameter counts: autoencoder, classifier, residual and black-box vector fields, total."""
    if isinstance(model_or_config, Model):
        spec = model_or_config.spec
        params = model_or_config.params
    elif isinstance(model_or_config, Config):
        spec = ModelSpec.from_config(model_or_config)
        params = jax.eval_shape(lambda k: _m.init_params(k, spec), jax.random.PRNGKey(0))
    else:
        raise TypeError(f"model_or_config must be a Model or a Config, got "
                        f"{type(model_or_config).__name__}")
    out = dynamics.param_counts(spec.model)
    out["autoencoder"] = param_count(params["autoencoder"])
    out["total"] = param_count(params)
    return out


__all__ = ["BEST_FILE", "CHECKPOINTS", "CHECKPOINT_FILE", "CONFIG_FILE", "Decoded", "Model",
           "Prediction", "Rollout", "SHIPPED_DIR", "checkpoint_file", "contact_probability",
           "decode", "encode", "init_model", "load", "param_counts", "predict", "rollout",
           "run_directory", "save", "shipped_models", "split_state"]
