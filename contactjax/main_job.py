"""The main job (`contactjax run`): generate data on the device, train the residual model and the
black-box baseline on it, evaluate both briefly on held-out windows, write one report.

    out/
      residual/  blackbox/    run directories (contactjax/train/checkpoint.py)
      report.md               training times and losses, then the evaluation's tables
      loss_curves.png         training and held-out loss vs step
      plots/  videos/         the evaluation's plots and decoded-rollout GIFs
      results.json            the evaluation (contactjax.eval's schema)
      summary.json            the job's numbers: per model its final losses, timings, the
                              evaluation's main curves

The brief evaluation is `contactjax.eval` with a small configuration (`BRIEF_EVAL`: no
baselines, no probe, no hard gate, no OOD split, one seed so no intervals) on the training
run's own held-out pool: the windows spread evenly over it (`data.windows.spread_windows`), each
model encoding the K frames of t_0 and rolling its latent ODE out under the recorded controls
without another image. `contactjax evaluate` gives the full evaluation.

Interruption: a SIGINT/SIGTERM while training checkpoints the current model and stops the job;
running the same command again regenerates the same data (same key) and resumes. A finished run
found in `out` is not trained again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from contactjax.config import Config, EvalConfig
from contactjax.data.windows import start_range
from contactjax.eval import report
from contactjax.eval.evaluate import HELD_OUT, LoadedRun, evaluate_run, pool_windows
from contactjax.eval.results import RunEvaluation, Variant
from contactjax.model.losses import TERM_NAMES
from contactjax.model.model import ModelSpec
from contactjax.train import trainer
from contactjax.train.curves import wall_clock
from contactjax.train.metrics_log import read_metrics
from contactjax.train.signals import StopFlag

MODEL_KINDS = ("residual", "blackbox")
MAX_EVAL_BATCHES = 32  # held-out batches (of DataConfig.batch_size windows) evaluated at most
# Windows per evaluation call: each window encodes and decodes all H+1 of its times, so the
# paper preset's 256 at once nearly filled an 80 GB card (benchmarks/RESULTS.md).
EVAL_WINDOWS_PER_CALL = 32
BRIEF_EVAL = EvalConfig(baselines=(), probe=False, hard_gate=False, ood=None, video=True,
                        batch_size=EVAL_WINDOWS_PER_CALL)


# ---------------------------------------------------------------------------- evaluation


def brief_eval_config(config: Config) -> EvalConfig:
    """BRIEF_EVAL with windows per call the largest divisor of the batch size not above
    EVAL_WINDOWS_PER_CALL (it bounds the device memory, not the result)."""
    b = config.data.batch_size
    per_call = max(c for c in range(1, min(EVAL_WINDOWS_PER_CALL, b) + 1) if b % c == 0)
    return dataclasses.replace(BRIEF_EVAL, batch_size=per_call)


def held_out_windows(config: Config, eval_pool: Any) -> int:
    """How many held-out windows the brief evaluation takes: up to MAX_EVAL_BATCHES batches
    of DataConfig.batch_size, no more batches than the pool's windows fill."""
    d = config.data
    lo, hi = start_range(int(eval_pool.mask_m.shape[1]), d)
    n_windows = int(np.asarray(eval_pool.ok).sum()) * (hi - lo + 1)
    return max(1, min(MAX_EVAL_BATCHES, math.ceil(n_windows / d.batch_size))) * d.batch_size


def evaluate_model(params: Any, config: Config, eval_pool: Any, run_dir: Path,
                   step: int) -> RunEvaluation:
    """The brief evaluation of one trained model on the held-out pool."""
    run = LoadedRun(name=config.model.kind, path=run_dir, config=config,
                    spec=ModelSpec.from_config(config), params=params, step=step)
    ws = pool_windows(eval_pool, config.data, held_out_windows(config, eval_pool))
    return evaluate_run(run, brief_eval_config(config), {HELD_OUT: ws})


def curves(ev: RunEvaluation) -> dict[str, Any]:
    """The evaluation's main curves of the soft-gated model, for summary.json."""
    row = ev.row(HELD_OUT, Variant(ev.kind))
    ph, sc = row.per_horizon, row.scalars
    return {"horizon_s": ev.horizons_s, "rollout_error": ph["latent_err"],
            "relative_rollout_error": ph["latent_err_rel"], "latent_spread": sc["latent_scale"],
            "iou_m": ph["iou_m"], "iou_e": ph["iou_e"], "n_windows": int(sc["n_windows"]),
            "ode_failed_batches": int(sc["ode_failed_batches"])}


# ---------------------------------------------------------------------------- report


def _curve(records: list[dict[str, Any]]) -> tuple[list[int], list[float]]:
    pts = [(r["step"], r["loss"]) for r in records if isinstance(r.get("loss"), int | float)]
    return [p[0] for p in pts], [float(p[1]) for p in pts]


def plot_losses(path: Path, records: dict[str, list[dict[str, Any]]]) -> Path:
    """Training and held-out total loss (eq. 20) vs step of each model, as a PNG."""
    import matplotlib  # pyplot is slow to import: only the report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    colors = {"residual": "tab:blue", "blackbox": "tab:orange"}
    for kind, recs in records.items():
        x, y = _curve([r for r in recs if r.get("kind") == "train"])
        ax.plot(x, y, color=colors.get(kind), label=f"{kind} train")
        x, y = _curve([r for r in recs if r.get("kind") == "eval"])
        ax.plot(x, y, "o--", color=colors.get(kind), label=f"{kind} held-out")
    ax.set(xlabel="step", ylabel="total loss (eq. 20)", yscale="log", title="loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return "-" if v is None else str(v)


def training_sections(summary: dict[str, Any]) -> list[str]:
    """The report's markdown before the evaluation: data, wall times, final losses."""
    cfg, models = summary["config"], summary["models"]
    data = (f"Data: {cfg['data']['n_traj']} training and {cfg['data']['eval_traj']} held-out "
            f"trajectories of {cfg['data']['n_frames']} frames, "
            f"{cfg['render']['height']}x{cfg['render']['width']} RGB-D, K={cfg['data']['K']}, "
            f"H={cfg['data']['H']}, stride {cfg['data']['stride']}; "
            f"{cfg['train']['steps']} steps of batch {cfg['data']['batch_size']} per model.")
    wall = ["## Wall time", "", "This process:", "", "| stage | seconds |", "|---|---|"]
    wall += [f"| {k} | {v:.1f} |" for k, v in summary["timings_s"].items()]
    # A resumed job's timings above cover its last process only; the trainer's own clock
    # covers every segment (`contactjax.train.curves.wall_clock`).
    timed = {k: m for k, m in models.items() if m.get("train_wall_s") is not None}
    if timed:
        wall += ["", "Each model's training over all of its processes (the trainer's clock: "
                 "compile and training loop; each process makes its data once, before both):",
                 "", "| model | processes | seconds |", "|---|---|---|"]
        wall += [f"| {k} | {m['segments']} | {m['train_wall_s']:.1f} |" for k, m in timed.items()]
    losses = ["## Final losses (eq. 20 terms)", "",
              "| model | split | " + " | ".join(TERM_NAMES) + " | total |",
              "|---|---|" + "---|" * (len(TERM_NAMES) + 1)]
    for kind, m in models.items():
        for split in ("train", "eval"):
            rec = m[f"final_{split}"]
            losses.append(f"| {kind} | {split} | " + " | ".join(
                _fmt(rec.get(k)) for k in (*TERM_NAMES, "loss")) + " |")
    losses += ["", "![training and held-out loss vs step](loss_curves.png)", "",
               "The evaluation below is the main job's brief one (one seed, one data set, no "
               "confidence intervals); `contactjax evaluate` gives the full one."]
    return [data, "\n".join(wall), "\n".join(losses)]


# ---------------------------------------------------------------------------- the job


def _model_summary(records: list[dict[str, Any]], ev: RunEvaluation) -> dict[str, Any]:
    train = [r for r in records if r.get("kind") == "train"]
    evals = [r for r in records if r.get("kind") == "eval"]
    compiled = [r for r in records if r.get("event") == "compiled"]  # one per process
    _, clock = wall_clock(records)  # stitched over resumed processes
    return {"final_train": train[-1] if train else {}, "final_eval": evals[-1] if evals else {},
            "evaluation": curves(ev),
            "compile_s": compiled[-1]["compile_s"] if compiled else None,
            "segments": len(compiled), "train_wall_s": float(clock[-1]) if clock.size else None,
            "windows_per_s": (float(np.median([r["windows_per_s"] for r in train[1:]]))
                              if len(train) > 1 else None)}


def _stopped(out: Path, kind: str, result: Any) -> dict[str, Any]:
    summary = {"status": result.status, "message": f"{kind}: {result.message}", "report": None}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def run(config: Config, out: str | Path, *, progress: bool = True,
        stop: StopFlag | None = None, name: str | None = None,
        pools: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """Generates data, trains both models, evaluates them, writes the report and summary.json.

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
    trained = {}
    for kind in MODEL_KINDS:
        cfg = config.replace(model=dataclasses.replace(config.model, kind=kind))
        t = time.perf_counter()
        res = trainer.train(cfg, out / kind, pools=pools, progress=progress, stop=stop)
        timings[f"train {kind}"] = time.perf_counter() - t
        if res.results[0].status != "finished":
            return _stopped(out, kind, res.results[0])
        trained[kind] = (cfg, res.params[0], res.results[0].step)
    t = time.perf_counter()
    evals = {k: evaluate_model(p, c, pools[1], out / k, step)
             for k, (c, p, step) in trained.items()}
    timings["evaluate"] = time.perf_counter() - t
    records = {k: read_metrics(out / k / "metrics.jsonl", None) for k in MODEL_KINDS}
    plot_losses(out / "loss_curves.png", records)
    timings["total"] = time.perf_counter() - t0
    summary = {"status": "finished", "message": "", "name": name or out.name,
               "report": str(out / "report.md"), "device": jax.devices()[0].device_kind,
               "jax": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
               "config": json.loads(config.to_json()), "timings_s": timings,
               "models": {k: _model_summary(records[k], evals[k]) for k in MODEL_KINDS}}
    meta = {"device": f"{summary['device']} · jax {summary['jax']}", "date": summary["date"]}
    report.write_report(out, list(evals.values()), meta=meta, sections=training_sections(summary),
                        title=f"contactjax main job: `{summary['name']}`",
                        extra={"job": {k: summary[k] for k in ("name", "timings_s")}})
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


# ---------------------------------------------------------------------------- command


def add_run_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax run` (besides the shared config options)."""
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/<preset>): residual/ and "
                             "blackbox/ run directories, report.md, summary.json, plots")
    return parser


def run_command(args: argparse.Namespace, config: Config, name: str) -> int:
    """`contactjax run`: the main job; returns the exit status (0 done or interrupted with a
    checkpoint written, 1 a model diverged). Bad settings raise ValueError."""
    out = args.out if args.out is not None else Path("runs") / name
    try:
        summary = run(config, out, progress=not args.no_progress)
    except trainer.TrainingDiverged as e:
        print(f"contactjax run: {e}", file=sys.stderr)
        return 1
    if summary["status"] != "finished":
        print(f"contactjax run: {summary['status']}: {summary['message']}")
        return 0
    print(f"report: {summary['report']}")
    return 0


__all__ = ["BRIEF_EVAL", "MODEL_KINDS", "add_run_arguments", "brief_eval_config", "curves",
           "evaluate_model", "held_out_windows", "plot_losses", "run", "run_command",
           "training_sections"]
