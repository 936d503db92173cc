"""Ablation: how the rollout loss L^d (eq. 19) treats its target, and latent collapse.

L^d compares the ODE rollout from the encoder's x(t_0) with the encoder's own x(t_1..t_H). Two
choices (ModelConfig), four combinations, each trained with the same data and seeds:
  rollout_target "grad" (the proposal: the encoder also gets gradients through the target) or
                 "stop" (stop_gradient on the target);
  rollout_scale  "none" (the proposal) or "variance" (L^d divided by the targets' variance,
                 stop-gradient, so shrinking the latents no longer lowers it).
L^d alone is minimised by collapsing every latent to a constant; the decoder terms resist that.
This script measures, per combination (mean and range over seeds), on held-out trajectories
from x(t_0) only: the scale-free latent rollout error `latent_err_rel` (rollout error over the
latents' variance; a collapsed latent cannot score well on it), the decoded object-mask IoU and
the encoder's latent spread `latent_std` (from the trainer's validation), at the end of the
training windows' horizon.

    python experiments/rollout_target.py --out OUT [--size cpu|gpu] [--seeds 2] [--steps N]

`cpu` (default) is the quick preset's model and data (32x32, 300 steps): minutes on 2 cores,
small models, so read it as a direction, not a result. `gpu` uses the experiment's preset
(experiments/residual_vs_blackbox.py). Writes OUT/rollout_target.md and OUT/rollout_target.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root
sys.path.insert(0, str(Path(__file__).resolve().parent))  # residual_vs_blackbox

VARIANTS = (("grad", "none"), ("stop", "none"), ("grad", "variance"), ("stop", "variance"))


def base_config(size: str, steps: int | None):
    """The shared Config (the variants change ModelConfig.rollout_target / rollout_scale)."""
    from residual_vs_blackbox import experiment_config, with_steps

    from contactjax.config import preset

    if size == "gpu":
        return experiment_config("gpu", steps)
    # The quick preset since moved to contact_grad="stop"; this ablation ran with the proposal's.
    cfg = with_steps(preset("quick"), steps)
    return cfg.replace(model=dataclasses.replace(cfg.model, contact_grad="full"))


def last_validation(run_dir: Path) -> dict[str, float]:
    """The trainer's last held-out validation record of a run."""
    from contactjax.train.metrics_log import read_metrics

    evals = read_metrics(run_dir / "metrics.jsonl", kind="eval")
    if not evals:
        raise RuntimeError(f"{run_dir}: no validation record in metrics.jsonl")
    return evals[-1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--size", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")

    import jax
    import numpy as np

    from contactjax.config import EvalConfig
    from contactjax.eval.evaluate import evaluate_runs
    from contactjax.eval.results import Variant
    from contactjax.train.sweep import parse_sweep, sweep_configs
    from contactjax.train.trainer import make_pools, train_sweep

    base = base_config(args.size, args.steps)
    horizon = base.data.H * base.data.stride * base.sim.frame_dt  # the training horizon
    ecfg = EvalConfig(horizon_s=horizon, n_traj=32 if args.size == "cpu" else 64,
                      starts_per_traj=2, batch_size=16 if args.size == "cpu" else 64,
                      baselines=(), probe=False, hard_gate=False, ood=None, video=False)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pools = make_pools(base)
    spec = parse_sweep([f"seeds={args.seeds}"], base_seed=0)
    rows = []
    for target, scale in VARIANTS:
        name = f"target-{target}_scale-{scale}"
        cfg = base.replace(model=dataclasses.replace(base.model, rollout_target=target,
                                                     rollout_scale=scale))
        t = time.perf_counter()
        res = train_sweep(sweep_configs(cfg, spec), args.out / "runs" / name, pools=pools,
                          progress=not args.no_progress)
        train_s = time.perf_counter() - t
        if any(r.status != "finished" for r in res.results):
            print(f"{name}: {[r.message for r in res.results]}", flush=True)
            return 3
        ev = evaluate_runs([args.out / "runs" / name], ecfg, args.out / "reports" / name,
                           progress=False)
        per_seed = []
        for r, run in zip(res.results, ev["runs"], strict=True):
            ph = run.row("in_distribution", Variant("residual")).per_horizon
            val = last_validation(Path(r.run_dir))
            per_seed.append({"latent_err_rel": ph["latent_err_rel"][-1],
                             "latent_err": ph["latent_err"][-1], "iou_e": ph["iou_e"][-1],
                             "iou_m": ph["iou_m"][-1], "latent_std": val["latent_std"],
                             "val_dynamics": val["dynamics"], "val_mask_e": val["mask_e"]})
        agg = {k: [float(np.mean([s[k] for s in per_seed])),
                   float(np.min([s[k] for s in per_seed])),
                   float(np.max([s[k] for s in per_seed]))] for k in per_seed[0]}
        rows.append({"variant": name, "rollout_target": target, "rollout_scale": scale,
                     "train_s": train_s, "per_seed": per_seed, "mean_min_max": agg})
        print(f"{name}: " + ", ".join(f"{k} {v[0]:.4g}" for k, v in agg.items()), flush=True)
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()})"
    record = {"device": device, "jax": jax.__version__, "size": args.size, "seeds": args.seeds,
              "steps": base.train.steps, "horizon_s": horizon, "rows": rows,
              "total_s": time.perf_counter() - t0, "config": json.loads(base.to_json())}
    (args.out / "rollout_target.json").write_text(json.dumps(record, indent=1))
    cols = ("latent_err_rel", "iou_e", "iou_m", "latent_std", "latent_err")
    lines = [f"# Rollout-target ablation ({device}, jax {jax.__version__}, {args.size} size, "
             f"{base.train.steps} steps, {args.seeds} seeds)", "",
             f"Held-out windows from x(t_0) only; values at {horizon:.2f} s (the training "
             "horizon); mean [min, max] over seeds. latent_std: the trainer's last validation.",
             "", "| rollout_target | rollout_scale | " + " | ".join(cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for r in rows:
        cells = [f"{r['mean_min_max'][c][0]:.3g} [{r['mean_min_max'][c][1]:.3g}, "
                 f"{r['mean_min_max'][c][2]:.3g}]" for c in cols]
        lines.append(f"| {r['rollout_target']} | {r['rollout_scale']} | " + " | ".join(cells)
                     + " |")
    (args.out / "rollout_target.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
