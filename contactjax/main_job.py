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
      shipped/                the models shipped in the package (`cj.shipped_models()`),
                              evaluated on the same held-out trajectories rendered at their
                              own image size: report.md, results.json, plots, videos

The brief evaluation is `contactjax.eval` with a small configuration (`BRIEF_EVAL`: no
baselines, no probe, no hard gate, no OOD split, one seed so no intervals) on the training
run's own held-out pool: the windows spread evenly over it (`data.windows.spread_windows`), each
model encoding the K frames of t_0 and rolling its latent ODE out under the recorded controls
without another image. `contactjax evaluate` gives the full evaluation. The report says what a
run of this size can and cannot show (`scale_note`).

Interruption: a SIGINT/SIGTERM while training checkpoints the current model and stops the job;
running the same command again regenerates the same data (same key) and resumes. A finished run
found in `out` is not trained again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from contactjax._figures import pyplot, save_png
from contactjax.config import Config, EvalConfig, to_dict
from contactjax.data import device as data_device
from contactjax.data.windows import start_range
from contactjax.eval import report
from contactjax.eval.evaluate import evaluate_run
from contactjax.eval.results import RunEvaluation, Variant
from contactjax.eval.runs import LoadedRun
from contactjax.eval.splits import HELD_OUT
from contactjax.eval.windows import DataCache, fit_windows, pool_windows, split_windows
from contactjax.model import api
from contactjax.model.losses import TERM_NAMES
from contactjax.model.model import ModelSpec
from contactjax.train import staged, trainer
from contactjax.train.curves import wall_clock
from contactjax.train.metrics_log import read_metrics
from contactjax.train.signals import StopFlag

MODEL_KINDS = ("residual", "blackbox")
AE_DIR = "autoencoder"  # a staged job's autoencoder stage, shared by both kinds
MAX_EVAL_BATCHES = 32  # held-out batches (of DataConfig.batch_size windows) evaluated at most
# Windows per evaluation call: each window encodes and decodes all H+1 of its times, so the
# paper preset's 256 at once nearly filled an 80 GB card (benchmarks/RESULTS.md).
EVAL_WINDOWS_PER_CALL = 32
# Below these a run checks the pipeline, not the proposal's claims (the paper preset: 16000
# steps on 4096 trajectories; experiments/RESULTS.md).
SMALL_STEPS, SMALL_TRAJ = 4000, 1024
BRIEF_EVAL = EvalConfig(baselines=(), probe=False, hard_gate=False, ood=None, video=True,
                        batch_size=EVAL_WINDOWS_PER_CALL)
# `--evaluation full`: what the cpu preset's goals are measured on (issue 31), in minutes on
# a 2-core CPU: 1 s rollouts of 128 held-out windows, the probe and the baselines fitted on 64
# training-distribution trajectories, no OOD split or hard gate.
FULL_EVAL = EvalConfig(horizon_s=1.0, n_traj=64, starts_per_traj=2, batch_size=16,
                       fit_traj=64, fit_starts=4, baselines=("hold", "dmdc", "edmdc"),
                       probe=True, hard_gate=False, ood=None, video=True)
PRESET_EVALUATIONS = {"cpu": FULL_EVAL}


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
                   step: int, evaluation: EvalConfig | None = None,
                   cache: DataCache | None = None) -> RunEvaluation:
    """One trained model's evaluation: the brief one on the job's held-out pool (evaluation
    None), or `evaluation`'s on simulated held-out trajectories with the probe and baselines
    fitted on training-distribution ones (`contactjax.eval`; `cache` shares them between
    models)."""
    run = LoadedRun(name=config.model.kind, path=run_dir, config=config,
                    spec=ModelSpec.from_config(config), params=params, step=step)
    if evaluation is None:
        ws = pool_windows(eval_pool, config.data, held_out_windows(config, eval_pool))
        return evaluate_run(run, brief_eval_config(config), {HELD_OUT: ws})
    cache = DataCache() if cache is None else cache
    fit = fit_windows(run, evaluation, cache) if evaluation.needs_fit else None
    return evaluate_run(run, evaluation, split_windows(run, evaluation, cache), fit)


def curves(ev: RunEvaluation) -> dict[str, Any]:
    """The evaluation's main curves of the soft-gated model, for summary.json."""
    split = next(r.split for r in ev.rows)  # the held-out pool's, or the first simulated split
    row = ev.row(split, Variant(ev.kind))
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
    fig, ax = pyplot().subplots(figsize=(6.5, 4.2))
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
    return save_png(fig, path, dpi=110)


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
            f"H={cfg['data']['H']}, stride {cfg['data']['stride']}; {_schedule_text(cfg)}.")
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
               f"The evaluation below is the main job's {summary.get('evaluation', 'brief')} "
               "one (one seed, one data set, no confidence intervals); `contactjax evaluate` "
               "of several seeds' runs gives intervals."]
    return [data, "\n".join(wall), "\n".join(losses)]


def _schedule_text(cfg: dict[str, Any]) -> str:
    """How each model was trained, from a summary's config dict."""
    t, batch = cfg["train"], cfg["data"]["batch_size"]
    if t.get("schedule", "joint") != "staged":
        return f"{t['steps']} steps of batch {batch} per model"
    st = t["staged"]
    return (f"staged: the autoencoder {st['ae_steps']} steps of batch {st['ae_batch_size']} "
            f"(once, for both models), then per model the latent dynamics {st['dyn_steps']} "
            f"steps of batch {st['dyn_batch_size']} and a joint fine-tune of {t['steps']} steps "
            f"of batch {batch}")


def _hold_text(evals: dict[str, RunEvaluation], res: dict[str, Any]) -> str:
    """The residual model against holding its latent still, from this run's evaluation when it
    has the hold baseline, else the recorded result at the quick preset's size."""
    ev = evals["residual"]
    split = next(r.split for r in ev.rows)
    hold = ev.row(split, Variant("residual", gate=None, baseline="hold"))
    if hold is None:
        return ("and at the quick preset's size the learned dynamics predicted no better than "
                "holding the latent still (experiments/RESULTS.md, the CPU representation "
                "ablation).")
    h = hold.per_horizon["latent_err_rel"][-1]
    r = res["relative_rollout_error"][-1]
    return (f"holding the residual model's latent still reaches {h:.3f} at the same horizon "
            f"against its {r:.3f}.")


def scale_note(config: Config, evals: dict[str, RunEvaluation]) -> str | None:
    """What a run too small for the proposal's claims shows, from its own numbers; None for a
    run of the paper preset's size."""
    d, t = config.data, config.train
    if t.steps >= SMALL_STEPS and d.n_traj >= SMALL_TRAJ:
        return None
    res, bb = (curves(evals[k]) for k in MODEL_KINDS)
    ratio = bb["relative_rollout_error"][-1] / res["relative_rollout_error"][-1]
    iou_m, iou_e = res["iou_m"][0], res["iou_e"][0]
    training = _schedule_text(to_dict(config))
    return "\n".join([
        "## What this run can and cannot show", "",
        f"Each model trained on {d.n_traj} trajectories of "
        f"{config.render.height}x{config.render.width} frames ({training}). The residual "
        f"model's decoded masks at t_0 overlap the truth at IoU {iou_m:.2f} (pusher) and "
        f"{iou_e:.2f} (object).",
        "",
        "It cannot show the proposal's comparison: the black box's relative rollout error at "
        f"{res['horizon_s'][-1]:.2f} s is {ratio:.3f}x the residual model's, from one seed and "
        "one data set, with no interval; " + _hold_text(evals, res) + " The paper preset "
        "(`contactjax run --preset paper`) is the scale of the proposal's claims; what its "
        "recorded run took and measured is in benchmarks/RESULTS.md (\"The main job on the "
        "paper preset\", 2026-12-13). The models shipped with the package, when there are "
        "any, are evaluated on this run's held-out trajectories in `shipped/report.md`."])


def evaluate_shipped(config: Config, out: Path, *, names: tuple[str, ...] | None = None,
                     make_pool=None) -> list[RunEvaluation]:
    """The shipped models on this job's held-out trajectories, each rendered at the model's
    own image size and K; writes out/shipped/ (a report like the job's). Models of another
    scene (SimConfig) are skipped.

    Args:
      config: the job's Config (its DataConfig picks the held-out trajectories).
      out: the job's output directory.
      names: shipped model names (default: `api.shipped_models()`).
      make_pool: `(config) -> held-out Pool` (default: simulated and rendered from the job's
        data key, as the job's own held-out pool).
    """
    names = api.shipped_models() if names is None else names
    if make_pool is None:
        def make_pool(cfg: Config) -> Any:
            key = data_device.split_keys(jax.random.key(cfg.data.seed))[1]
            return data_device.make_pool(key, cfg, cfg.data.eval_traj, report=False)
    evals = []
    for name in names:
        model = api.load(name)
        shipped = Config.load(api.run_directory(name) / api.CONFIG_FILE)
        if shipped.sim != config.sim:
            continue
        cfg = config.replace(render=shipped.render, model=shipped.model, ode=shipped.ode,
                             data=dataclasses.replace(config.data, K=shipped.data.K))
        run = LoadedRun(name=name, path=api.run_directory(name), config=cfg, spec=model.spec,
                        params=model.params, step=shipped.train.steps)
        pool = make_pool(cfg)
        ws = pool_windows(pool, cfg.data, held_out_windows(cfg, pool))
        evals.append(evaluate_run(run, brief_eval_config(cfg), {HELD_OUT: ws}))
    if evals:
        report.write_report(out / "shipped", evals, title="The shipped models on this job's "
                            "held-out trajectories (rendered at each model's image size)")
    return evals


# ---------------------------------------------------------------------------- the job


def source_commit() -> str | None:
    """The git commit of the package's checkout (with "+dirty" when files differ from it), or
    None outside a git checkout: the provenance a model card records."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty else "")


def _from_cli() -> bool:
    """Whether this process is the `contactjax` command (its argv is the job's command)."""
    return Path(sys.argv[0]).name in ("contactjax", "__main__.py", "cli.py")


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


def _train_staged(configs: list[Config], out: Path, pools: Any, progress: bool,
                  stop: StopFlag, timings: dict[str, float]) -> list[Any]:
    """Both kinds' staged training: one autoencoder stage (out/AE_DIR), then each kind's later
    stages in a thread of its own (`staged.train_kinds`); their seconds into `timings`."""
    t = time.perf_counter()
    per_kind: list[dict[str, float]] = [{} for _ in configs]
    results = staged.train_kinds(configs, [out / c.model.kind for c in configs], out / AE_DIR,
                                 pools, progress=progress, stop=stop, timings=per_kind)
    if "autoencoder" in per_kind[0]:
        timings["train autoencoder (both kinds)"] = per_kind[0].pop("autoencoder")
    for c, st in zip(configs, per_kind, strict=True):
        timings.update({f"train {c.model.kind}: {k}": v for k, v in st.items()})
    timings["train (all stages; the kinds' later stages side by side)"] = (
        time.perf_counter() - t)
    return results


def _stopped(out: Path, kind: str, result: Any) -> dict[str, Any]:
    summary = {"status": result.status, "message": f"{kind}: {result.message}", "report": None}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def run(config: Config, out: str | Path, *, progress: bool = True,
        stop: StopFlag | None = None, name: str | None = None,
        pools: tuple[Any, Any] | None = None,
        evaluation: EvalConfig | None = None) -> dict[str, Any]:
    """Generates data, trains both models, evaluates them, writes the report and summary.json.

    Args:
      config: the run's Config (its ModelConfig.kind is replaced by each of MODEL_KINDS).
      out: the output directory.
      progress: tqdm bars.
      stop: a StopFlag (SIGINT/SIGTERM are routed to it while training).
      name: the report's title (default: out's name).
      pools: (train_pool, eval_pool) to use instead of simulating them (`trainer.make_pools`);
        the shipped models are evaluated only on pools the job simulated itself.
      evaluation: None for the brief evaluation on the job's held-out pool, else this
        EvalConfig's on simulated held-out trajectories (`evaluate_model`).

    Returns:
      the summary dict ({"status": "finished" | "interrupted", "message", "report", ...}).

    Raises:
      TrainingDiverged: a model's loss stayed non-finite (its last good checkpoint is kept).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    commit = source_commit()  # the code that trains: commits made while it runs are not it
    stop = stop if stop is not None else StopFlag()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    own_pools = pools is None
    pools = trainer.make_pools(config) if own_pools else pools
    jax.block_until_ready(pools)
    timings["generate (simulate + render on device)"] = time.perf_counter() - t0
    configs = [config.replace(model=dataclasses.replace(config.model, kind=k))
               for k in MODEL_KINDS]
    train = _train_staged if config.train.schedule == "staged" else _train_one_by_one
    results = train(configs, out, pools, progress, stop, timings)
    trained = {}
    for cfg, res in zip(configs, results, strict=False):
        if res.results[0].status != "finished":
            return _stopped(out, cfg.model.kind, res.results[0])
        trained[cfg.model.kind] = (cfg, res.params[0], res.results[0].step)
    t = time.perf_counter()
    cache = DataCache()
    evals = {k: evaluate_model(p, c, pools[1], out / k, step, evaluation, cache)
             for k, (c, p, step) in trained.items()}
    timings["evaluate"] = time.perf_counter() - t
    records = {k: read_metrics(out / k / "metrics.jsonl", None) for k in MODEL_KINDS}
    plot_losses(out / "loss_curves.png", records)
    timings["total"] = time.perf_counter() - t0
    summary = _summary(config, name or out.name, out, commit, evaluation, timings,
                       {k: _model_summary(records[k], evals[k]) for k in MODEL_KINDS})
    # the shipped models see the same held-out trajectories only when the job simulated its own
    shipped = evaluate_shipped(config, out) if own_pools else []
    summary["shipped"] = [ev.run for ev in shipped]
    _write_report(config, out, summary, evals)
    return summary


def _train_one_by_one(configs: list[Config], out: Path, pools: Any, progress: bool,
                      stop: StopFlag, timings: dict[str, float]) -> list[Any]:
    """Each kind trained in turn (until one does not finish); their seconds into `timings`."""
    results = []
    for cfg in configs:
        t = time.perf_counter()
        results.append(trainer.train(cfg, out / cfg.model.kind, pools=pools,
                                     progress=progress, stop=stop))
        timings[f"train {cfg.model.kind}"] = time.perf_counter() - t
        if results[-1].results[0].status != "finished":
            break
    return results


def _summary(config: Config, name: str, out: Path, commit: str | None,
             evaluation: EvalConfig | None, timings: dict[str, float],
             models: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """summary.json of a finished job, but for its shipped models' evaluations."""
    return {"status": "finished", "message": "", "name": name,
            "report": str(out / "report.md"), "device": jax.devices()[0].device_kind,
            "jax": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "command": " ".join(["contactjax", *sys.argv[1:]]) if _from_cli() else None,
            "commit": commit, "host_cpus": os.cpu_count(),
            "evaluation": "brief" if evaluation is None else "full",
            "config": json.loads(config.to_json()), "timings_s": timings, "models": models}


def _write_report(config: Config, out: Path, summary: dict[str, Any],
                  evals: dict[str, RunEvaluation]) -> None:
    """out/report.md (training sections, then the evaluation's), results.json, summary.json."""
    note = scale_note(config, evals)
    meta = {"device": f"{summary['device']} · jax {summary['jax']}", "date": summary["date"]}
    sections = training_sections(summary) + ([note] if note else [])
    report.write_report(out, list(evals.values()), meta=meta, sections=sections,
                        title=f"contactjax main job: `{summary['name']}`",
                        extra={"job": {k: summary[k] for k in ("name", "timings_s")}})
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))


# ---------------------------------------------------------------------------- command


EVALUATIONS = ("brief", "full")


def job_evaluation(choice: str | None, preset: str | None) -> EvalConfig | None:
    """The EvalConfig of `contactjax run --evaluation CHOICE` (None: the brief evaluation);
    without a choice, the preset's (PRESET_EVALUATIONS) or the brief one."""
    if choice is None:
        return PRESET_EVALUATIONS.get(preset)
    if choice not in EVALUATIONS:
        raise ValueError(f"--evaluation {choice!r}: expected one of {list(EVALUATIONS)}")
    return FULL_EVAL if choice == "full" else None


def add_run_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax run` (besides the shared config options)."""
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/<preset>): residual/ and "
                             "blackbox/ run directories, report.md, summary.json, plots")
    parser.add_argument("--evaluation", choices=EVALUATIONS, default=None,
                        help="brief: the job's held-out pool, no baselines or probe; full: "
                             "simulated held-out trajectories to 1 s with the pose probe and "
                             "the hold / DMDc / eDMDc baselines (default: full for the cpu "
                             "preset, brief otherwise)")
    return parser


def run_command(args: argparse.Namespace, config: Config, name: str) -> int:
    """`contactjax run`: the main job; returns the exit status (0 done or interrupted with a
    checkpoint written, 1 a model diverged). Bad settings raise ValueError."""
    out = args.out if args.out is not None else Path("runs") / name
    evaluation = job_evaluation(args.evaluation, args.preset if args.config is None else None)
    try:
        summary = run(config, out, progress=not args.no_progress, evaluation=evaluation)
    except trainer.TrainingDiverged as e:
        print(f"contactjax run: {e}", file=sys.stderr)
        return 1
    if summary["status"] != "finished":
        print(f"contactjax run: {summary['status']}: {summary['message']}")
        return 0
    print(f"report: {summary['report']}")
    return 0


__all__ = ["AE_DIR", "BRIEF_EVAL", "EVALUATIONS", "FULL_EVAL", "MODEL_KINDS",
           "PRESET_EVALUATIONS", "add_run_arguments", "brief_eval_config", "curves",
           "evaluate_model", "evaluate_shipped", "held_out_windows", "job_evaluation",
           "plot_losses", "run", "run_command", "scale_note", "training_sections"]
