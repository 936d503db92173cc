"""Ablation: which representation keeps the scene in the latents (issue 25, item 1).

Each variant changes only the autoencoder's representation options (ModelConfig.encoder,
.decoder, .latent_norm; contactjax/model/autoencoder.py) of the gated residual model:

  conv                 today's model (the proposal's: conv encoder, Dense + upsample decoder)
  coordconv            two coordinate channels on the encoder's input (Liu et al. 2018)
  keypoints            spatial-softmax keypoint encoder (Finn et al. 2016)
  broadcast            spatial broadcast decoder (Watters et al. 2019)
  keypoints_broadcast  both
  latent_norm          x_m, x_e each standardised over their components

For each variant, `--seeds` seeds are trained as one sweep (`contactjax.train.train_sweep`:
one compiled program per variant, called per seed) on pools simulated and rendered once and
shared by every variant (`train.trainer.make_pools`), then evaluated
(`contactjax.eval.evaluate_runs`) on held-out trajectories from x(t_0) only over the training
window's horizon, with the linear pose probe and the hold / DMDc / eDMDc baselines fitted in
each run's latent space, no OOD split. Tabulated per variant (per seed and mean): object and
pusher mask IoU of the decoded rollout at t_0 and at the last horizon, the probe's object
position and yaw errors at t_0, contact F1 on encoded latents, the learned rollout error over
the latent variance, and the learned model's error over each baseline's (the worst horizon).

    python experiments/representation.py --out OUT [--size cpu|gpu] [--seeds 2] [--steps N]
        [--variants conv,keypoints,...] [--set PATH=VALUE] [--no-progress]

`cpu` (default) is the quick preset (32x32 RGB-D, 32 training trajectories, H = 8, 300 steps):
minutes per run on a 2-core CPU, so read differences against the seeds' spread. `gpu` is the
paper preset (64x64, 4096 trajectories, H = 40) with `--steps` (default 4000) and 3 seeds.
Writes OUT/runs/<variant>/run_<i>/, OUT/reports/<variant>/ (the full evaluation), and the
small summary OUT/summary/{results.json, report.md, <variant>.json} (each <variant>.json is the
evaluation's results.json cut to the rows and metrics below, for experiments/record.py).
Resumable: run the same command again after an interruption.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root
sys.path.insert(0, str(Path(__file__).resolve().parent))  # residual_vs_blackbox

VARIANTS: dict[str, dict[str, Any]] = {
    "conv": {},
    "coordconv": {"encoder": "coordconv"},
    "keypoints": {"encoder": "keypoints"},
    "broadcast": {"decoder": "broadcast"},
    "keypoints_broadcast": {"encoder": "keypoints", "decoder": "broadcast"},
    "latent_norm": {"latent_norm": "layer"},
}
BASELINES = ("hold", "dmdc", "edmdc")
SPLIT = "in_distribution"
# metrics kept in the per-variant JSON (the rest of the evaluation stays in OUT/reports/)
KEEP_PER_HORIZON = ("latent_err", "latent_err_rel", "iou_e", "iou_m", "contact_f1",
                    "object_pos_cm", "object_yaw_deg", "pusher_pos_cm")
KEEP_SCALARS = ("contact_f1_encoded", "object_pos_cm_encoded", "object_yaw_deg_encoded",
                "pusher_pos_cm_encoded", "latent_scale", "diverged_fraction", "n_windows")
# (column, label) of the summary table, in order
COLUMNS = (("iou_e_t0", "object IoU t_0"), ("iou_e_end", "object IoU end"),
           ("iou_m_t0", "pusher IoU t_0"), ("iou_m_end", "pusher IoU end"),
           ("object_pos_cm_t0", "probe object pos t_0 (cm)"),
           ("object_yaw_deg_t0", "probe object yaw t_0 (deg)"),
           ("contact_f1_encoded", "contact F1 (encoded)"),
           ("latent_err_rel_t1", "err/var t_1"), ("latent_err_rel_end", "err/var end"),
           ("vs_hold", "learned / hold (worst h)"), ("vs_dmdc", "learned / DMDc (worst h)"),
           ("vs_edmdc", "learned / eDMDc (worst h)"))
HIGHER_IS_BETTER = {"iou_e_t0", "iou_e_end", "iou_m_t0", "iou_m_end", "contact_f1_encoded"}


def base_config(size: str, steps: int | None, overrides: list[str]):
    """The Config every variant shares (the variants change ModelConfig's representation)."""
    from residual_vs_blackbox import with_steps

    from contactjax.config import preset, with_overrides

    if size == "gpu":
        cfg = with_steps(preset("paper"), 4000 if steps is None else steps)
    else:
        cfg = with_steps(preset("quick"), steps)
    return with_overrides(cfg, overrides)


def eval_config(size: str, horizon_s: float):
    """The evaluation: probe on, hold / DMDc / eDMDc, no OOD split, no hard gate, no video."""
    from contactjax.config import EvalConfig

    common = dict(horizon_s=horizon_s, baselines=BASELINES, probe=True, hard_gate=False,
                  ood=None, video=False, starts_per_traj=2, fit_starts=4)
    if size == "gpu":
        return EvalConfig(n_traj=64, batch_size=64, fit_traj=256, **common)
    return EvalConfig(n_traj=32, batch_size=16, fit_traj=32, **common)


def worst_ratio(learned: list[float], baseline: list[float]) -> float:
    """max over horizons h >= 1 of learned[h] / baseline[h] (NaN-free horizons only): below 1,
    the learned model is better at every horizon."""
    ratios = [a / b for a, b in zip(learned[1:], baseline[1:], strict=True)
              if math.isfinite(a) and math.isfinite(b) and b > 0]
    return max(ratios) if ratios else math.nan


def seed_metrics(run: Any, kind: str = "residual") -> dict[str, float]:
    """The table's numbers for one evaluated run (a contactjax.eval RunEvaluation)."""
    from contactjax.eval.results import Variant

    row = run.row(SPLIT, Variant(kind))
    ph, sc = row.per_horizon, row.scalars
    out = {"iou_e_t0": ph["iou_e"][0], "iou_e_end": ph["iou_e"][-1],
           "iou_m_t0": ph["iou_m"][0], "iou_m_end": ph["iou_m"][-1],
           "object_pos_cm_t0": ph["object_pos_cm"][0],
           "object_yaw_deg_t0": ph["object_yaw_deg"][0],
           "pusher_pos_cm_t0": ph["pusher_pos_cm"][0],
           "contact_f1_encoded": sc["contact_f1_encoded"],
           "latent_err_rel_t1": ph["latent_err_rel"][1],
           "latent_err_rel_end": ph["latent_err_rel"][-1]}
    for b in BASELINES:
        base = run.row(SPLIT, Variant(kind, None, b))
        out[f"vs_{b}"] = worst_ratio(ph["latent_err"], base.per_horizon["latent_err"])
    return {k: float(v) for k, v in out.items()}


def summarise(per_seed: list[dict[str, float]]) -> dict[str, dict[str, Any]]:
    """{metric: {"mean", "min", "max", "lo", "hi", "values"}} over seeds (lo, hi: Student's t
    95 % interval; NaN with one seed)."""
    from contactjax.eval.stats import t_interval

    out = {}
    for k in per_seed[0]:
        vals = [s[k] for s in per_seed]
        ci = t_interval(vals)
        out[k] = {"mean": ci.mean, "min": min(vals), "max": max(vals), "lo": ci.lo,
                  "hi": ci.hi, "values": vals}
    return out


def compact_results(results: dict[str, Any], kind: str = "residual") -> dict[str, Any]:
    """An evaluation's results.json cut to SPLIT, the learned model and BASELINES, and the
    KEEP_* metrics (the schema of `contactjax.eval.report.write_report`)."""
    def keep_row(r: dict[str, Any]) -> bool:
        return r["split"] == SPLIT and r["model"] == kind and (
            r["baseline"] is None and r["gate"] == "soft" or r["baseline"] in BASELINES)

    def cut(r: dict[str, Any]) -> dict[str, Any]:
        return {**r, "per_horizon": {k: v for k, v in r["per_horizon"].items()
                                     if k in KEEP_PER_HORIZON},
                "scalars": {k: v for k, v in r["scalars"].items() if k in KEEP_SCALARS}}

    agg = results["aggregate"]
    return {"meta": results["meta"],
            "aggregate": {"horizons_s": agg["horizons_s"],
                          "rows": [cut(r) for r in agg["rows"] if keep_row(r)]},
            "runs": [{**run, "rows": [cut(r) for r in run["rows"] if keep_row(r)]}
                     for run in results["runs"]]}


def json_safe(obj: Any, digits: int = 6) -> Any:
    """obj with NaN / inf floats as None (strict JSON), floats to `digits` significant
    digits (the summary is small, and the seeds differ long before the 7th digit)."""
    if isinstance(obj, dict):
        return {k: json_safe(v, digits) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v, digits) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.{digits}g}") if math.isfinite(obj) else None
    return obj


def _cell(s: dict[str, Any]) -> str:
    return f"{s['mean']:.3g} ({', '.join(f'{v:.3g}' for v in s['values'])})"


def markdown(record: dict[str, Any]) -> str:
    """The summary table: mean (per-seed values) per variant, and each variant against conv."""
    rows = record["variants"]
    ref = rows.get("conv")
    data = record["config"]["data"]
    lines = [f"# Representation ablation ({record['device']}, jax {record['jax']}, "
             f"{record['size']} size, {record['steps']} steps, {record['seeds']} seeds, "
             f"{data['n_traj']} training trajectories)", "",
             f"Held-out windows from x(t_0) only, {record['horizon_s']:.3g} s horizons (the "
             "training window); 'end' = the last horizon, t_1 = one window interval. Cells: "
             "mean over seeds (each seed's value). learned / X: the learned rollout error "
             "over baseline X's at the horizon where that ratio is largest (< 1: better than "
             "X at every horizon).", "",
             "| variant | " + " | ".join(label for _, label in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(_cell(r["summary"][c]) for c, _ in COLUMNS)
                     + " |")
    if ref is not None:
        lines += ["", "Against `conv` (today's model): `+` better, `-` worse, by more than the "
                  "two models' seed ranges allow (the ranges do not overlap), `~` otherwise.",
                  "", "| variant | " + " | ".join(label for _, label in COLUMNS) + " |",
                  "|---|" + "---|" * len(COLUMNS)]
        for name, r in rows.items():
            if name != "conv":
                lines.append(f"| {name} | " + " | ".join(
                    _versus(r["summary"][c], ref["summary"][c], c) for c, _ in COLUMNS) + " |")
    lines += ["", "| variant | train s | evaluate s | params (autoencoder) |", "|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['train_s']:.0f} | {r['eval_s']:.0f} | "
                     f"{r['params_autoencoder']} |")
    return "\n".join(lines) + "\n"


def _versus(a: dict[str, Any], b: dict[str, Any], metric: str) -> str:
    if not all(math.isfinite(x) for x in (a["min"], a["max"], b["min"], b["max"])):
        return "n/a"
    if min(len(a["values"]), len(b["values"])) < 2:
        return "? (1 seed)"
    up = metric in HIGHER_IS_BETTER
    if a["min"] > b["max"]:
        return "+" if up else "-"
    if a["max"] < b["min"]:
        return "-" if up else "+"
    return "~"


def run_variant(name: str, base: Any, pools: Any, ecfg: Any, args: argparse.Namespace
                ) -> dict[str, Any]:
    """Trains and evaluates one variant's seeds; returns its summary record."""
    import jax

    from contactjax.eval.evaluate import evaluate_runs
    from contactjax.model.autoencoder import init_autoencoder
    from contactjax.model.model import ModelSpec
    from contactjax.nn.layers import param_count
    from contactjax.train.sweep import parse_sweep, sweep_configs
    from contactjax.train.trainer import train_sweep

    cfg = base.replace(model=dataclasses.replace(base.model, **VARIANTS[name]))
    t = time.perf_counter()
    res = train_sweep(sweep_configs(cfg, parse_sweep([f"seeds={args.seeds}"])),
                      args.out / "runs" / name, pools=pools, progress=not args.no_progress)
    train_s = time.perf_counter() - t
    bad = [r.message for r in res.results if r.status != "finished"]
    if bad:
        raise RuntimeError(f"{name}: runs did not finish: {bad}")
    t = time.perf_counter()
    ev = evaluate_runs([args.out / "runs" / name], ecfg, args.out / "reports" / name,
                       progress=not args.no_progress,
                       meta={"variant": name, "representation": json.dumps(VARIANTS[name])})
    eval_s = time.perf_counter() - t
    per_seed = [seed_metrics(run) for run in ev["runs"]]
    spec = ModelSpec.from_config(cfg)
    n_params = param_count(jax.eval_shape(
        lambda k: init_autoencoder(k, cfg.model, spec.frame_shape), jax.random.key(0)))
    compact = compact_results(json.loads(Path(ev["json"]).read_text()))
    return {"representation": VARIANTS[name], "train_s": train_s, "eval_s": eval_s,
            "params_autoencoder": n_params, "per_seed": per_seed,
            "summary": summarise(per_seed), "compact": compact}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--size", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--seeds", type=int, default=None, help="default: 2 (cpu), 3 (gpu)")
    p.add_argument("--steps", type=int, default=None, help="default: the preset's (cpu), 4000")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.seeds is None:
        args.seeds = 3 if args.size == "gpu" else 2
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        p.error(f"--variants: unknown {unknown}; expected names from {list(VARIANTS)}")
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    try:
        base = base_config(args.size, args.steps, args.overrides)
    except ValueError as e:
        p.error(str(e))

    import jax

    from contactjax.train.trainer import make_pools

    horizon = base.data.H * base.data.stride * base.sim.frame_dt
    ecfg = eval_config(args.size, horizon)
    t0 = time.perf_counter()
    pools = make_pools(base)
    jax.block_until_ready(pools[0].mask_m)
    pools_s = time.perf_counter() - t0
    summary_dir = args.out / "summary"
    summary_dir.mkdir(parents=True, exist_ok=True)
    record = {"device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
              "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"), "size": args.size,
              "seeds": args.seeds, "steps": base.train.steps, "horizon_s": horizon,
              "command": "python experiments/representation.py " + " ".join(
                  a for a in (argv if argv is not None else sys.argv[1:])),
              "pools_s": pools_s, "config": json.loads(base.to_json()),
              "eval_config": json.loads(json.dumps(dataclasses.asdict(ecfg), default=str)),
              "variants": {}}
    for name in names:
        r = run_variant(name, base, pools, ecfg, args)
        compact = r.pop("compact")
        compact["meta"].update(command=record["command"], date=record["date"],
                               scale=f"{args.size}: {base.train.steps} steps")
        (summary_dir / f"{name}.json").write_text(json.dumps(json_safe(compact), indent=1))
        record["variants"][name] = r
        print(f"{name}: " + ", ".join(f"{c} {r['summary'][c]['mean']:.3g}" for c, _ in COLUMNS),
              flush=True)
        (summary_dir / "results.json").write_text(json.dumps(json_safe(record), indent=1))
    record["total_s"] = time.perf_counter() - t0
    (summary_dir / "results.json").write_text(json.dumps(json_safe(record), indent=1))
    text = markdown(record)
    (summary_dir / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
