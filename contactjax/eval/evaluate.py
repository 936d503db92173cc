"""Evaluating trained runs on held-out trajectories: the numbers behind `contactjax evaluate`.

For every run directory (config.json + checkpoint.ckpt, written by `contactjax train`):

1. **Fit data** (training distribution): the first `EvalConfig.fit_traj` trajectories of the
   run's own training pool (same keys as the trainer's on-device pool: chunk c of
   `fold_in(key(DataConfig.seed), 0)`), cut into training-length windows and encoded. On these
   latents the linear pose probe (`probes`) and the classical baselines (`baselines`: hold,
   DMDc, eDMDc, SINDYc) are fitted, in this run's latent space.
2. **Held-out splits**, simulated from keys the trainer never uses (`fold_in(key, 2)` in
   distribution, `fold_in(key, 3)` out of distribution): `n_traj` trajectories long enough for
   windows of `horizon_s` seconds; the OOD split changes the objects' size, mass and friction
   ranges (`OODConfig`) and nothing else.
3. For each window: encode x(t_i) at every window time (the targets of eq. 19), roll out from
   x(t_0) alone under the recorded controls (the model's latent ODE, soft gate and hard gate
   1{c > 0.5}; and every baseline), decode, classify, probe, and accumulate per-horizon sums
   (`metrics`). A rollout that becomes non-finite (the ODE solver failed, or a baseline
   diverged) is excluded from the means of its variant and counted in `diverged_fraction`.

The result of one run is a dict in the schema of `report.py`; `evaluate_runs` writes the report.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PyTree
from contactjax.config import Config, ObjectConfig, SimConfig, _check_int, _check_pair, _fail
from contactjax.eval import baselines as bl
from contactjax.eval import metrics as mt
from contactjax.eval import probes as pr

BASELINE_LABELS = {"hold": "hold", "dmdc": "DMDc", "edmdc": "eDMDc", "sindyc": "SINDYc"}
SPLIT_KEYS = {"in_distribution": 2, "ood": 3}  # fold_in indices; the trainer uses 0 and 1


# ---------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class OODConfig:
    """Object ranges of the out-of-distribution split; None keeps the training range.

    The defaults lie outside `ObjectConfig`'s defaults (size 0.03-0.05 m, mass 0.1-0.3 kg,
    friction 0.4-0.8): larger, heavier, grippier and slipperier objects.
    """

    size_range: tuple[float, float] | None = (0.05, 0.065)
    mass_range: tuple[float, float] | None = (0.35, 0.6)
    friction_range: tuple[float, float] | None = (0.15, 0.3)

    def __post_init__(self):
        o = "OODConfig"
        if self.size_range is not None:
            _check_pair(o, "size_range", self.size_range, 0.005, 0.5, lo_open=True)
        if self.mass_range is not None:
            _check_pair(o, "mass_range", self.mass_range, 0.0, 100.0, lo_open=True)
        if self.friction_range is not None:
            _check_pair(o, "friction_range", self.friction_range, 0.0, 5.0, lo_open=True)


@dataclass(frozen=True)
class EvalConfig:
    """What `evaluate_runs` measures.

    horizon_s: longest rollout horizon (simulated seconds); the window has
      H = ceil(horizon_s / (stride * frame_dt)) intervals.
    n_traj: held-out trajectories per split; starts_per_traj: windows per trajectory (evenly
      spaced starts over the training windows' start range, so held-out windows cover the same
      phases of a trajectory as training windows). batch_size: windows per jitted evaluation call.
    fit_traj: training-distribution trajectories for the probe and the baselines (rounded up to
      whole sim chunks of DataConfig.shard_traj); fit_starts: windows per fit trajectory.
    baselines: which of "hold" (persistence: x(t) = x(t_0)), "dmdc", "edmdc", "sindyc" to fit;
      edmd_dictionary: "poly" (degree-2 monomials) or "rbf" (64 Gaussians at k-means
      centres); hard_gate: also roll the residual model out with 1{c > 0.5}. ood: the OOD
      split's ranges (None: no OOD split).
    max_steps_per_interval: the ODE step budget of a rollout is at least this many steps per
      frame interval (the trained config's budget is sized for its training horizon).
    video: write one GIF per model kind of the first in-distribution window.
    sindy_select: pick SINDYc's degree and threshold on held-out training windows
      (`baselines.select_sindyc`) instead of fitting its defaults.
    """

    horizon_s: float = 2.0
    n_traj: int = 32
    starts_per_traj: int = 1
    batch_size: int = 16
    fit_traj: int = 32
    fit_starts: int = 4
    baselines: tuple[str, ...] = ("hold", "dmdc", "edmdc", "sindyc")
    edmd_dictionary: str = "poly"
    hard_gate: bool = True
    ood: OODConfig | None = OODConfig()
    max_steps_per_interval: int = 16
    video: bool = True
    sindy_select: bool = True

    def __post_init__(self):
        o = "EvalConfig"
        if not (isinstance(self.horizon_s, int | float) and 0 < self.horizon_s <= 600):
            _fail(o, "horizon_s", self.horizon_s, "a number of seconds in (0, 600]")
        _check_int(o, "n_traj", self.n_traj, 1, 1 << 20)
        _check_int(o, "starts_per_traj", self.starts_per_traj, 1, 1 << 16)
        _check_int(o, "batch_size", self.batch_size, 1, 1 << 20)
        _check_int(o, "fit_traj", self.fit_traj, 1, 1 << 20)
        _check_int(o, "fit_starts", self.fit_starts, 1, 1 << 16)
        _check_int(o, "max_steps_per_interval", self.max_steps_per_interval, 1, 1 << 16)
        if not isinstance(self.baselines, tuple) or any(b not in bl.KINDS for b in
                                                         self.baselines):
            _fail(o, "baselines", self.baselines, f"a tuple of names from {bl.KINDS}")
        if self.edmd_dictionary not in ("poly", "rbf"):
            _fail(o, "edmd_dictionary", self.edmd_dictionary, "'poly' or 'rbf'")
        if self.ood is not None and not isinstance(self.ood, OODConfig):
            _fail(o, "ood", self.ood, "an OODConfig or None")


def eval_horizon(config: Config, horizon_s: float) -> int:
    """Window intervals H covering `horizon_s` seconds at the run's stride and frame interval."""
    interval = config.data.stride * config.sim.frame_dt
    return max(1, math.ceil(horizon_s / interval - 1e-9))


def ood_sim_config(sim: SimConfig, ood: OODConfig) -> SimConfig:
    """The SimConfig with every object's ranges replaced by the OOD ones (None: unchanged)."""
    def change(obj: ObjectConfig) -> ObjectConfig:
        kw = {}
        if ood.size_range is not None and obj.kind != "mesh":
            kw["size_range"] = ood.size_range
        if ood.mass_range is not None:
            kw["mass_range"] = ood.mass_range
        if ood.friction_range is not None:
            kw["friction_range"] = ood.friction_range
        return dataclasses.replace(obj, **kw)

    return dataclasses.replace(sim, objects=tuple(change(o) for o in sim.objects))


def split_configs(config: Config, ecfg: EvalConfig) -> dict[str, Config]:
    """The Config of each held-out split: long enough trajectories for the evaluation horizon."""
    h = eval_horizon(config, ecfg.horizon_s)
    d = config.data
    # Window starts span the training windows' start range (frames (K-1)S .. T-1-HS of the
    # training length T): the scripted pushes accelerate hardest right after frame 0, so windows
    # that all start there would measure an easier or harder phase than training sampled.
    train_hi = max(d.n_frames - 1 - d.H * d.stride, (d.K - 1) * d.stride)
    n_frames = max(train_hi + h * d.stride + 1,
                   (d.K - 1 + h) * d.stride + 1 + (ecfg.starts_per_traj - 1) * d.stride)
    # held-out keys need not match any training chunking: simulate no more than n_traj
    data = dataclasses.replace(d, H=h, n_frames=max(n_frames, d.K * d.stride + 1),
                               batch_size=ecfg.batch_size,
                               shard_traj=min(d.shard_traj, ecfg.n_traj))
    out = {"in_distribution": config.replace(data=data)}
    if ecfg.ood is not None:
        out["ood"] = config.replace(data=data, sim=ood_sim_config(config.sim, ecfg.ood))
    return out


# ---------------------------------------------------------------------------- data


def simulate_record(config: Config, key: Array, n_traj: int,
                    progress: Callable[[int], Any] | None = None) -> dict[str, np.ndarray]:
    """Simulates and renders `n_traj` trajectories of `config.data.n_frames` frames (host numpy).

    Chunk c of DataConfig.shard_traj trajectories uses `fold_in(key, c)`, as the data stage's
    pools do, so the first chunks of a training key reproduce the trainer's first trajectories.

    Returns:
      the data stage's trajectory record (fields of `data.shards.RECORD_DTYPES`), [n, T, ...].
    """
    from contactjax.data.device import record_chunk_jit

    chunk = config.data.shard_traj
    recs = []
    for c in range(math.ceil(n_traj / chunk)):
        rec = record_chunk_jit(jax.random.fold_in(key, c), config, chunk)
        recs.append(jax.tree.map(np.asarray, rec))
        if progress is not None:
            progress(chunk)
    return {k: np.concatenate([r[k] for r in recs])[:n_traj] for k in recs[0]}


def pose_targets_from_record(rec: dict[str, np.ndarray], sim: SimConfig) -> np.ndarray:
    """The probe targets [n, T, 9] (`probes.TARGET_NAMES`) from a record's qpos.

    Object 0's free joint gives its position and orientation (its yaw as n yaw, n its kind's
    `probes.yaw_symmetry`); the pusher's slide and hinge joints its state (addresses from
    `sim.scene.build_scene`).
    """
    from contactjax.sim.scene import build_scene

    scene = build_scene(sim)
    q = np.asarray(rec["qpos"], np.float32)
    a = int(scene.object_qpos_adr[0])
    pusher = np.concatenate([q[..., np.asarray(scene.pusher_qpos_adr)],
                             q[..., [scene.finger_qpos_adr]]], axis=-1)
    return np.asarray(pr.pose_targets(jnp.asarray(q[..., a:a + 3]),
                                      jnp.asarray(q[..., a + 3:a + 7]), jnp.asarray(pusher),
                                      pr.yaw_symmetry(sim.objects[0].kind)))


@dataclass
class WindowSet:
    """Windows of one split as numpy arrays: a `data.windows.Batch` plus pose targets.

    Fields: batch (Batch of [M, ...] numpy float32), targets [M, H+1, 9], traj [M], t0 [M].
    """

    batch: Any
    targets: np.ndarray
    traj: np.ndarray
    t0: np.ndarray

    @property
    def n(self) -> int:
        return int(self.traj.shape[0])

    def chunk(self, lo: int, hi: int) -> tuple[Any, np.ndarray]:
        return jax.tree.map(lambda a: a[lo:hi] if np.ndim(a) else a, self.batch), \
            self.targets[lo:hi]


def make_windows(rec: dict[str, np.ndarray], config: Config, starts_per_traj: int,
                 targets: np.ndarray) -> WindowSet:
    """Evenly spaced windows (`starts_per_traj` per usable trajectory) of a record.

    Raises:
      ValueError: if no trajectory is usable (all flagged by the sim).
    """
    from contactjax.data.shards import pool_from_record
    from contactjax.data.windows import gather_windows, start_range

    data = config.data
    ok = np.asarray(rec["status"]) == 0
    if not ok.any():
        raise ValueError(f"all {ok.size} held-out trajectories were flagged by the simulator "
                         f"(status {sorted(set(np.asarray(rec['status']).tolist()))})")
    lo, hi = start_range(int(rec["mask_m"].shape[1]), data)
    starts = np.unique(np.linspace(lo, hi, starts_per_traj).round().astype(np.int32))
    traj = np.repeat(np.flatnonzero(ok).astype(np.int32), starts.size)
    t0 = np.tile(starts, int(ok.sum()))
    pool = pool_from_record(rec, config.render.channels, config.sim.frame_dt)
    batch = jax.tree.map(np.asarray, gather_windows(pool, traj, t0, data))
    lab = t0[:, None] + np.arange(data.H + 1) * data.stride
    return WindowSet(batch=batch, targets=targets[traj[:, None], lab], traj=traj, t0=t0)


# ---------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class LoadedRun:
    """A trained run: its config, model spec and parameters."""

    name: str
    path: Path
    config: Config
    spec: Any
    params: PyTree
    step: int
    checkpoint: str = "latest"  # which of the run's checkpoints: "latest" or "best"

    @property
    def kind(self) -> str:
        return self.config.model.kind

    @property
    def seed(self) -> int:
        return self.config.train.seed


def load_run(run_dir: str | Path, name: str | None = None,
             checkpoint: str = "latest") -> LoadedRun:
    """Loads a run directory through the public API (`contactjax.load`) plus its config.

    Args:
      run_dir: a run directory of `contactjax train`.
      name: the run's name in reports (default: the directory's name).
      checkpoint: "latest" (checkpoint.ckpt) or "best" (best.ckpt, the lowest held-out loss).

    Raises:
      FileNotFoundError: if the directory has no config.json or no such checkpoint.
      ValueError: a checkpoint that does not match its config (see `contactjax.load`), or an
        unknown `checkpoint`.
    """
    from contactjax.model.api import load
    from contactjax.nn import serialize
    from contactjax.train.checkpoint import checkpoint_path, read_config

    path = Path(run_dir)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path}: not a run directory (no config.json); expected the "
                                f"output of `contactjax train`")
    model = load(path, checkpoint)
    meta = serialize.load_metadata(checkpoint_path(path, checkpoint))
    return LoadedRun(name=name or path.name, path=path, config=read_config(path),
                     spec=model.spec, params=model.params, step=int(meta.get("step", -1)),
                     checkpoint=checkpoint)


def expand_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories: each path itself if it holds config.json, else its run_*/ children.

    Raises:
      FileNotFoundError: if a path holds neither a run nor a sweep of runs.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.json").exists():
            out.append(p)
            continue
        kids = sorted(c for c in p.glob("*") if (c / "config.json").exists()) if p.is_dir() else []
        if not kids:
            raise FileNotFoundError(f"{p}: no config.json here or in its sub-directories; "
                                    f"expected a run directory of `contactjax train`")
        out += kids
    return out


# ---------------------------------------------------------------------------- jitted pieces


def _eval_spec(spec: Any, h_frames: int, per_interval: int) -> Any:
    """The spec with an ODE step budget sized for `h_frames` frame intervals."""
    ode = spec.ode
    budget = max(ode.max_steps, per_interval * h_frames)
    return dataclasses.replace(spec, ode=dataclasses.replace(ode, max_steps=budget))


@functools.partial(jax.jit, static_argnames=("spec",))
def encode_times(params: PyTree, spec: Any, frames: Array) -> Array:
    """Encoder latents at every window time: frames [B, K+H, ...] -> x [B, H+1, 2d]."""
    from contactjax.model.model import encode

    k = spec.K
    n_t = frames.shape[1] - k + 1
    idx = np.arange(n_t)[:, None] + np.arange(k)[None]  # [H+1, K]
    stacked = frames[:, idx]  # [B, H+1, K, Hh, Wh, C]
    b = frames.shape[0]
    x = encode(params, spec, stacked.reshape((b * n_t,) + stacked.shape[2:]))
    return x.reshape(b, n_t, -1)


@functools.partial(jax.jit, static_argnames=("spec", "stride", "hard_gate"))
def model_rollout(params: PyTree, spec: Any, x0: Array, u: Array, dt: Array, stride: int,
                  hard_gate: bool) -> tuple[Array, Array]:
    """The latent ODE from x0 under per-frame controls u [B, H*S, 5]: ([B, H+1, 2d], status)."""
    from contactjax.model.model import rollout

    n = u.shape[1]
    ts = jnp.arange(n + 1, dtype=jnp.float32) * dt
    res = rollout(params, spec, x0, u, ts, hard_gate=hard_gate)
    return res.x[:, ::stride], res.status


def _weighted_confusion(prob: Array, label: Array, w: Array) -> dict[str, Array]:
    """Confusion counts [H+1] weighted by w [B, H+1] (0 excludes a window)."""
    p, g = prob > 0.5, label > 0.5
    f = lambda a: jnp.sum(w * a.astype(jnp.float32), axis=0)
    return {"tp": f(p & g), "fp": f(p & ~g), "fn": f(~p & g), "tn": f(~p & ~g)}


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry"))
def rollout_sums(params: PyTree, spec: Any, batch: Any, targets: Array, x_true: Array,
                 x_hat: Array, probe: pr.LinearProbe, valid: Array,
                 yaw_symmetry: int = 1) -> dict[str, Array]:
    """Per-horizon sums of every metric of a rolled-out latent x_hat [B, H+1, 2d].

    valid: [B] 1 for real windows, 0 for the padding of a short last batch.
    yaw_symmetry: the object's `probes.yaw_symmetry` (as the targets were made).

    Returns:
      {metric: [H+1] weighted sums, metric + "/w": [H+1] weights, "tp"/"fp"/"fn"/"tn": [H+1],
       "finite": [] windows whose rollout stayed finite, "windows": [] windows}.
    """
    from contactjax.model.model import contact_logits, decode

    finite = jnp.all(jnp.isfinite(x_hat), axis=(1, 2)).astype(jnp.float32) * valid  # [B]
    xs = jnp.where(finite[:, None, None] > 0, x_hat, 0.0)
    w = jnp.broadcast_to(finite[:, None], x_hat.shape[:2])
    out: dict[str, Array] = {}

    def add(name, v, weight=None):
        ww = w if weight is None else w * weight
        out[name] = jnp.sum(jnp.where(ww > 0, v, 0.0) * ww, axis=0)
        out[name + "/w"] = jnp.sum(ww, axis=0)

    err = mt.latent_rollout_error(x_true, xs)
    add("latent_err", err)
    # the proposal's question: does the gate help where it should, in contact or in free motion?
    # (split by the ground-truth contact label at each window time)
    add("latent_err_contact", err, batch["contact"])
    add("latent_err_free", err, 1.0 - batch["contact"])
    dec = decode(params, spec, xs)
    for s in ("m", "e"):
        r = mt.reconstruction_metrics(dec[f"mask_{s}"], dec[f"flow_{s}"], batch[f"mask_{s}"],
                                      batch[f"flow_{s}"])
        add(f"mask_ce_{s}", r.mask_ce)
        add(f"iou_{s}", r.mask_iou)
        add(f"flow_mse_{s}", r.flow_mse, r.flow_weight)
        add(f"epe_{s}", r.flow_epe, r.flow_weight)
    prob = jax.nn.sigmoid(contact_logits(params, spec, xs))
    out.update(_weighted_confusion(prob, batch["contact"], w))
    errs = pr.pose_errors(pr.apply_probe(probe, xs), targets, yaw_symmetry)
    for k, v in errs.items():
        add(k, v)
    out["finite"] = jnp.sum(finite)
    out["windows"] = jnp.sum(valid)
    return out


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry"))
def encoded_sums(params: PyTree, spec: Any, batch: Any, targets: Array, x_true: Array,
                 probe: pr.LinearProbe, valid: Array, yaw_symmetry: int = 1) -> dict[str, Array]:
    """Sums over all (valid) window times of the classifier and probe on encoder latents."""
    from contactjax.model.model import contact_logits

    w = jnp.broadcast_to(valid[:, None], x_true.shape[:2])
    prob = jax.nn.sigmoid(contact_logits(params, spec, x_true))
    c = _weighted_confusion(prob.reshape(-1, 1), batch["contact"].reshape(-1, 1),
                            w.reshape(-1, 1))
    out = {k: v[0] for k, v in c.items()}
    out["contact_pos"] = jnp.sum(w * batch["contact"])
    out["n_times"] = jnp.sum(w)
    errs = pr.pose_errors(pr.apply_probe(probe, x_true), targets, yaw_symmetry)
    for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
        out[k] = jnp.sum(w * errs[k])
    out["x_sum"] = jnp.sum(w[..., None] * x_true, axis=(0, 1))
    out["x_sq"] = jnp.sum(w[..., None] * jnp.square(x_true), axis=(0, 1))
    return out


def _add(acc: dict[str, np.ndarray] | None, new: dict[str, Array]) -> dict[str, np.ndarray]:
    new = {k: np.asarray(v, np.float64) for k, v in new.items()}
    if acc is None:
        return new
    return {k: acc[k] + new[k] for k in acc}


_SHORT = {"accuracy": "acc"}


def _finish_rollout(acc: dict[str, np.ndarray], latent_scale: float) -> dict[str, Any]:
    ph: dict[str, list[float]] = {}
    for k in acc:
        if k.endswith("/w"):
            name = k[:-2]
            # NaN where no window defines the value (e.g. every rollout diverged)
            ph[name] = np.where(acc[k] > 0, acc[name] / np.maximum(acc[k], 1e-12),
                                np.nan).tolist()
    for k in ("", "_contact", "_free"):
        ph[f"latent_err_rel{k}"] = (np.asarray(ph[f"latent_err{k}"])
                                    / max(latent_scale, 1e-12)).tolist()
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    counted = sum(acc[k] for k in ("tp", "fp", "fn", "tn")) > 0
    for k, v in mt.classification_scores(conf).items():
        # no finite window at a horizon: no score (not the empty confusion's conventions)
        ph[f"contact_{_SHORT.get(k, k)}"] = np.where(counted, np.asarray(v), np.nan).tolist()
    sc = {"diverged_fraction": float(1.0 - acc["finite"] / max(acc["windows"], 1.0)),
          "n_windows": float(acc["windows"])}
    return {"per_horizon": ph, "scalars": sc}


def _finish_encoded(acc: dict[str, np.ndarray]) -> tuple[dict[str, float], float]:
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    sc = {f"contact_{_SHORT.get(k, k)}_encoded": float(v)
          for k, v in mt.classification_scores(conf).items()}
    n = max(float(acc["n_times"]), 1.0)
    sc["contact_rate"] = float(acc["contact_pos"]) / n
    for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
        sc[f"{k}_encoded"] = float(acc[k]) / n
    mean = acc["x_sum"] / n
    scale = float(np.sum(acc["x_sq"] / n - mean**2))
    sc["latent_scale"] = scale
    return sc, scale


# ---------------------------------------------------------------------------- one run


class DataCache:
    """Simulated records shared by runs with the same sim/render/data settings."""

    def __init__(self, progress: Callable[[str], Any] | None = None):
        self._store: dict[Any, Any] = {}
        self.progress = progress

    def get(self, key: Any, make: Callable[[], Any]) -> Any:
        if key not in self._store:
            if self.progress is not None:
                self.progress(f"simulating {key[0]}")
            self._store[key] = make()
        return self._store[key]


def fit_windows(run: LoadedRun, ecfg: EvalConfig, cache: DataCache) -> WindowSet:
    """Training-distribution windows (the run's own first training trajectories)."""
    cfg = run.config
    chunk = cfg.data.shard_traj
    n = math.ceil(ecfg.fit_traj / chunk) * chunk
    key = jax.random.fold_in(jax.random.key(cfg.data.seed), 0)

    def make():
        rec = simulate_record(cfg, key, n)
        return make_windows(rec, cfg, ecfg.fit_starts, pose_targets_from_record(rec, cfg.sim))

    return cache.get(("fit", cfg.sim, cfg.render, cfg.data, n, ecfg.fit_starts), make)


def split_windows(run: LoadedRun, ecfg: EvalConfig, cache: DataCache) -> dict[str, WindowSet]:
    """The held-out windows of every split for this run's config."""
    out = {}
    for split, cfg in split_configs(run.config, ecfg).items():
        key = jax.random.fold_in(jax.random.key(cfg.data.seed), SPLIT_KEYS[split])

        def make(cfg=cfg, key=key):
            rec = simulate_record(cfg, key, ecfg.n_traj)
            return make_windows(rec, cfg, ecfg.starts_per_traj,
                                pose_targets_from_record(rec, cfg.sim))

        out[split] = cache.get((split, cfg.sim, cfg.render, cfg.data, ecfg.n_traj,
                                ecfg.starts_per_traj), make)
    return out


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    """a with its first row repeated n more times (scalars unchanged)."""
    return np.concatenate([a, np.repeat(a[:1], n, axis=0)]) if np.ndim(a) else a


def _batches(ws: WindowSet, size: int) -> Iterable[tuple[dict[str, Array], Array, Array]]:
    """(batch dict, targets, valid [size]) with the last batch padded to `size` (one compile)."""
    size = min(size, ws.n)
    for lo in range(0, ws.n, size):
        hi = min(ws.n, lo + size)
        b, t = ws.chunk(lo, hi)
        pad = size - (hi - lo)
        valid = np.ones(size, np.float32)
        if pad:
            valid[hi - lo:] = 0.0
            b = jax.tree.map(functools.partial(_pad, n=pad), b)
            t = _pad(t, pad)
        yield ({k: jnp.asarray(v) for k, v in b._asdict().items()}, jnp.asarray(t),
               jnp.asarray(valid))


def encode_windows(run: LoadedRun, ws: WindowSet, batch_size: int) -> np.ndarray:
    """Encoder latents [M, H+1, 2d] at every window time of a window set."""
    x = np.concatenate([np.asarray(encode_times(run.params, run.spec, b["frames"]))
                        for b, _, _ in _batches(ws, batch_size)])
    return x[:ws.n]


def fit_in_latent_space(run: LoadedRun, ws: WindowSet, ecfg: EvalConfig
                        ) -> tuple[pr.LinearProbe, dict[str, bl.LatentBaseline],
                                   dict[str, dict[str, float]]]:
    """The pose probe and the baselines, fitted on this run's latents of training windows.

    Returns (probe, {kind: baseline}, {kind: scalars describing the fit, e.g. SINDYc's picked
    degree and threshold}).
    """
    x = encode_windows(run, ws, ecfg.batch_size)
    probe = pr.fit_linear_probe(x.reshape(-1, x.shape[-1]),
                                ws.targets.reshape(-1, ws.targets.shape[-1]))
    cfg = run.config
    options = {"edmdc": {"dictionary": ecfg.edmd_dictionary}}
    fitted, notes = {}, {}
    for k in ecfg.baselines:
        if k == "sindyc" and ecfg.sindy_select:
            fitted[k], info = bl.select_sindyc(x, ws.batch.u, stride=cfg.data.stride,
                                               dt=cfg.sim.frame_dt)
            notes[k] = {"sindy_degree": float(info["degree"]),
                        "sindy_threshold": float(info["threshold"])}
        else:
            fitted[k] = bl.fit_baseline(k, x, ws.batch.u, stride=cfg.data.stride,
                                        dt=cfg.sim.frame_dt, **options.get(k, {}))
    return probe, fitted, notes


def evaluate_run(run: LoadedRun, ecfg: EvalConfig, fit_ws: WindowSet,
                 split_ws: dict[str, WindowSet],
                 tick: Callable[[int], Any] | None = None) -> dict[str, Any]:
    """Every metric of one run on every split (the `report` schema) plus a video payload.

    Args:
      run: the trained run.
      ecfg: what to measure.
      fit_ws: training-distribution windows (`fit_windows`) for the probe and the baselines.
      split_ws: {split: held-out windows} (`split_windows`), of eval_horizon(...) intervals.
      tick: called with 1 after every evaluated batch (a progress bar's update).

    Returns:
      {"run", "kind", "seed", "step", "horizons_s", "splits", "_video"} where "_video" holds
      numpy arrays of the first in-distribution window (removed before writing JSON).
    """
    cfg = run.config
    probe, fitted, notes = fit_in_latent_space(run, fit_ws, ecfg)
    h = eval_horizon(cfg, ecfg.horizon_s)
    s = cfg.data.stride
    n_sym = pr.yaw_symmetry(cfg.sim.objects[0].kind)
    # only the rollout needs the longer step budget; everything else keeps the run's spec (and
    # so shares its compiled programs)
    ode_spec = _eval_spec(run.spec, h * s, ecfg.max_steps_per_interval)
    spec = run.spec
    variants = [(run.kind, False)]
    if run.kind == "residual" and ecfg.hard_gate:
        variants.append((f"{run.kind} (hard gate)", True))
    result: dict[str, Any] = {"run": run.name, "kind": run.kind, "seed": run.seed,
                              "step": run.step, "checkpoint": run.checkpoint,
                              "path": str(run.path),
                              "horizons_s": (np.arange(h + 1) * s * cfg.sim.frame_dt).tolist(),
                              "splits": {}}
    for split, ws in split_ws.items():
        accs: dict[str, Any] = {}
        enc_acc = None
        status_bad = 0
        for bi, (b, t, valid) in enumerate(_batches(ws, ecfg.batch_size)):
            x_true = encode_times(run.params, spec, b["frames"])
            enc_acc = _add(enc_acc, encoded_sums(run.params, spec, b, t, x_true, probe, valid,
                                                 n_sym))
            for name, hard in variants:
                x_hat, status = model_rollout(run.params, ode_spec, x_true[:, 0], b["u"],
                                              b["dt"], s, hard)
                status_bad += int(np.asarray(status) != 0)
                accs[name] = _add(accs.get(name), rollout_sums(run.params, spec, b, t, x_true,
                                                               x_hat, probe, valid, n_sym))
                if bi == 0 and split == "in_distribution" and not hard and ecfg.video:
                    result["_video"] = _video_payload(run, spec, b, x_hat)
            for kind, model in fitted.items():
                x_hat = bl.jit_rollout_baseline(model, x_true[:, 0], b["u"])
                name = f"{BASELINE_LABELS[kind]} @ {run.kind}"
                accs[name] = _add(accs.get(name), rollout_sums(run.params, spec, b, t, x_true,
                                                               x_hat, probe, valid, n_sym))
            if tick is not None:
                tick(1)
        enc, scale = _finish_encoded(enc_acc)
        out = {}
        for name, acc in accs.items():
            rec = _finish_rollout(acc, scale)
            if name == run.kind or name.startswith(f"{run.kind} (hard"):
                rec["scalars"].update(enc)
                rec["scalars"]["ode_failed_batches"] = float(status_bad)
            for kind, note in notes.items():
                if name == f"{BASELINE_LABELS[kind]} @ {run.kind}":
                    rec["scalars"].update(note)
            out[name] = rec
        result["splits"][split] = out
    return result


def _video_payload(run: LoadedRun, spec: Any, b: dict[str, Array], x_hat: Array
                   ) -> dict[str, np.ndarray]:
    from contactjax.model.model import decode

    k = spec.K
    frames = np.asarray(b["frames"][0, k - 1:])  # [H+1, Hh, Wh, C] the image at each time
    chans = run.config.render.channels
    if "rgb" in chans:
        i = 0
        for c in chans[:chans.index("rgb")]:
            i += 3 if c == "rgb" else 1
        rgb = frames[..., i:i + 3]
    else:
        d = frames[..., 0]
        rgb = np.repeat(((d - d.min()) / max(np.ptp(d), 1e-6))[..., None], 3, axis=-1)
    xs = jnp.where(jnp.isfinite(x_hat[0]), x_hat[0], 0.0)
    dec = decode(run.params, spec, xs)
    gt = {k2: np.asarray(b[k2][0]) for k2 in ("mask_m", "mask_e", "flow_m", "flow_e")}
    pred = {"mask_m": np.asarray(jax.nn.sigmoid(dec["mask_m"])),
            "mask_e": np.asarray(jax.nn.sigmoid(dec["mask_e"])),
            "flow_m": np.asarray(dec["flow_m"]), "flow_e": np.asarray(dec["flow_e"])}
    return {"rgb": rgb, "gt": gt, "pred": pred}


# ---------------------------------------------------------------------------- many runs


_RESULT_VERSION = 1


def _result_paths(out: Path, run: LoadedRun) -> tuple[Path, Path]:
    stem = run.name.replace("/", "__")
    return out / "per_run" / f"{stem}.json", out / "per_run" / f"{stem}.video.npz"


def _result_key(run: LoadedRun, ecfg: EvalConfig) -> dict[str, Any]:
    """What a stored per-run result must match to be reused."""
    return json.loads(json.dumps({"version": _RESULT_VERSION, "path": str(run.path.resolve()),
                                  "checkpoint": run.checkpoint, "step": run.step,
                                  "eval": dataclasses.asdict(ecfg)},
                                 default=str))


def _save_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig, res: dict[str, Any]) -> None:
    """Writes one run's result (atomically) so an interrupted evaluation loses nothing."""
    from contactjax._files import atomic_write_bytes

    js, npz = _result_paths(out, run)
    js.parent.mkdir(parents=True, exist_ok=True)
    video = res.get("_video")
    if video is not None:
        buf = io.BytesIO()
        np.savez(buf, rgb=video["rgb"], **{f"{g}.{k}": v for g in ("gt", "pred")
                                           for k, v in video[g].items()})
        atomic_write_bytes(npz, buf.getvalue())
    body = {k: v for k, v in res.items() if k != "_video"}
    atomic_write_bytes(js, json.dumps({"key": _result_key(run, ecfg), "result": body}).encode())


def _load_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig) -> dict[str, Any] | None:
    """A stored result of this run at this step under this EvalConfig, or None."""
    js, npz = _result_paths(out, run)
    try:
        stored = json.loads(js.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if stored.get("key") != _result_key(run, ecfg):
        return None
    res = stored["result"]
    if ecfg.video and npz.exists():
        with np.load(npz) as z:
            video: dict[str, Any] = {"rgb": z["rgb"], "gt": {}, "pred": {}}
            for name in z.files:
                if "." in name:
                    group, key = name.split(".", 1)
                    video[group][key] = z[name]
        res["_video"] = video
    return res


def evaluate_runs(run_dirs: Sequence[str | Path], ecfg: EvalConfig, out_dir: str | Path, *,
                  progress: bool = True, meta: dict[str, Any] | None = None,
                  resume: bool = True, checkpoint: str = "latest") -> dict[str, Any]:
    """Evaluates runs and writes report.md, results.json, plots/ and videos/ into out_dir.

    Each run's result is stored in out_dir/per_run/ as soon as it is computed; with `resume`,
    a run whose stored result matches its directory, step and `ecfg` is not evaluated again, so
    an interrupted evaluation continues where it stopped.

    Args:
      run_dirs: run directories, or sweep directories whose run_*/ children are runs.
      ecfg: what to measure.
      out_dir: the report directory.
      progress: show a tqdm progress bar (one tick per evaluated batch).
      meta: extra facts for the report header.
      resume: reuse stored per-run results (False: evaluate every run again).
      checkpoint: evaluate each run's "latest" or "best" (lowest held-out loss) checkpoint.

    Returns:
      the `report.write_report` paths plus "runs": the per-run results.

    Raises:
      FileNotFoundError: a path that is not a run; ValueError: runs of incompatible horizons.
    """
    from tqdm.auto import tqdm

    from contactjax.eval import report as rp

    dirs = expand_run_dirs(run_dirs)
    names = _unique_names(dirs)
    runs = [load_run(d, n, checkpoint) for d, n in zip(dirs, names, strict=True)]
    n_split = 1 + (ecfg.ood is not None)
    total = len(runs) * n_split * math.ceil(ecfg.n_traj * ecfg.starts_per_traj /
                                            ecfg.batch_size)
    bar = tqdm(total=total, desc="evaluate", unit="batch", disable=not progress)
    cache = DataCache(progress=lambda msg: bar.set_postfix_str(msg, refresh=True))
    out = Path(out_dir)
    results = []
    for r in runs:
        bar.set_postfix_str(f"{r.name} ({r.kind})", refresh=True)
        res = _load_run_result(out, r, ecfg) if resume else None
        if res is None:
            res = evaluate_run(r, ecfg, fit_windows(r, ecfg, cache),
                               split_windows(r, ecfg, cache), tick=bar.update)
            _save_run_result(out, r, ecfg, res)
        else:
            bar.update(total // len(runs))
        results.append(res)
    bar.close()
    videos = []
    seen = set()
    for res in results:
        vid = res.pop("_video", None)
        if vid is None or res["kind"] in seen:
            continue
        seen.add(res["kind"])
        frames = rp.rollout_frames(vid["rgb"], vid["gt"], vid["pred"], scale=3,
                                   times_s=res["horizons_s"])
        videos.append(rp.write_video(out / "videos" / f"rollout_{res['kind']}.gif", frames))
    for res in results:
        res.pop("_video", None)
    info = {"runs": ", ".join(f"{r.name} ({r.kind}, seed {r.seed}, {r.checkpoint} "
                              f"checkpoint: step {r.step})" for r in runs),
            "horizon": f"{results[0]['horizons_s'][-1]:.3g} s in "
                       f"{len(results[0]['horizons_s']) - 1} window intervals",
            "held-out windows per split": ecfg.n_traj * ecfg.starts_per_traj,
            "baselines": (", ".join(BASELINE_LABELS[b] for b in ecfg.baselines) or "none") +
                         (f" (eDMDc dictionary: {ecfg.edmd_dictionary})"
                          if "edmdc" in ecfg.baselines else ""),
            "OOD split": _describe_ood(ecfg.ood),
            "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})"}
    info.update(meta or {})
    paths = rp.write_report(out, results, meta=info, videos=videos)
    paths["runs"] = results
    return paths


def _describe_ood(ood: OODConfig | None) -> str:
    if ood is None:
        return "none"
    return (f"object size {ood.size_range} m, mass {ood.mass_range} kg, friction "
            f"{ood.friction_range} (None = training range)")


def _unique_names(dirs: Sequence[Path]) -> list[str]:
    names = [d.name for d in dirs]
    if len(set(names)) == len(names):
        return names
    return [f"{d.parent.name}/{d.name}" for d in dirs]


__all__ = ["BASELINE_LABELS", "DataCache", "EvalConfig", "LoadedRun", "OODConfig", "WindowSet",
           "encode_times", "encode_windows", "eval_horizon", "evaluate_run", "evaluate_runs",
           "expand_run_dirs", "fit_in_latent_space", "load_run", "make_windows",
           "model_rollout", "ood_sim_config", "pose_targets_from_record", "rollout_sums",
           "simulate_record", "split_configs"]
