"""The main job: generate data on the device, train the residual model and the black-box
baseline on it, evaluate both briefly on held-out windows, write a short report.

    out/
      residual/  blackbox/    run directories (config.json, checkpoint.ckpt, metrics.jsonl)
      report.md  report.png   loss curves, rollout error and decoded-mask IoU vs horizon
      summary.json            every number of the report, and the wall times

The brief evaluation (the full one is contactjax.eval): on a fixed set of held-out windows
(trajectories simulated from a key independent of the training data), each model encodes the K
frames of t_0, rolls the latent ODE out under the recorded controls to t_1..t_H without seeing
another image, and is compared with
  - the latent rollout error ||x(t_i) - x̂(t_i)||^2 (eq. 19, summed over the 2d latent
    components), divided by the latents' mean squared spread (`eval.metrics.latent_scale`) so
    that the two models' differently scaled latent spaces compare ("relative rollout error");
  - the IoU of the decoded rollout's masks φ(x̂_m), φ(x̂_e) (thresholded at p = 0.5) with the
    ground-truth masks (`eval.metrics.mask_iou`).
Both are averaged over windows at each horizon i = 0..H (time i * stride * dt).

Interruption: a SIGINT/SIGTERM while training checkpoints the current model and stops the job;
running the same command again regenerates the same data (same key) and resumes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.config import Config
from contactjax.train import trainer
from contactjax.train.curves import wall_clock
from contactjax.train.engine import StopFlag, read_metrics

MODEL_KINDS = ("residual", "blackbox")
MAX_EVAL_BATCHES = 32
# Windows per step of the evaluation's lax.map: each window encodes and decodes all H+1 of its
# times, so 256 windows at the paper preset asked XLA for 74.7 GiB (twelfth session, H100).
EVAL_WINDOWS_PER_CALL = 32


# ---------------------------------------------------------------------------- evaluation


def _window_inputs(frames: jax.Array, K: int, n_times: int) -> jax.Array:
    """[B, K+H, ...] -> [B, H+1, K, ...]: the K encoder frames of each window time."""
    idx = jnp.arange(n_times)[:, None] + jnp.arange(K)[None, :]
    return frames[:, idx]


def horizon_sums(params: Any, spec: Any, batch: Any, stride: int) -> dict[str, jax.Array]:
    """Per-horizon sums over a batch of windows (pure; vmap/jit-able, spec/stride static).

    Returns:
      {"err": [H+1] sum of ||x - x̂||^2, "iou_m", "iou_e": [H+1] sums of decoded-rollout mask
      IoU, "lat_mean": [2d] mean and "lat_m2": [] summed squared distance from it of the
      batch's B*(H+1) encoder latents (`combine_spread` pools batches), "n": [] windows,
      "ode_failed": [] 1 if the solve failed}.
    """
    from contactjax.eval.metrics import latent_rollout_error, mask_iou
    from contactjax.model import model

    B, n_times = batch.mask_m.shape[:2]
    H = n_times - 1
    inputs = _window_inputs(batch.frames, spec.K, n_times)
    x = model.encode(params, spec, inputs.reshape((B * n_times,) + inputs.shape[2:]))
    x = x.reshape(B, n_times, spec.state_dim)
    ts = jnp.arange(H * stride + 1, dtype=jnp.float32) * jnp.asarray(batch.dt, jnp.float32)
    roll = model.rollout(params, spec, x[:, 0], batch.u, ts)
    x_hat = roll.x[:, ::stride]  # [B, H+1, 2d] at the window times, x_hat[:, 0] = x[:, 0]
    dec = model.decode(params, spec, x_hat)
    mean = jnp.mean(x, axis=(0, 1))
    return {"err": jnp.sum(latent_rollout_error(x, x_hat), axis=0),
            "iou_m": jnp.sum(mask_iou(dec["mask_m"] > 0.0, batch.mask_m), axis=0),
            "iou_e": jnp.sum(mask_iou(dec["mask_e"] > 0.0, batch.mask_e), axis=0),
            "lat_mean": mean, "lat_m2": jnp.sum(jnp.square(x - mean)),
            "n": jnp.asarray(B, jnp.float32),
            "ode_failed": (roll.status != 0).astype(jnp.float32)}


def combine_spread(means: np.ndarray, m2: np.ndarray, count: int) -> float:
    """`eval.metrics.latent_scale` of the union of equal-sized groups, from each group's
    mean `[G, D]` and summed squared distance from it `[G]` (Chan et al.'s pairwise update,
    in float64: no cancellation of E|x|^2 - |E x|^2)."""
    means, m2 = np.asarray(means, np.float64), np.asarray(m2, np.float64)
    grand = means.mean(axis=0)
    total = m2.sum() + count * np.sum(np.square(means - grand))
    return float(total / (count * len(m2)))


def evaluate_params(params: Any, config: Config, eval_pool: Any,
                    max_batches: int = MAX_EVAL_BATCHES,
                    windows_per_call: int = EVAL_WINDOWS_PER_CALL) -> dict[str, Any]:
    """The brief evaluation of one trained model on held-out windows.

    Args:
      params: the model parameters.
      config: its Config.
      eval_pool: held-out trajectories (a Pool).
      max_batches: at most this many batches of DataConfig.batch_size windows (evenly spread
        over every valid window of the pool).
      windows_per_call: windows evaluated at once (the largest divisor of batch_size not above
        it); bounds the device memory, not the result.

    Returns:
      {"horizon_s": [H+1], "rollout_error": [H+1] (mean ||x - x̂||^2), "relative_rollout_error":
      [H+1] (divided by the latent spread), "iou_m", "iou_e": [H+1], "n_windows",
      "ode_failed_batches" (groups of windows evaluated at once whose solve failed)}.

    Raises:
      ValueError: if windows_per_call < 1.
    """
    if windows_per_call < 1:
        raise ValueError(f"windows_per_call must be >= 1, got {windows_per_call}")
    from contactjax.data.windows import all_windows, gather_windows
    from contactjax.model.model import ModelSpec

    spec = ModelSpec.from_config(config)
    d = config.data
    traj, _ = all_windows(np.asarray(eval_pool.ok), int(eval_pool.mask_m.shape[1]), d)
    n_batches = max(1, min(max_batches, math.ceil(traj.size / d.batch_size)))
    tr, t0 = trainer.eval_indices(eval_pool, config, n_batches)
    per_call = max(c for c in range(1, min(windows_per_call, d.batch_size) + 1)
                   if d.batch_size % c == 0)
    tr, t0 = tr.reshape(-1, per_call), t0.reshape(-1, per_call)

    @jax.jit
    def sums(params, pool, tr, t0):
        def one(idx):
            return horizon_sums(params, spec, gather_windows(pool, idx[0], idx[1], d), d.stride)

        out = jax.lax.map(one, (tr, t0))
        lat = {k: out.pop(k) for k in ("lat_mean", "lat_m2")}  # per call: pooled on the host
        return jax.tree_util.tree_map(lambda a: jnp.sum(a, axis=0), out), lat

    s, lat = jax.device_get(sums(params, eval_pool, jnp.asarray(tr), jnp.asarray(t0)))
    n = float(s["n"])
    spread = combine_spread(lat["lat_mean"], lat["lat_m2"], tr.shape[1] * (d.H + 1))
    err = np.asarray(s["err"]) / n
    dt_window = d.stride * float(np.asarray(eval_pool.dt))
    return {"horizon_s": (np.arange(d.H + 1) * dt_window).tolist(),
            "rollout_error": err.tolist(),
            "relative_rollout_error": (err / max(spread, 1e-12)).tolist(),
            "latent_spread": spread,
            "iou_m": (np.asarray(s["iou_m"]) / n).tolist(),
            "iou_e": (np.asarray(s["iou_e"]) / n).tolist(),
            "n_windows": int(n), "ode_failed_batches": int(s["ode_failed"])}


# ---------------------------------------------------------------------------- report


def _curve(records: list[dict[str, Any]], key: str = "loss") -> tuple[list[int], list[float]]:
    pts = [(r["step"], r[key]) for r in records if isinstance(r.get(key), int | float)]
    return [p[0] for p in pts], [float(p[1]) for p in pts]


def plot_report(path: str | Path, runs: dict[str, dict[str, Any]]) -> Path:
    """report.png: training/eval loss vs step, relative rollout error and mask IoU vs horizon.

    Args:
      runs: {model kind: {"train": [records], "eval": [records], "evaluation": dict}}.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    colors = {"residual": "tab:blue", "blackbox": "tab:orange"}
    for kind, r in runs.items():
        c = colors.get(kind)
        x, y = _curve(r["train"])
        ax[0].plot(x, y, color=c, label=f"{kind} train")
        x, y = _curve(r["eval"])
        ax[0].plot(x, y, "o--", color=c, label=f"{kind} held-out")
        ev = r["evaluation"]
        ax[1].plot(ev["horizon_s"], ev["relative_rollout_error"], "o-", color=c, label=kind)
        ax[2].plot(ev["horizon_s"], ev["iou_e"], "o-", color=c, label=f"{kind} object (e)")
        ax[2].plot(ev["horizon_s"], ev["iou_m"], "s:", color=c, label=f"{kind} pusher (m)")
    ax[0].set(xlabel="step", ylabel="total loss (eq. 20)", yscale="log", title="loss")
    ax[1].set(xlabel="horizon (s)", ylabel="||x - x̂||² / latent spread",
              title="latent rollout error (held-out)")
    ax[2].set(xlabel="horizon (s)", ylabel="IoU", ylim=(0, 1),
              title="decoded-rollout mask IoU (held-out)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def markdown_report(summary: dict[str, Any]) -> str:
    """The text of report.md from the summary dict."""
    from contactjax.model.losses import TERM_NAMES

    cfg = summary["config"]
    lines = [f"# contactjax main job: `{summary['name']}`", "",
             f"Device: {summary['device']} · jax {summary['jax']} · {summary['date']}  ",
             f"Data: {cfg['data']['n_traj']} training and {cfg['data']['eval_traj']} held-out "
             f"trajectories of {cfg['data']['n_frames']} frames, "
             f"{cfg['render']['height']}x{cfg['render']['width']} RGB-D, K={cfg['data']['K']}, "
             f"H={cfg['data']['H']}, stride {cfg['data']['stride']}; "
             f"{cfg['train']['steps']} steps of batch {cfg['data']['batch_size']} per model.", "",
             "## Wall time", "", "This process:", "", "| stage | seconds |", "|---|---|"]
    for k, v in summary["timings_s"].items():
        lines.append(f"| {k} | {v:.1f} |")
    # A resumed job's timings above cover its last process only; the trainer's own clock
    # covers every segment (`contactjax.train.curves.wall_clock`).
    timed = {k: m for k, m in summary["models"].items() if m.get("train_wall_s") is not None}
    if timed:
        lines += ["", "Each model's training over all of its processes (the trainer's clock: "
                  "compile and training loop; each process makes its data once, before both):",
                  "", "| model | processes | seconds |", "|---|---|---|"]
        lines += [f"| {k} | {m['segments']} | {m['train_wall_s']:.1f} |" for k, m in timed.items()]
    lines += ["", "## Final losses (eq. 20 terms)", "",
              "| model | split | " + " | ".join(TERM_NAMES) + " | total |",
              "|---|---|" + "---|" * (len(TERM_NAMES) + 1)]
    for kind, m in summary["models"].items():
        for split in ("train", "eval"):
            rec = m[f"final_{split}"]
            lines.append(f"| {kind} | {split} | " + " | ".join(_fmt(rec.get(k)) for k in
                                                                 (*TERM_NAMES, "loss")) + " |")
    hs = summary["models"][next(iter(summary["models"]))]["evaluation"]["horizon_s"]
    pick = sorted({1, len(hs) // 2, len(hs) - 1} - {0}) if len(hs) > 1 else [0]
    lines += ["", "## Held-out rollout from t_0 (no images after t_0)", "",
              "Relative rollout error ||x(t) - x̂(t)||² / latent spread, and IoU of the decoded "
              "rollout's masks with the ground truth (p > 0.5).", "",
              "| model | " + " | ".join(f"err @ {hs[i]:.3g}s" for i in pick) + " | "
              + " | ".join(f"IoU e @ {hs[i]:.3g}s" for i in pick) + " | "
              + " | ".join(f"IoU m @ {hs[i]:.3g}s" for i in pick) + " | windows |",
              "|---|" + "---|" * (3 * len(pick) + 1)]
    for kind, m in summary["models"].items():
        ev = m["evaluation"]
        lines.append(f"| {kind} | " + " | ".join(_fmt(ev["relative_rollout_error"][i])
                                                  for i in pick) + " | "
                     + " | ".join(_fmt(ev["iou_e"][i]) for i in pick) + " | "
                     + " | ".join(_fmt(ev["iou_m"][i]) for i in pick)
                     + f" | {ev['n_windows']} |")
    lines += ["", "![loss curves, rollout error and mask IoU vs horizon](report.png)", "",
              "This is the main job's brief evaluation (one seed, one data set, no confidence "
              "intervals); `contactjax evaluate` gives the full one.", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- the job


def _last(records: list[dict[str, Any]]) -> dict[str, Any]:
    return records[-1] if records else {}


def run(config: Config, out: str | Path, *, progress: bool = True,
        stop: StopFlag | None = None, name: str | None = None,
        pools: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """Generates data, trains both models, evaluates them, writes report.md/png + summary.json.

    Args:
      config: the run's Config (its ModelConfig.kind is replaced by each of MODEL_KINDS).
      out: the output directory.
      progress: tqdm bars.
      stop: a StopFlag (SIGINT/SIGTERM are routed to it while training).
      name: the report's title (default: out's name).
      pools: (train_pool, eval_pool) to use instead of simulating them (`trainer.make_pools`).

    Returns:
      the summary dict ({"status": "finished" | "interrupted", "message", "report", ...}).

    Raises:
      TrainingDiverged: a model's loss stayed non-finite (its last good checkpoint is kept).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stop = stop if stop is not None else StopFlag()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pools = trainer.make_pools(config) if pools is None else pools
    jax.block_until_ready(pools)
    timings["generate (simulate + render on device)"] = time.perf_counter() - t0
    models: dict[str, dict[str, Any]] = {}
    params = {}
    for kind in MODEL_KINDS:
        cfg = config.replace(model=dataclasses.replace(config.model, kind=kind))
        t = time.perf_counter()
        res = trainer.train(cfg, out / kind, pools=pools, progress=progress, stop=stop)
        timings[f"train {kind}"] = time.perf_counter() - t
        r = res.results[0]
        if r.status != "finished":
            summary = {"status": r.status, "message": f"{kind}: {r.message}",
                       "report": None}
            (out / "summary.json").write_text(json.dumps(summary, indent=2))
            return summary
        params[kind] = res.params[0]
        models[kind] = {"config": cfg}
    t = time.perf_counter()
    runs = {}
    for kind in MODEL_KINDS:
        cfg = models[kind].pop("config")
        records = read_metrics(out / kind / "metrics.jsonl", None)
        train_recs = [r for r in records if r.get("kind") == "train"]
        eval_recs = [r for r in records if r.get("kind") == "eval"]
        compiled = [r for r in records if r.get("event") == "compiled"]  # one per process
        _, clock = wall_clock(records)  # stitched over resumed processes
        evaluation = evaluate_params(params[kind], cfg, pools[1])
        models[kind].update(final_train=_last(train_recs), final_eval=_last(eval_recs),
                            evaluation=evaluation,
                            compile_s=compiled[-1]["compile_s"] if compiled else None,
                            segments=len(compiled),
                            train_wall_s=float(clock[-1]) if clock.size else None,
                            windows_per_s=float(np.median([r["windows_per_s"]
                                                           for r in train_recs[1:]]))
                            if len(train_recs) > 1 else None)
        runs[kind] = {"train": train_recs, "eval": eval_recs, "evaluation": evaluation}
    timings["evaluate"] = time.perf_counter() - t
    plot_report(out / "report.png", runs)
    timings["total"] = time.perf_counter() - t0
    summary = {"status": "finished", "message": "", "name": name or out.name,
               "report": str(out / "report.md"), "device": jax.devices()[0].device_kind,
               "jax": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
               "config": json.loads(config.to_json()), "timings_s": timings, "models": models}
    (out / "report.md").write_text(markdown_report(summary))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


__all__ = ["MODEL_KINDS", "combine_spread", "evaluate_params", "horizon_sums", "markdown_report",
           "plot_report", "run"]
