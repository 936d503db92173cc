"""The proposal's comparison (section IV-E): gated residual latent dynamics vs a black-box MLP.

One command trains every run and writes the report:

    python experiments/residual_vs_blackbox.py --out OUT              # the GPU experiment
    python experiments/residual_vs_blackbox.py --out OUT --size smoke # minutes on a 2-core CPU

What it does, in one process:
  1. simulates and renders the training and held-out pools once, on the default device
     (`train.trainer.make_pools`), shared by every run;
  2. trains `--seeds` seeds of the gated residual model (eq. 11) as ONE sweep program, then the
     same seeds of the parameter-matched black box (eq. 17 with an MLP f) as a second sweep
     (the model kind changes the compiled program, so it cannot share the first sweep);
  3. evaluates all runs (`contactjax.eval.evaluate_runs`): latent rollout error (eq. 19),
     decoded mask / flow errors and contact scores vs horizon up to `--horizon` seconds from
     x(t_0) only, hard gating, the linear pose probe in cm / degrees, persistence (hold) and
     DMDc / eDMDc / SINDYc fitted in each run's latent space, in distribution and out of
     distribution;
  4. writes OUT/report/{report.md, results.json, plots/, videos/}, OUT/experiment.json (the
     configs and wall-clock time of every stage) and prints the targets table.

Presets (`experiment_config`): "gpu" sized for one 10-minute call on one GPU (training ~3.5 min
predicted from measured step times; the whole run not yet measured: see experiments/RESULTS.md),
and "smoke", a tiny end-to-end check for a CPU.
Windows use stride 2 (one window interval = 2 frames = 50 ms), training windows span
H = 20 intervals (1 s) and the evaluation rolls out 40 intervals (2 s of simulated time).
The decoder costs ~8x the encoder per window time (both latents, upsampling to 64 x 64), so the
reconstruction terms are taken at every 4th window time (`ModelConfig.recon_every`); the encoder
still sees every time (L^d needs all of x(t_1..t_H)).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactjax.config import (  # noqa: E402
    Config,
    DataConfig,
    ModelConfig,
    ODEConfig,
    RenderConfig,
    TrainConfig,
    with_overrides,
)

SIZES = ("gpu", "smoke")


def experiment_config(size: str = "gpu", steps: int | None = None) -> Config:
    """The shared Config of every run (kind and seed are set per sweep).

    Raises:
      ValueError: an unknown size.
    """
    if size == "gpu":
        cfg = Config(
            data=DataConfig(n_traj=1024, n_frames=60, K=3, H=20, stride=2, batch_size=64,
                            shard_traj=256, eval_traj=64, seed=0),
            render=RenderConfig(width=64, height=64, chunk=8192),
            model=ModelConfig(latent_dim=16, enc_channels=(32, 64, 128),
                              dec_channels=(128, 64, 32), mlp_width=128, mlp_depth=2,
                              classifier_width=128, recon_every=4),
            ode=ODEConfig(method="dopri5", rtol=1e-4, atol=1e-5, max_steps=512),
            train=TrainConfig(steps=1000, lr=1e-3, warmup_steps=100, steps_per_call=100,
                              eval_every=500, checkpoint_every=500, eval_batches=2),
        )
    elif size == "smoke":
        cfg = Config(
            data=DataConfig(n_traj=8, n_frames=20, K=3, H=4, stride=2, batch_size=4,
                            shard_traj=4, eval_traj=4, seed=0),
            render=RenderConfig(width=32, height=32, chunk=256),
            model=ModelConfig(latent_dim=4, enc_channels=(8, 16), dec_channels=(16, 8),
                              mlp_width=16, mlp_depth=1, classifier_width=16),
            ode=ODEConfig(method="rk4", rk4_substeps=1, max_steps=256),
            train=TrainConfig(steps=20, warmup_steps=2, steps_per_call=10, eval_every=10,
                              checkpoint_every=20, eval_batches=1),
        )
    else:
        raise ValueError(f"size={size!r} is unknown; expected one of {SIZES}")
    return with_steps(cfg, steps)


def with_steps(cfg: Config, steps: int | None) -> Config:
    """`cfg` trained for `steps` steps (None: unchanged), its cadences and warm-up capped."""
    if steps is None:
        return cfg
    return cfg.replace(train=dataclasses.replace(
        cfg.train, steps=steps, eval_every=min(cfg.train.eval_every, steps),
        checkpoint_every=min(cfg.train.checkpoint_every, steps),
        warmup_steps=min(cfg.train.warmup_steps, max(steps - 1, 0))))


def eval_config(size: str, horizon_s: float):
    """What the evaluation measures for each size."""
    from contactjax.config import EvalConfig

    if size == "gpu":
        return EvalConfig(horizon_s=horizon_s, n_traj=64, starts_per_traj=2, batch_size=64,
                          fit_traj=256, fit_starts=4)
    return EvalConfig(horizon_s=horizon_s, n_traj=4, starts_per_traj=1, batch_size=4,
                      fit_traj=4, fit_starts=2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--size", choices=SIZES, default="gpu", help="preset (default gpu)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per model (default 3)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: preset)")
    p.add_argument("--horizon", type=float, default=None,
                   help="evaluation horizon in seconds (default: 2.0 gpu, 0.4 smoke)")
    p.add_argument("--skip-train", action="store_true",
                   help="evaluate existing OUT/runs/* only (e.g. after a crash in evaluation)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a config field of both models, e.g. model.rollout_target=stop "
                        "or train.loss_weights.contact=5 (repeatable)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")

    import jax

    from contactjax.eval.evaluate import evaluate_runs
    from contactjax.train.signals import StopFlag, graceful_signals
    from contactjax.train.sweep import parse_sweep, sweep_configs
    from contactjax.train.trainer import make_pools, train_sweep

    horizon = args.horizon if args.horizon is not None else (2.0 if args.size == "gpu" else 0.4)
    try:
        base = with_overrides(experiment_config(args.size, args.steps), args.overrides)
    except ValueError as e:
        p.error(str(e))
    ecfg = eval_config(args.size, horizon)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()})"
    print(f"device: {device} | jax {jax.__version__}", flush=True)
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    kinds = ("residual", "blackbox")
    if not args.skip_train:
        # One stop flag for the whole training phase: SIGINT/SIGTERM (e.g. `timeout`) ends the
        # current sweep at its next call with a checkpoint, and the script exits instead of
        # starting the next sweep; the same command resumes every run where it stopped.
        stop = StopFlag()
        with graceful_signals(stop):
            t = time.perf_counter()
            pools = make_pools(base)
            jax.block_until_ready(pools[0].mask_m)
            times["simulate_render_pools_s"] = time.perf_counter() - t
            print(f"pools: {times['simulate_render_pools_s']:.1f} s", flush=True)
            spec = parse_sweep([f"seeds={args.seeds}"], base_seed=0)
            for kind in kinds:
                cfg = base.replace(model=dataclasses.replace(base.model, kind=kind))
                t = time.perf_counter()
                res = train_sweep(sweep_configs(cfg, spec), out / "runs" / kind, pools=pools,
                                  progress=not args.no_progress, stop=stop)
                times[f"train_{kind}_s"] = time.perf_counter() - t
                status = [r.status for r in res.results]
                print(f"trained {kind} x {args.seeds}: {times[f'train_{kind}_s']:.1f} s, "
                      f"{status}", flush=True)
                if stop:
                    print("interrupted: checkpoints written; run the same command again to "
                          "resume training and evaluate", flush=True)
                    return 3
        del pools
    t = time.perf_counter()
    meta = {"experiment": f"experiments/residual_vs_blackbox.py --size {args.size}",
            "seeds per model": args.seeds, "training steps": base.train.steps}
    if args.overrides:
        meta["config overrides"] = ", ".join(args.overrides)
    paths = evaluate_runs([out / "runs" / k for k in kinds], ecfg, out / "report",
                          progress=not args.no_progress, meta=meta)
    times["evaluate_s"] = time.perf_counter() - t
    times["total_s"] = time.perf_counter() - t_all
    record = {"device": device, "jax": jax.__version__, "size": args.size, "seeds": args.seeds,
              "overrides": args.overrides, "times": times, "config": json.loads(base.to_json()),
              "eval_config": dataclasses.asdict(ecfg)}
    (out / "experiment.json").write_text(json.dumps(record, indent=1, default=str))
    targets = json.loads(Path(paths["json"]).read_text())["targets"]
    print("\n| stage | seconds |\n|---|---|")
    for k, v in times.items():
        print(f"| {k} | {v:.1f} |")
    print("\n| target | measured | status |\n|---|---|---|")
    for row in targets:
        print(f"| {row['target']} | {row['measured']} | {row['status']} |")
    print(f"\nreport: {paths['report']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
