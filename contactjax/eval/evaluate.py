"""Evaluating trained models on held-out windows: `contactjax evaluate` and the main job's
brief evaluation share this one path.

For every run (a run directory of `contactjax train`, or parameters in memory):

1. **Fit data** (only when `EvalConfig.needs_fit`): the first `EvalConfig.fit_traj`
   trajectories of the run's own training pool (same keys as the trainer's on-device pool:
   chunk c of `fold_in(key(DataConfig.seed), 0)`), cut into training-length windows and
   encoded. On these latents the linear pose probe (`probes`) and the classical baselines
   (`baselines`: hold, DMDc, eDMDc, SINDYc) are fitted, in this run's latent space.
2. **Held-out splits**: `split_windows` simulates them from keys the trainer never uses
   (`fold_in(key, 2)` in distribution, `fold_in(key, 3)` out of distribution), long enough for
   windows of `horizon_s` seconds; the OOD split changes the objects' size, mass and friction
   ranges (`OODConfig`) and nothing else. The main job instead passes the training run's own
   held-out pool (`pool_windows`).
3. For each window: encode x(t_i) at every window time (the targets of eq. 19), roll out from
   x(t_0) alone under the recorded controls (the model's latent ODE with the soft gate, and
   with the hard gate 1{ĉ > 0.5}; and every baseline), decode, classify, probe, and accumulate
   per-horizon sums (`metrics`). A rollout that becomes non-finite (the ODE solver failed, or a
   baseline diverged) is excluded from the means of its variant and counted in
   `diverged_fraction`.

Windows are gathered from a compact on-device `Pool` one batch at a time, so the evaluation's
memory does not grow with the number of windows. The result of one run is a
`results.RunEvaluation`; `evaluate_runs` writes the report (`report.write_report`).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from contactjax._files import atomic_write_bytes
from contactjax._types import Array, PyTree
from contactjax.config import Config, DataConfig, EvalConfig, ObjectConfig, OODConfig, SimConfig
from contactjax.data.device import record_chunk_jit
from contactjax.data.shards import pool_from_record
from contactjax.data.windows import Batch, Pool, gather_windows, spread_windows, start_range
from contactjax.eval import baselines as bl
from contactjax.eval import metrics as mt
from contactjax.eval import probes as pr
from contactjax.eval import report as rp
from contactjax.eval.results import BASELINE_LABELS, Row, RunEvaluation, Variant
from contactjax.model import api
from contactjax.model import model as md
from contactjax.model.model import ModelSpec
from contactjax.nn import serialize
from contactjax.sim.scene import build_scene
from contactjax.train.checkpoint import checkpoint_path, read_config

SPLIT_KEYS = {"in_distribution": 2, "ood": 3}  # fold_in indices; the trainer uses 0 and 1
HELD_OUT = "held_out"  # the main job's split: the training run's own held-out pool


# ---------------------------------------------------------------------------- splits


def eval_horizon(config: Config, horizon_s: float) -> int:
    """Window intervals H covering `horizon_s` seconds at the run's stride and frame interval."""
    interval = config.data.stride * config.sim.frame_dt
    return max(1, math.ceil(horizon_s / interval - 1e-9))


def ood_sim_config(sim: SimConfig, ood: OODConfig) -> SimConfig:
    """The SimConfig with every object's ranges replaced by the OOD ones (None: unchanged)."""
    def change(obj: ObjectConfig) -> ObjectConfig:
        kw = {}
        if ood.size_range is not None and not obj.fixed_size:
            kw["size_range"] = ood.size_range
        if ood.mass_range is not None:
            kw["mass_range"] = ood.mass_range
        if ood.friction_range is not None:
            kw["friction_range"] = ood.friction_range
        return dataclasses.replace(obj, **kw)

    return dataclasses.replace(sim, objects=tuple(change(o) for o in sim.objects))


def split_configs(config: Config, ecfg: EvalConfig) -> dict[str, Config]:
    """The Config of each simulated split: long enough trajectories for the horizon."""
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


# ---------------------------------------------------------------------------- windows


def simulate_record(config: Config, key: Array, n_traj: int) -> dict[str, np.ndarray]:
    """Simulates and renders `n_traj` trajectories of `config.data.n_frames` frames (host numpy).

    Chunk c of DataConfig.shard_traj trajectories uses `fold_in(key, c)`, as the data stage's
    pools do, so the first chunks of a training key reproduce the trainer's first trajectories.

    Returns:
      the data stage's trajectory record (fields of `data.shards.RECORD_DTYPES`), [n, T, ...].
    """
    chunk = config.data.shard_traj
    recs = [jax.tree.map(np.asarray, record_chunk_jit(jax.random.fold_in(key, c), config, chunk))
            for c in range(math.ceil(n_traj / chunk))]
    return {k: np.concatenate([r[k] for r in recs])[:n_traj] for k in recs[0]}


def pose_targets_from_record(rec: dict[str, np.ndarray], sim: SimConfig) -> np.ndarray:
    """The probe targets [n, T, 9] (`probes.TARGET_NAMES`) from a record's qpos.

    Object 0's free joint gives its position and orientation (its yaw as n yaw, n its kind's
    `probes.yaw_symmetry`); the pusher's slide and hinge joints its state (addresses from
    `sim.scene.build_scene`).
    """
    scene = build_scene(sim)
    q = np.asarray(rec["qpos"], np.float32)
    a = int(scene.object_qpos_adr[0])
    pusher = np.concatenate([q[..., np.asarray(scene.pusher_qpos_adr)],
                             q[..., [scene.finger_qpos_adr]]], axis=-1)
    return np.asarray(pr.pose_targets(jnp.asarray(q[..., a:a + 3]),
                                      jnp.asarray(q[..., a + 3:a + 7]), jnp.asarray(pusher),
                                      pr.yaw_symmetry(sim.objects[0].kind)))


@functools.partial(jax.jit, static_argnames=("data",))
def _gather(pool: Pool, traj: Array, t0: Array, data: DataConfig) -> Batch:
    return gather_windows(pool, traj, t0, data)


@dataclass(frozen=True, eq=False)
class WindowSet:
    """M windows of a pool, gathered one batch at a time.

    Fields:
      pool: the trajectories (on the device).
      traj, t0: [M] int32 host arrays, each window's trajectory and start frame.
      data: the window geometry (K, H, stride).
      targets: [M, H+1, 9] float32 probe targets (`probes.TARGET_NAMES`), or None (no probe).
    """

    pool: Pool
    traj: np.ndarray
    t0: np.ndarray
    data: DataConfig
    targets: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.traj.shape[0])

    def batches(self, size: int) -> Iterator[tuple[Batch, Array | None, Array]]:
        """(batch, targets [size, H+1, 9] or None, valid [size]) with the last batch padded by
        repeating the first window (valid 0), so every batch has one shape (one compile)."""
        size = min(size, self.n)
        for lo in range(0, self.n, size):
            idx = np.arange(lo, lo + size)
            valid = (idx < self.n).astype(np.float32)
            idx = np.where(idx < self.n, idx, 0)
            batch = _gather(self.pool, jnp.asarray(self.traj[idx]), jnp.asarray(self.t0[idx]),
                            self.data)
            t = None if self.targets is None else jnp.asarray(self.targets[idx])
            yield batch, t, jnp.asarray(valid)

    def controls(self) -> np.ndarray:
        """[M, H*S, control_dim] float32, every window's controls (host)."""
        u_idx = self.t0[:, None] + np.arange(self.data.H * self.data.stride)
        return np.asarray(self.pool.ctrl)[self.traj[:, None], u_idx].astype(np.float32)


def make_windows(rec: dict[str, np.ndarray], config: Config, starts_per_traj: int,
                 targets: np.ndarray | None) -> WindowSet:
    """Evenly spaced windows (`starts_per_traj` per usable trajectory) of a record.

    Raises:
      ValueError: if no trajectory is usable (all flagged by the sim).
    """
    data = config.data
    ok = np.asarray(rec["status"]) == 0
    if not ok.any():
        raise ValueError(f"all {ok.size} held-out trajectories were flagged by the simulator "
                         f"(status {sorted(set(np.asarray(rec['status']).tolist()))})")
    lo, hi = start_range(int(rec["mask_m"].shape[1]), data)
    starts = np.unique(np.linspace(lo, hi, starts_per_traj).round().astype(np.int32))
    traj = np.repeat(np.flatnonzero(ok).astype(np.int32), starts.size)
    t0 = np.tile(starts, int(ok.sum()))
    pool = jax.device_put(pool_from_record(rec, config.render.channels, config.sim.frame_dt))
    lab = t0[:, None] + np.arange(data.H + 1) * data.stride
    return WindowSet(pool=pool, traj=traj, t0=t0, data=data,
                     targets=None if targets is None else targets[traj[:, None], lab])


def pool_windows(pool: Pool, data: DataConfig, n: int) -> WindowSet:
    """`n` evenly spread windows of an on-device pool (`data.windows.spread_windows`): the main
    job's held-out set, the same windows the trainer's held-out loss uses. No probe targets."""
    traj, t0 = spread_windows(np.asarray(pool.ok), pool.n_frames, data, n)
    return WindowSet(pool=pool, traj=traj, t0=t0, data=data)


# ---------------------------------------------------------------------------- runs


@dataclass(frozen=True, eq=False)
class LoadedRun:
    """A trained model, its config and where it came from."""

    name: str
    path: Path
    config: Config
    spec: ModelSpec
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
    path = Path(run_dir)
    if not (path / api.CONFIG_FILE).exists():
        raise FileNotFoundError(f"{path}: not a run directory (no config.json); expected the "
                                f"output of `contactjax train`")
    model = api.load(path, checkpoint)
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
        if (p / api.CONFIG_FILE).exists():
            out.append(p)
            continue
        kids = (sorted(c for c in p.glob("*") if (c / api.CONFIG_FILE).exists())
                if p.is_dir() else [])
        if not kids:
            raise FileNotFoundError(f"{p}: no config.json here or in its sub-directories; "
                                    f"expected a run directory of `contactjax train`")
        out += kids
    return out


# ---------------------------------------------------------------------------- jitted pieces


def _eval_spec(spec: ModelSpec, h_frames: int, per_interval: int) -> ModelSpec:
    """The spec with an ODE step budget sized for `h_frames` frame intervals."""
    ode = spec.ode
    budget = max(ode.max_steps, per_interval * h_frames)
    return dataclasses.replace(spec, ode=dataclasses.replace(ode, max_steps=budget))


encode_times = jax.jit(md.encode_times, static_argnames=("spec",))


@functools.partial(jax.jit, static_argnames=("spec", "stride", "hard_gate"))
def model_rollout(params: PyTree, spec: ModelSpec, x0: Array, u: Array, dt: Array, stride: int,
                  hard_gate: bool) -> tuple[Array, Array]:
    """The latent ODE from x0 under per-frame controls u [B, H*S, 5]: ([B, H+1, 2d], status)."""
    ts = jnp.arange(u.shape[1] + 1, dtype=jnp.float32) * dt
    res = md.rollout(params, spec, x0, u, ts, hard_gate=hard_gate)
    return res.x[:, ::stride], res.status


def _weighted_confusion(prob: Array, label: Array, w: Array) -> dict[str, Array]:
    """Confusion counts [H+1] weighted by w [B, H+1] (0 excludes a window)."""
    p, g = prob > 0.5, label > 0.5
    f = lambda a: jnp.sum(w * a.astype(jnp.float32), axis=0)
    return {"tp": f(p & g), "fp": f(p & ~g), "fn": f(~p & g), "tn": f(~p & ~g)}


REST_FLOW_PX = 0.05  # an untouched object moving less than this (px per frame) rests


def rest_mask(batch: Batch, flow_px: float) -> Array:
    """[B, H+1] float: 1 at window times where the contact label is 0 and the object's largest
    analytic flow is below flow_px per frame (the batch's flow is per window interval)."""
    S = batch.u.shape[1] // (batch.contact.shape[1] - 1)
    speed = jnp.sqrt(jnp.sum(jnp.square(batch.flow_e), axis=-1))
    still = jnp.max(speed, axis=(-2, -1)) < flow_px * S
    return (still & (batch.contact < 0.5)).astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry", "rest_flow_px"))
def rollout_sums(params: PyTree, spec: ModelSpec, batch: Batch, targets: Array | None,
                 x_true: Array, x_hat: Array, probe: pr.LinearProbe | None, valid: Array,
                 yaw_symmetry: int = 1, rest_flow_px: float = REST_FLOW_PX) -> dict[str, Array]:
    """Per-horizon sums of every metric of a rolled-out latent x_hat [B, H+1, 2d].

    targets, probe: the probe's targets [B, H+1, 9] and the probe, or both None (no pose
    errors). valid: [B] 1 for real windows, 0 for the padding of a short last batch.
    yaw_symmetry: the object's `probes.yaw_symmetry` (as the targets were made).
    rest_flow_px: the resting object's flow bound (`rest_mask`) of "latent_err_rest_e".

    Returns:
      {metric: [H+1] weighted sums, metric + "/w": [H+1] weights, "tp"/"fp"/"fn"/"tn": [H+1],
       "finite": [] windows whose rollout stayed finite, "windows": [] windows}.
    """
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
    add("latent_err_contact", err, batch.contact)
    add("latent_err_free", err, 1.0 - batch.contact)
    # what the object half does where nothing moves the object (the drift of f_e, eq. 11)
    d = spec.latent_dim
    add("latent_err_rest_e", mt.latent_rollout_error(x_true[..., d:], xs[..., d:]),
        rest_mask(batch, rest_flow_px))
    dec = md.decode(params, spec, xs)
    for s in ("m", "e"):
        r = mt.reconstruction_metrics(dec[f"mask_{s}"], dec[f"flow_{s}"],
                                      getattr(batch, f"mask_{s}"), getattr(batch, f"flow_{s}"))
        add(f"mask_ce_{s}", r.mask_ce)
        add(f"iou_{s}", r.mask_iou)
        add(f"flow_mse_{s}", r.flow_mse, r.flow_weight)
        add(f"epe_{s}", r.flow_epe, r.flow_weight)
    prob = jax.nn.sigmoid(md.contact_logits(params, spec, xs))
    out.update(_weighted_confusion(prob, batch.contact, w))
    # the gate's calibration: its mean value at free-motion and at contact times
    add("gate_free", prob, 1.0 - batch.contact)
    add("gate_contact", prob, batch.contact)
    if probe is not None:
        for k, v in pr.pose_errors(pr.apply_probe(probe, xs), targets, yaw_symmetry).items():
            add(k, v)
    out["finite"] = jnp.sum(finite)
    out["windows"] = jnp.sum(valid)
    return out


@functools.partial(jax.jit, static_argnames=("spec", "yaw_symmetry"))
def encoded_sums(params: PyTree, spec: ModelSpec, batch: Batch, targets: Array | None,
                 x_true: Array, probe: pr.LinearProbe | None, valid: Array,
                 yaw_symmetry: int = 1) -> dict[str, Array]:
    """Sums over all (valid) window times of the classifier and probe on encoder latents, and
    the latents' weighted mean "x_mean" [2d] and summed squared distance from it "x_m2" [] for
    the pooled spread (`metrics.pooled_spread`)."""
    w = jnp.broadcast_to(valid[:, None], x_true.shape[:2])
    prob = jax.nn.sigmoid(md.contact_logits(params, spec, x_true))
    c = _weighted_confusion(prob.reshape(-1, 1), batch.contact.reshape(-1, 1),
                            w.reshape(-1, 1))
    out = {k: v[0] for k, v in c.items()}
    out["contact_pos"] = jnp.sum(w * batch.contact)
    out["n_times"] = jnp.sum(w)
    if probe is not None:
        errs = pr.pose_errors(pr.apply_probe(probe, x_true), targets, yaw_symmetry)
        for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
            out[k] = jnp.sum(w * errs[k])
    mean, m2 = mt.weighted_moments(x_true, w)
    out["x_mean"], out["x_m2"] = mean, m2
    return out


# ---------------------------------------------------------------------------- accumulation


class _Sums:
    """Host float64 sums of per-batch metric dicts; the spread's moments are kept per batch."""

    def __init__(self) -> None:
        self.total: dict[str, np.ndarray] = {}
        self.moments: list[tuple[np.ndarray, float, float]] = []

    def add(self, new: dict[str, Array]) -> None:
        new = {k: np.asarray(v, np.float64) for k, v in jax.device_get(new).items()}
        if "x_mean" in new:
            self.moments.append((new.pop("x_mean"), float(new.pop("x_m2")),
                                 float(new["n_times"])))
        for k, v in new.items():
            self.total[k] = self.total[k] + v if k in self.total else v

    def spread(self) -> float:
        means, m2, counts = zip(*self.moments, strict=True)
        return mt.pooled_spread(np.stack(means), np.asarray(m2), np.asarray(counts))


_SHORT = {"accuracy": "acc"}


def _finish_rollout(acc: dict[str, np.ndarray], latent_scale: float
                    ) -> tuple[dict[str, list[float]], dict[str, float]]:
    """(per-horizon means, scalars) of a variant's sums."""
    ph: dict[str, list[float]] = {}
    for k in acc:
        if k.endswith("/w"):
            name = k[:-2]
            # NaN where no window defines the value (e.g. every rollout diverged)
            ph[name] = np.where(acc[k] > 0, acc[name] / np.maximum(acc[k], 1e-12),
                                np.nan).tolist()
    for k in ("", "_contact", "_free", "_rest_e"):
        ph[f"latent_err_rel{k}"] = (np.asarray(ph[f"latent_err{k}"])
                                    / max(latent_scale, 1e-12)).tolist()
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    counted = sum(acc[k] for k in ("tp", "fp", "fn", "tn")) > 0
    for k, v in mt.classification_scores(conf).items():
        # no finite window at a horizon: no score (not the empty confusion's conventions)
        ph[f"contact_{_SHORT.get(k, k)}"] = np.where(counted, np.asarray(v), np.nan).tolist()
    sc = {"diverged_fraction": float(1.0 - acc["finite"] / max(acc["windows"], 1.0)),
          "n_windows": float(acc["windows"])}
    return ph, sc


def _finish_encoded(acc: dict[str, np.ndarray], latent_scale: float) -> dict[str, float]:
    conf = mt.Confusion(*(jnp.asarray(acc[k]) for k in ("tp", "fp", "fn", "tn")))
    sc = {f"contact_{_SHORT.get(k, k)}_encoded": float(v)
          for k, v in mt.classification_scores(conf).items()}
    n = max(float(acc["n_times"]), 1.0)
    sc["contact_rate"] = float(acc["contact_pos"]) / n
    for k in ("object_pos_cm", "object_yaw_deg", "pusher_pos_cm"):
        if k in acc:
            sc[f"{k}_encoded"] = float(acc[k]) / n
    sc["latent_scale"] = latent_scale
    return sc


# ---------------------------------------------------------------------------- one run


class DataCache:
    """Simulated window sets shared by runs with the same sim/render/data settings."""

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
    """The simulated held-out windows of every split for this run's config."""
    out = {}
    for split, cfg in split_configs(run.config, ecfg).items():
        key = jax.random.fold_in(jax.random.key(cfg.data.seed), SPLIT_KEYS[split])

        def make(cfg=cfg, key=key):
            rec = simulate_record(cfg, key, ecfg.n_traj)
            targets = pose_targets_from_record(rec, cfg.sim) if ecfg.probe else None
            return make_windows(rec, cfg, ecfg.starts_per_traj, targets)

        out[split] = cache.get((split, cfg.sim, cfg.render, cfg.data, ecfg.n_traj,
                                ecfg.starts_per_traj, ecfg.probe), make)
    return out


def encode_windows(run: LoadedRun, ws: WindowSet, batch_size: int) -> np.ndarray:
    """Encoder latents [M, H+1, 2d] at every window time of a window set."""
    x = np.concatenate([np.asarray(encode_times(run.params, run.spec, b.frames))
                        for b, _, _ in ws.batches(batch_size)])
    return x[:ws.n]


@dataclass
class LatentFit:
    """What is fitted in one run's latent space: the probe (or None), the baselines, and
    scalars describing a fit (e.g. SINDYc's picked degree and threshold)."""

    probe: pr.LinearProbe | None
    baselines: dict[str, bl.LatentBaseline]
    notes: dict[str, dict[str, float]]


def fit_in_latent_space(run: LoadedRun, ws: WindowSet | None, ecfg: EvalConfig) -> LatentFit:
    """The pose probe and the baselines, fitted on this run's latents of training windows.

    Raises:
      ValueError: if `ecfg` needs a fit and `ws` is None.
    """
    if not ecfg.needs_fit:
        return LatentFit(None, {}, {})
    if ws is None:
        raise ValueError("fit windows: EvalConfig asks for a probe or baselines, which are "
                         "fitted on training windows; pass fit_ws")
    x = encode_windows(run, ws, ecfg.batch_size)
    probe = (pr.fit_linear_probe(x.reshape(-1, x.shape[-1]),
                                 ws.targets.reshape(-1, ws.targets.shape[-1]))
             if ecfg.probe else None)
    cfg = run.config
    u = ws.controls()
    fitted, notes = {}, {}
    for k in ecfg.baselines:
        if k == "sindyc" and ecfg.sindy_select:
            fitted[k], info = bl.select_sindyc(x, u, stride=cfg.data.stride, dt=cfg.sim.frame_dt)
            notes[k] = {"sindy_degree": float(info["degree"]),
                        "sindy_threshold": float(info["threshold"])}
        else:
            options = {"dictionary": ecfg.edmd_dictionary} if k == "edmdc" else {}
            fitted[k] = bl.fit_baseline(k, x, u, stride=cfg.data.stride, dt=cfg.sim.frame_dt,
                                        **options)
    return LatentFit(probe, fitted, notes)


def _variants(run: LoadedRun, ecfg: EvalConfig, fit: LatentFit) -> list[Variant]:
    out = [Variant(run.kind, "soft")]
    if run.kind == "residual" and ecfg.hard_gate:
        out.append(Variant(run.kind, "hard"))
    return out + [Variant(run.kind, None, k) for k in fit.baselines]


def _evaluate_split(run: LoadedRun, ecfg: EvalConfig, fit: LatentFit, split: str,
                    ws: WindowSet, tick: Callable[[int], Any] | None,
                    video: dict[str, Any] | None) -> list[Row]:
    """Every variant's row on one split; fills `video` (when not None and empty) with the
    payload of the split's first window."""
    spec, s = run.spec, ws.data.stride
    n_sym = pr.yaw_symmetry(run.config.sim.objects[0].kind)
    # only the rollout needs the longer step budget; everything else keeps the run's spec (and
    # so shares its compiled programs)
    ode_spec = _eval_spec(spec, ws.data.H * s, ecfg.max_steps_per_interval)
    variants = _variants(run, ecfg, fit)
    sums = {v: _Sums() for v in variants}
    enc, status_bad = _Sums(), 0
    for b, t, valid in ws.batches(ecfg.batch_size):
        x_true = encode_times(run.params, spec, b.frames)
        enc.add(encoded_sums(run.params, spec, b, t, x_true, fit.probe, valid, n_sym))
        for v in variants:
            if v.learned:
                x_hat, status = model_rollout(run.params, ode_spec, x_true[:, 0], b.u, b.dt, s,
                                              v.gate == "hard")
                status_bad += int(np.asarray(status) != 0)
                if video is not None and not video and v.gate == "soft":
                    video.update(_video_payload(run, b, x_hat))
            else:
                x_hat = bl.jit_rollout_baseline(fit.baselines[v.baseline], x_true[:, 0], b.u)
            sums[v].add(rollout_sums(run.params, spec, b, t, x_true, x_hat, fit.probe, valid,
                                     n_sym))
        if tick is not None:
            tick(1)
    scale = enc.spread()
    encoded = _finish_encoded(enc.total, scale)
    rows = []
    for v in variants:
        ph, sc = _finish_rollout(sums[v].total, scale)
        if v.learned:
            sc.update(encoded, ode_failed_batches=float(status_bad))
        sc.update(fit.notes.get(v.baseline, {}))
        rows.append(Row(split=split, variant=v, per_horizon=ph, scalars=sc))
    return rows


def evaluate_run(run: LoadedRun, ecfg: EvalConfig, split_ws: dict[str, WindowSet],
                 fit_ws: WindowSet | None = None,
                 tick: Callable[[int], Any] | None = None) -> RunEvaluation:
    """Every metric of one run on every split.

    Args:
      run: the trained model.
      ecfg: what to measure.
      split_ws: {split: held-out windows} (`split_windows`, or `pool_windows`); all of one
        window geometry.
      fit_ws: training-distribution windows (`fit_windows`) for the probe and the baselines;
        needed when `ecfg.needs_fit`.
      tick: called with 1 after every evaluated batch (a progress bar's update).

    Returns:
      the RunEvaluation (with the video payload of the first window of the first split when
      `ecfg.video`).

    Raises:
      ValueError: no split, splits of different window geometries, or missing fit windows.
    """
    if not split_ws:
        raise ValueError("split_ws: expected at least one split of held-out windows")
    geometry = {(ws.data.H, ws.data.stride) for ws in split_ws.values()}
    if len(geometry) != 1:
        raise ValueError(f"split_ws: the splits' windows differ in (H, stride): {geometry}")
    fit = fit_in_latent_space(run, fit_ws, ecfg)
    ws0 = next(iter(split_ws.values()))
    interval = ws0.data.stride * run.config.sim.frame_dt
    video: dict[str, Any] | None = {} if ecfg.video else None
    rows = [r for split, ws in split_ws.items()
            for r in _evaluate_split(run, ecfg, fit, split, ws, tick, video)]
    return RunEvaluation(run=run.name, kind=run.kind, seed=run.seed, step=run.step,
                         checkpoint=run.checkpoint, path=str(run.path),
                         horizons_s=(np.arange(ws0.data.H + 1) * interval).tolist(), rows=rows,
                         video=video or None)


def _video_payload(run: LoadedRun, b: Batch, x_hat: Array) -> dict[str, Any]:
    """The first window's image, ground truth and decoded rollout at each window time."""
    frames = np.asarray(b.frames[0, run.spec.K - 1:])  # [H+1, Hh, Wh, C] the image at each time
    chans = run.config.render.channels
    if "rgb" in chans:
        i = sum(3 if c == "rgb" else 1 for c in chans[:chans.index("rgb")])
        rgb = frames[..., i:i + 3]
    else:
        d = frames[..., 0]
        rgb = np.repeat(((d - d.min()) / max(np.ptp(d), 1e-6))[..., None], 3, axis=-1)
    xs = jnp.where(jnp.isfinite(x_hat[0]), x_hat[0], 0.0)
    dec = md.decode(run.params, run.spec, xs)
    gt = {k: np.asarray(getattr(b, k)[0]) for k in ("mask_m", "mask_e", "flow_m", "flow_e")}
    pred = {"mask_m": np.asarray(jax.nn.sigmoid(dec["mask_m"])),
            "mask_e": np.asarray(jax.nn.sigmoid(dec["mask_e"])),
            "flow_m": np.asarray(dec["flow_m"]), "flow_e": np.asarray(dec["flow_e"])}
    return {"rgb": rgb, "gt": gt, "pred": pred}


# ---------------------------------------------------------------------------- stored results


_RESULT_VERSION = 2


def _result_paths(out: Path, run: LoadedRun) -> tuple[Path, Path]:
    stem = run.name.replace("/", "__")
    return out / "per_run" / f"{stem}.json", out / "per_run" / f"{stem}.video.npz"


def _result_key(run: LoadedRun, ecfg: EvalConfig) -> dict[str, Any]:
    """What a stored per-run result must match to be reused."""
    return json.loads(json.dumps({"version": _RESULT_VERSION, "path": str(run.path.resolve()),
                                  "checkpoint": run.checkpoint, "step": run.step,
                                  "eval": dataclasses.asdict(ecfg)},
                                 default=str))


def _save_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig, res: RunEvaluation) -> None:
    """Writes one run's result (atomically) so an interrupted evaluation loses nothing."""
    js, npz = _result_paths(out, run)
    js.parent.mkdir(parents=True, exist_ok=True)
    if res.video is not None:
        buf = io.BytesIO()
        np.savez(buf, rgb=res.video["rgb"], **{f"{g}.{k}": v for g in ("gt", "pred")
                                               for k, v in res.video[g].items()})
        atomic_write_bytes(npz, buf.getvalue())
    body = {"key": _result_key(run, ecfg), "result": res.to_json()}  # NaN kept as NaN
    atomic_write_bytes(js, json.dumps(body).encode())


def _load_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig) -> RunEvaluation | None:
    """A stored result of this run at this step under this EvalConfig, or None."""
    js, npz = _result_paths(out, run)
    try:
        stored = json.loads(js.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if stored.get("key") != _result_key(run, ecfg):
        return None
    res = RunEvaluation.from_json(stored["result"])
    if ecfg.video and npz.exists():
        with np.load(npz) as z:
            video: dict[str, Any] = {"rgb": z["rgb"], "gt": {}, "pred": {}}
            for name in z.files:
                if "." in name:
                    group, key = name.split(".", 1)
                    video[group][key] = z[name]
        res.video = video
    return res


# ---------------------------------------------------------------------------- many runs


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
      the `report.write_report` paths plus "runs": the RunEvaluations.

    Raises:
      FileNotFoundError: a path that is not a run; ValueError: runs of incompatible horizons.
    """
    dirs = expand_run_dirs(run_dirs)
    names = _unique_names(dirs)
    runs = [load_run(d, n, checkpoint) for d, n in zip(dirs, names, strict=True)]
    n_split = 1 + (ecfg.ood is not None)
    per_run = n_split * math.ceil(ecfg.n_traj * ecfg.starts_per_traj / ecfg.batch_size)
    bar = tqdm(total=len(runs) * per_run, desc="evaluate", unit="batch", disable=not progress)
    cache = DataCache(progress=lambda msg: bar.set_postfix_str(msg, refresh=True))
    out = Path(out_dir)
    results = []
    for r in runs:
        bar.set_postfix_str(f"{r.name} ({r.kind})", refresh=True)
        res = _load_run_result(out, r, ecfg) if resume else None
        if res is None:
            fit = fit_windows(r, ecfg, cache) if ecfg.needs_fit else None
            res = evaluate_run(r, ecfg, split_windows(r, ecfg, cache), fit, tick=bar.update)
            _save_run_result(out, r, ecfg, res)
        else:
            bar.update(per_run)
        results.append(res)
    bar.close()
    info = {"runs": ", ".join(f"{r.name} ({r.kind}, seed {r.seed}, {r.checkpoint} "
                              f"checkpoint: step {r.step})" for r in runs),
            "horizon": f"{results[0].horizons_s[-1]:.3g} s in "
                       f"{len(results[0].horizons_s) - 1} window intervals",
            "held-out windows per split": ecfg.n_traj * ecfg.starts_per_traj,
            "baselines": (", ".join(BASELINE_LABELS[b] for b in ecfg.baselines) or "none") +
                         (f" (eDMDc dictionary: {ecfg.edmd_dictionary})"
                          if "edmdc" in ecfg.baselines else ""),
            "OOD split": _describe_ood(ecfg.ood),
            "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})"}
    info.update(meta or {})
    paths = rp.write_report(out, results, meta=info)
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


__all__ = ["HELD_OUT", "SPLIT_KEYS", "DataCache", "LatentFit", "LoadedRun", "WindowSet",
           "encode_times", "encode_windows", "eval_horizon", "evaluate_run", "evaluate_runs",
           "expand_run_dirs", "fit_in_latent_space", "fit_windows", "load_run", "make_windows",
           "model_rollout", "ood_sim_config", "pool_windows", "pose_targets_from_record",
           "rollout_sums", "simulate_record", "split_configs", "split_windows"]
