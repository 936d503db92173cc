"""Closed-loop control: planning latency per replanning step and episodes/s, learned vs MJX.

Question: how long does one replanning step take at batch 1 (an episode's control rate: the
goals are >= 50 Hz on one H100 with the chosen CEM settings, and >= 20 Hz on the 2-core CPU
with the settings tuned for the cpu models) and how many closed-loop episodes per second run
at batch >= 64, for each planner (cem, mppi, grad, cem_grad), with a learned latent model and,
in the same run, with MJX itself as the planner's model (the oracle) with the same planner
settings? The ratio is the speed-up the latent model buys (goal: >= 10x). MJX runs the
sampling planners only: its constraint solver loop has no reverse-mode gradient.

A replanning step is `closed_loop.plan_step` for the batch: encoding the last K frames, the
planner (every CEM / MPPI iteration one batched latent rollout of all samples), the shifted
warm start and the decoded one-step prediction; the oracle's step runs the same planner on
MJX frames. Episodes/s times `run_episodes` (planning and the environment: MJX physics and
the renderer) on the push task for `episode_frames` frames each (no early stop at success),
compile excluded (a first call with the same shapes compiles).

Sizes: `small` (the CPU) plans with the shipped `cpu-residual` model and the planner tuned on
its latents (control.closed_loop.LATENT_PLANNER: one RK4 step per planned action), MJX with the
same planner; `full` (the GPU) with a fresh `init_model` of the paper preset and the
PlannerConfig defaults (`--run RUN` loads a trained model instead: its weights change the
adaptive solver's step counts, not the work per step, so say which was measured).

    python benchmarks/bench_control.py [--size small|full] [--out FILE] [--device auto|cpu|gpu]
                                       [--run RUN] [--planners cem,mppi] [--ode model,rk4]
                                       [--no-oracle]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np

from benchmarks import _common as C

SIZES = {
    # the CPU: the shipped cpu-residual model with the planner tuned on its latents
    # (closed_loop.LATENT_PLANNER), MJX with the same planner
    "small": {"preset": None, "run": "cpu-residual", "batch": 4, "episode_frames": 12,
              "repeats": 3, "planner": "latent"},
    "full": {"preset": "paper", "run": None, "batch": 64, "episode_frames": 24, "repeats": 20,
             "planner": {}},  # the PlannerConfig defaults: the chosen settings
}
PLANNER_KINDS = ("cem", "mppi", "grad", "cem_grad")


def _device(name: str):
    if name == "auto":
        return jax.devices()[0]
    try:
        return jax.devices(name)[0]
    except RuntimeError as e:
        raise ValueError(f"--device {name}: no such JAX device ({e})") from e


def _latency(ctrl, env, model, episodes, repeats: int) -> dict[str, float]:
    """Compile time and median wall time of one replanning step for the given episodes."""
    from contactjax.control import closed_loop
    from contactjax.control import env as envlib

    state, _ = envlib.reset_to(env, episodes.start)
    cs = closed_loop.init_controller(ctrl, env, model, episodes, jax.random.key(0))
    t0 = time.perf_counter()
    C.block(closed_loop.plan_step(ctrl, env, model, state, cs))
    compile_s = time.perf_counter() - t0
    t = C.time_fn(lambda: C.block(closed_loop.plan_step(ctrl, env, model, state, cs)),
                  repeats=repeats, warmup=1)
    return {"compile_s": compile_s, "ms": 1e3 * t["median_s"]}


def _throughput(ctrl, env, model, episodes) -> dict[str, float]:
    """Episodes/s of whole closed-loop episodes (a first run compiles)."""
    from contactjax.control import closed_loop

    run = lambda: closed_loop.run_episodes(env, ctrl, episodes, jax.random.key(1),  # noqa
                                           model=model, stop_early=False)
    run()
    t0 = time.perf_counter()
    out = run()
    wall = time.perf_counter() - t0
    frames = sum(r["frames"] for r in out.records)
    return {"episodes_per_s": len(out.records) / wall, "frames_per_s": frames / wall,
            "wall_s": wall}


def _rows_for(kind: str, name: str, ctrl_one, ctrl_many, env, model, eps1, eps_many,
              repeats: int, device: str) -> dict[str, Any]:
    lat = _latency(ctrl_one, env, model, eps1, repeats)
    thr = _throughput(ctrl_many, env, model, eps_many)
    return {"model": name, "planner": kind, "device": device, "latency_ms_b1": lat["ms"],
            "hz_b1": 1e3 / lat["ms"], "compile_s": lat["compile_s"],
            "batch": len(np.asarray(eps_many.index)), **thr}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.split("\n")[0])
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.add_argument("--run", default=None,
                   help="a trained model: a run directory or a shipped name (default: the "
                        "size's: small cpu-residual, full a fresh init_model)")
    p.add_argument("--planners", default=",".join(PLANNER_KINDS),
                   help="comma-separated planners (default: all)")
    p.add_argument("--no-oracle", action="store_true", help="skip the MJX rows")
    p.add_argument("--ode", default=None,
                   help="comma-separated latent solvers while planning: model (its own "
                        "ODEConfig) and/or rk4 (PlannerConfig.ode; default: the size's "
                        "planner's)")
    args = p.parse_args(argv)
    size = C.resolve_size(args.size)
    sz = SIZES[size]
    kinds = [k.strip() for k in args.planners.split(",") if k.strip()]
    if not kinds or any(k not in PLANNER_KINDS for k in kinds):
        p.error(f"--planners: expected names from {list(PLANNER_KINDS)}, got {args.planners!r}")
    ode_default = "rk4" if sz["planner"] == "latent" else sz["planner"].get("ode", "model")
    odes = [o.strip() for o in (args.ode or ode_default).split(",") if o.strip()]
    if not odes or any(o not in ("model", "rk4") for o in odes):
        p.error(f"--ode: expected names from ['model', 'rk4'], got {args.ode!r}")
    dev = _device(args.device)

    import dataclasses

    import contactjax as cj
    from contactjax.config import PlannerConfig, TaskConfig
    from contactjax.control import closed_loop, tasks
    from contactjax.control import env as envlib
    from contactjax.model import api

    run = args.run or sz["run"]
    with jax.default_device(dev):
        cfg = (cj.Config.load(api.run_directory(run) / api.CONFIG_FILE) if run
               else cj.preset(sz["preset"]))
        model = cj.load(run) if run else cj.init_model(jax.random.key(0), cfg)
        env = envlib.make_env(cfg)
        task = TaskConfig(name="push", episodes=sz["batch"], time_limit_frames=sz[
            "episode_frames"], goal_frames=20, candidates=2)
        eps_many = tasks.evaluation_set(env, task)
        eps1 = tasks.take(eps_many, np.arange(1))
        base = (closed_loop.LATENT_PLANNER if sz["planner"] == "latent"
                else PlannerConfig(**sz["planner"]))
        rows = []
        for kind in kinds:
            runs = [("latent", f"learned ({cfg.model.kind}, ode {o})", o) for o in odes]
            if not args.no_oracle and kind not in closed_loop.GRADIENT_PLANNERS:
                runs.append(("oracle", "MJX (oracle)", "model"))
            for ctrl_kind, name, ode in runs:
                planner = dataclasses.replace(base, kind=kind,
                                              ode=ode if ctrl_kind == "latent" else "model")
                ctrl = closed_loop.Controller(kind=ctrl_kind, task=task, planner=planner)
                rows.append(_rows_for(kind, name, ctrl, ctrl, env,
                                      model if ctrl_kind == "latent" else None, eps1, eps_many,
                                      sz["repeats"], dev.device_kind))
        for r in rows:
            mjx_row = next((q for q in rows if q["planner"] == r["planner"]
                            and q["model"].startswith("MJX")), None)
            if mjx_row is not None and r is not mjx_row:
                r["speedup_vs_mjx_b1"] = mjx_row["latency_ms_b1"] / r["latency_ms_b1"]
                r["speedup_vs_mjx_eps"] = r["episodes_per_s"] / mjx_row["episodes_per_s"]
    pl = dataclasses.asdict(base)
    notes = [
        f"planner settings: horizon {pl['horizon']} x {pl['action_repeat']} frames, samples "
        f"{pl['samples']}, elites {pl['elites']}, iterations {pl['iterations']}, gradient "
        f"steps {pl['grad_iterations']}; frame interval {cfg.sim.frame_dt * 1e3:.0f} ms",
        f"model: {'trained, ' + str(run) if run else 'fresh init_model'} of the "
        f"{sz['preset'] if not run else 'run'} config, {cfg.render.width}x"
        f"{cfg.render.height} frames, latent_dim {cfg.model.latent_dim}, ODE "
        f"{cfg.ode.method}",
        f"episodes/s: push task, {sz['episode_frames']} frames per episode, batch "
        f"{sz['batch']}",
        "no MJX rows for grad / cem_grad: MJX's constraint solver is a lax.while_loop, which "
        "JAX cannot differentiate in reverse mode",
    ]
    return C.report("control", rows, args.out, notes=notes,
                    columns=["model", "planner", "device", "latency_ms_b1", "hz_b1",
                             "speedup_vs_mjx_b1", "batch", "episodes_per_s",
                             "speedup_vs_mjx_eps", "frames_per_s", "compile_s"])


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"  total {time.perf_counter() - t0:.1f}s")
