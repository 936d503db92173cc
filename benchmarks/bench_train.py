"""Training throughput: windows/s, step time and compile time of the fused train call.

Rows (one per model kind, plus a vmapped sweep): the jitted `lax.scan` of `steps_per_call`
train steps that `contactjax.train` runs (encode K frames at every window time, decode masks and
flows, contact classifier, latent ODE rollout with adjoint gradients, AdamW), on a synthetic
on-device pool with the preset's shapes (moving squares rendered in jnp: the throughput depends
on the shapes and on the ODE's step count, not on the pixels; MuJoCo is not needed).

Columns: trace_s and compile_s (lower / compile, apart), step_ms (median over timed calls, per
step), windows_per_s (runs x batch / step time), ode_steps (the latent solver's attempted steps
per rollout in the timed calls: it grows as the dynamics are learnt, so later training is
slower), train_min (projected wall time of TrainConfig.steps: compile + steps x step time),
hlo_ops / hlo_ode_ops / hlo_dots (ops of the compiled program executed per step, in all and in
the latent ODE, and its dots and convolutions, `benchmarks/_hlo.py`: loops counted as run, the
adaptive solver's data-dependent loops at ode_steps iterations, the fixed solve's adaptive
fallback as not taken; on a GPU an op is about one
kernel, so this is the kernels-per-step count that needs no GPU, though XLA:CPU fuses
differently). A table of the HLO ops per part of the step follows (the `jax.named_scope`s of
contactjax.model, nn.optim and data: encoder, decoder, classifier, ode, optimizer, data, each
forward or backward; "other" is the rest).
`--profile DIR` then traces PROFILE_CALLS calls of each single-run row (`benchmarks/_profile.py`)
and adds per train step the summed kernel time and the device's busy time, the kernels and
kernel time per part beside the HLO ops, with the idle time (step_ms - busy_ms: launches and
host synchronisation), and prints the kernels and XLA instructions that take the most (the
compiled HLO is written beside the trace).

    python benchmarks/bench_train.py [--size small|full] [--out FILE] [--device auto|cpu|gpu]
        [--steps-per-call N] [--repeats N] [--batch-size B] [--H H] [--hw PIXELS]
        [--sweep-runs R] [--sweep-batching loop|vmap|both] [--models residual,blackbox]
        [--fuse auto|yes|no] [--recon-every E] [--profile DIR]

small = the cpu preset (CPU), with `--before` rows and the staged schedule's stage rows; full = the
paper preset (one GPU).

Each row also shows the previous measurement of the same model, shapes and device: prev_step_ms
and speedup (prev_step_ms / step_ms) from the newest benchmarks/results/*/train*.json whose
device and (model, runs, batch, K, H, hw, recon_every) match (`previous_rows`); `--previous
FILE` names the file instead, `--previous none` skips it.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C
from benchmarks import _hlo
from benchmarks._profile import profile_program, top_tables

COLUMNS = ["model", "runs", "sweep", "batch", "K", "H", "hw", "recon_every", "steps_per_call",
           "fused", "trace_s", "compile_s", "step_ms", "windows_per_s", "ode_steps", "hlo_ops",
           "hlo_ode_ops", "gflop", "gflops", "of_limit", "steps", "train_min"]
# small: the cpu preset's shapes, with "before" rows of the joint step as the code was before
# the cpu preset (the full-resolution decoder head) beside the preset's own options.
DEFAULTS = {"small": dict(preset="cpu", steps_per_call=5, repeats=3, sweep_runs=0, stages=True,
                          before=("model.decoder_head=upsample",)),
            "full": dict(preset="paper", steps_per_call=20, repeats=3, sweep_runs=0,
                         stages=False, before=())}
PROFILE_CALLS = 3  # traced calls per row with --profile
RESULTS_DIR = Path(__file__).resolve().parent / "results"
MATCH = ("model", "runs", "batch", "K", "H", "hw", "recon_every")  # a row's identity
BEFORE = " (before)"  # the label suffix of the rows with --before's settings


def previous_rows(rows: list[dict[str, Any]], device: str,
                  files: list[Path] | None = None) -> list[dict[str, Any] | None]:
    """For each row, the newest earlier row of the same MATCH fields on the same device.

    Args:
      rows: this run's rows; device: this run's device kind (e.g. "NVIDIA H100 80GB HBM3").
      files: bench_train JSON reports (default: benchmarks/results/*/train*.json).
    Returns:
      per row the matching earlier row with its report's "date" added, or None.
    """
    if files is None:
        files = sorted(RESULTS_DIR.glob("*/train*.json"))
    found: list[dict[str, Any] | None] = [None] * len(rows)
    for f in files:
        try:
            rep = json.loads(Path(f).read_text())
        except (OSError, ValueError):
            continue
        env = rep.get("env", {}) if isinstance(rep, dict) else {}
        if env.get("device") != device or not isinstance(rep.get("rows"), list):
            continue
        for i, row in enumerate(rows):
            for old in rep["rows"]:
                same = all(old.get(k, 1 if k == "runs" else None) == row.get(k) for k in MATCH)
                if same and old.get("step_ms") and (
                        found[i] is None or env.get("date", "") >= found[i]["date"]):
                    found[i] = {**old, "date": env.get("date", "")}
    return found


def synthetic_pool(key: Any, n_traj: int, config: Any) -> Any:
    """A Pool of moving squares with the config's shapes, made on the default device.

    The pusher square moves with ctrl[:2] (px per frame), the object square glides; masks,
    flows (px per frame), contact (squares overlap), RGB-D frames are mutually consistent.
    """
    import jax
    import jax.numpy as jnp

    from contactjax.data.shards import pool_from_record

    T, hw = config.data.n_frames, config.render.height
    k1, k2, k3, k4 = jax.random.split(key, 4)
    ctrl = jnp.clip(jax.random.uniform(k1, (n_traj, 1, 5), minval=-1, maxval=1)
                    + 0.1 * jax.random.normal(k2, (n_traj, T, 5)), -1, 1)
    start = jax.random.uniform(k3, (n_traj, 2, 2), minval=0.2 * hw, maxval=0.8 * hw)
    vel_e = jax.random.uniform(k4, (n_traj, 1, 2), minval=-0.5, maxval=0.5)
    steps = jnp.arange(T, dtype=jnp.float32)[None, :, None]
    lo, hi = 3.0, hw - 4.0
    pm = jnp.clip(start[:, None, 0] + jnp.cumsum(ctrl[..., :2], axis=1) - ctrl[:, :1, :2],
                  lo, hi)
    pe = jnp.clip(start[:, None, 1] + steps * vel_e, lo, hi)
    yy, xx = jnp.mgrid[0:hw, 0:hw]

    def square(p):
        return ((jnp.abs(xx - p[..., 0, None, None]) <= 2.5)
                & (jnp.abs(yy - p[..., 1, None, None]) <= 2.5)).astype(jnp.uint8)

    mask_m, mask_e = square(pm), square(pe)
    vm = jnp.diff(pm, axis=1, append=pm[:, -1:])
    ve = jnp.diff(pe, axis=1, append=pe[:, -1:])
    flow = lambda m, v: (m[..., None] * v[:, :, None, None, :]).astype(jnp.float16)
    rgb = jnp.full((n_traj, T, hw, hw, 3), 90, jnp.uint8)
    rgb = jnp.where(mask_e[..., None] > 0, jnp.array([40, 60, 220], jnp.uint8), rgb)
    rgb = jnp.where(mask_m[..., None] > 0, jnp.array([220, 50, 40], jnp.uint8), rgb)
    rec = {"rgb": rgb, "depth": jnp.where((mask_m | mask_e) > 0, 0.7, 0.8).astype(jnp.float16),
           "mask_m": mask_m, "mask_e": mask_e, "flow_m": flow(mask_m, vm),
           "flow_e": flow(mask_e, ve),
           "contact": (jnp.max(jnp.abs(pm - pe), axis=-1) < 5.0).astype(jnp.uint8),
           "ctrl": ctrl.astype(jnp.float32), "status": jnp.zeros((n_traj,), jnp.int32),
           "visible": jnp.ones((n_traj, T), jnp.uint8)}
    return pool_from_record(rec, config.render.channels, config.sim.frame_dt)


def measure(config: Any, kind: str, steps_per_call: int, repeats: int, runs: int = 1,
            n_traj: int = 64, fuse: bool | None = None,
            sweep_vmap: bool = False, profile: Path | None = None,
            label: str | None = None) -> dict[str, Any]:
    """Compile and time the (joint, eq. 20) train call of `config` with the model `kind`.

    fuse: one lax.scan of steps_per_call steps per program (default: program.fuse_default(),
    i.e. on accelerators), else a one-step program run steps_per_call times (as the trainer).
    sweep_vmap: a sweep's runs vmapped into one program (True) or one single-run program called
    run after run (False, the trainer's default on one device).
    profile: trace directory root (single runs only): adds "profile", "kernel_ms", "busy_ms".
    label: the row's "model" column (default: kind).
    """
    import jax

    from contactjax.train import trainer

    cfg = config.replace(model=dataclasses.replace(config.model, kind=kind))
    pool = jax.block_until_ready(synthetic_pool(jax.random.PRNGKey(7), n_traj, cfg))
    row = measure_task(trainer.model_task(cfg), cfg, pool, steps_per_call, repeats, runs, fuse,
                       sweep_vmap, profile, label or kind)
    row.update({"K": cfg.data.K, "H": cfg.data.H, "hw": cfg.render.height,
                "recon_every": cfg.model.recon_every})
    return row


def stage_rows(config: Any, steps_per_call: int, repeats: int, n_traj: int = 64,
               fuse: bool | None = None, profile: Path | None = None) -> list[dict[str, Any]]:
    """The staged schedule's own steps (contactjax/train/staged.py) at `config`'s shapes: the
    autoencoder stage's (windows of H = 1, ae_batch_size) and the latent-dynamics stage's
    (dyn_batch_size windows of cached latents, here the latents of a fresh encoder)."""
    import jax

    from contactjax.model import model
    from contactjax.train import staged

    pool = jax.block_until_ready(synthetic_pool(jax.random.PRNGKey(7), n_traj, config))
    ae_cfg = staged.autoencoder_config(config)
    rows = [measure_task(staged.autoencoder_task(ae_cfg), ae_cfg, pool, steps_per_call,
                         repeats, fuse=fuse, profile=profile, label="stage 1: autoencoder")]
    dyn_cfg = staged.dynamics_config(config)
    params = model.init_params(jax.random.PRNGKey(0), model.ModelSpec.from_config(config))
    lat = jax.block_until_ready(staged.cache_latents(params, config, (pool, pool))[0])
    clf = params["dynamics"]["classifier"]
    rows.append(measure_task(staged.dynamics_task(dyn_cfg, clf), dyn_cfg, lat, steps_per_call,
                             repeats, fuse=fuse, profile=profile,
                             label=f"stage 2: {config.model.kind} latent dynamics"))
    for r, c in zip(rows, (ae_cfg, dyn_cfg), strict=True):
        r.update({"K": c.data.K, "H": c.data.H, "hw": c.render.height,
                  "recon_every": c.model.recon_every})
    return rows


def measure_task(task: Any, cfg: Any, data: Any, steps_per_call: int, repeats: int,
                 runs: int = 1, fuse: bool | None = None, sweep_vmap: bool = False,
                 profile: Path | None = None, label: str = "") -> dict[str, Any]:
    """Compile and time the train call of any `train.step.Task` on on-device `data`."""
    import jax
    import jax.numpy as jnp

    from contactjax.train import step as program
    from contactjax.train import trainer

    opt = trainer.make_optimizer(cfg.train)
    sweep = runs > 1
    cfgs = [cfg.replace(train=dataclasses.replace(cfg.train, lr=cfg.train.lr * 0.5 ** i,
                                                  seed=i)) for i in range(runs)]
    state = trainer.fresh_state(task, opt, cfgs, sweep)
    fuse = program.fuse_default() if fuse is None else fuse
    inner = steps_per_call if fuse else 1
    call = program.make_call(task, opt, inner)
    looped = sweep and not sweep_vmap
    if sweep and sweep_vmap:
        call = program.vmap_runs(call)
    total = jnp.asarray(max(cfg.train.steps, 1 << 20), jnp.int32)  # every timed step active
    jitted = jax.jit(call, donate_argnums=(0,))
    t0 = time.perf_counter()
    lowered = jitted.lower(program.index_run(state, 0) if looped else state, data, None, total)
    trace_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    gflop = _gflop(compiled) / inner
    try:
        module = _hlo.parse_hlo(compiled.as_text())
    except Exception:  # noqa: BLE001 - not every backend gives HLO text
        module = None
    if looped:  # as the trainer: one single-run program called for each run
        compiled = program.loop_runs(compiled, runs)
    state, m = compiled(state, data, None, total)  # warm-up call
    C.block(m)
    times, ode = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps_per_call // inner):
            state, m = compiled(state, data, None, total)
        m = jax.device_get(m)
        times.append(time.perf_counter() - t0)
        ode.append(float(jnp.mean(m["ode_steps"])) if "ode_steps" in m else 0.0)
    step_s = statistics.median(times) / steps_per_call
    prof = {}
    if profile is not None and runs == 1:
        def run():
            nonlocal state
            state, out = compiled(state, data, None, total)
            C.block(out)

        summary = profile_program(run, compiled, profile, label, PROFILE_CALLS,
                                  steps_per_call=inner)
        prof = {"profile": summary, "kernel_ms": summary.get("kernel_ms"),
                "busy_ms": summary.get("busy_ms")}
    return {**hlo_counts(module, statistics.median(ode), inner),
            "model": label, "runs": runs, "batch": task.batch_size,
            "steps_per_call": steps_per_call, "fused": fuse,
            "sweep": ("vmap" if sweep_vmap else "loop") if sweep else "-",
            "trace_s": trace_s,
            "compile_s": compile_s, "step_ms": 1e3 * step_s,
            "windows_per_s": runs * task.batch_size / step_s,
            "ode_steps": statistics.median(ode), "gflop": gflop,
            "gflops": gflop * runs / step_s if gflop == gflop else float("nan"),
            "steps": cfg.train.steps,
            "train_min": (trace_s + compile_s + cfg.train.steps * step_s) / 60.0,
            "peak_mem_gb": (C.peak_memory_bytes() or 0) / 2**30 or None, **prof}


def _gflop(compiled: Any) -> float:
    """XLA's flop estimate of a compiled program (GFLOP; NaN where the backend gives none).
    It counts a while loop's body once, so a program with loops (the adaptive ODE) is
    underestimated: read gflops as a lower bound there."""
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return float("nan")
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan"))) / 1e9


def matmul_limit(n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of an n^3 float32 matmul under jit: this machine's practical limit, measured in
    the same run as the steps it is compared with."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    r = C.time_fn(lambda: C.block(f(a)), repeats=repeats, warmup=1)
    return 2 * n ** 3 / r["median_s"] / 1e9


def hlo_counts(module: Any, ode_steps: float, steps_per_program: int) -> dict[str, Any]:
    """Per train step: the program's executed HLO ops, its ODE's, its dots ("hlo_*") and the
    ops per part ("hlo_parts"); the adaptive solver's loops run ode_steps times, a conditional
    its cheapest branch (the fixed solve's fallback is not taken). {} without HLO text."""
    if module is None:
        return {}
    c = _hlo.op_counts(module, unknown_trip=ode_steps, branch="min")
    per = {k: v / steps_per_program for k, v in c["by_part"].items()}
    return {"hlo_ops": c["ops"] / steps_per_program, "hlo_dots": c["dots"] / steps_per_program,
            "hlo_ode_ops": sum(v for k, v in per.items() if k.startswith("ode/")),
            "hlo_unknown_loops": c["unknown_loops"], "hlo_parts": per}


def part_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One line per (row, part): HLO ops per step and, with a profile, kernels, kernel ms and
    share per step; a profiled row adds its idle time (step_ms - busy_ms)."""
    out = []
    for r in rows:
        if "hlo_parts" not in r or r["runs"] > 1:
            continue
        traced = {p["part"]: p for p in r.get("profile", {}).get("parts", [])}
        for part in sorted(set(r["hlo_parts"]) | set(traced)):
            k = traced.get(part, {})
            out.append({"model": r["model"], "part": part, "hlo_ops": r["hlo_parts"].get(part),
                        "kernels": k.get("kernels"), "ms": k.get("ms"), "share": k.get("share")})
        if r.get("busy_ms") is not None:
            out.append({"model": r["model"], "part": "idle (step - busy)", "hlo_ops": None,
                        "kernels": None, "ms": r["step_ms"] - r["busy_ms"], "share": None})
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto")
    p.add_argument("--steps-per-call", type=int, default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="override DataConfig.batch_size")
    p.add_argument("--H", type=int, default=None, help="override DataConfig.H")
    p.add_argument("--stride", type=int, default=None, help="override DataConfig.stride")
    p.add_argument("--experiment", action="store_true",
                   help="start from experiments/residual_vs_blackbox.py's gpu config instead of "
                        "the size's preset (the shapes that experiment trains)")
    p.add_argument("--hw", type=int, default=None, help="override the image size (square)")
    p.add_argument("--recon-every", type=int, default=None,
                   help="override ModelConfig.recon_every (decode every e-th window time)")
    p.add_argument("--sweep-runs", type=int, default=None,
                   help="also time a vmapped sweep of this many residual runs (0: none)")
    p.add_argument("--models", default="residual,blackbox")
    p.add_argument("--sweep-batching", choices=("loop", "vmap", "both"), default="loop",
                   help="a sweep's runs called one after another (the trainer's default on one "
                        "device) or vmapped into one program")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="set a config field (repeatable), e.g. --set ode.method=bosh3")
    p.add_argument("--fuse", choices=("auto", "yes", "no"), default="auto",
                   help="steps of a call in one lax.scan (auto: on accelerators only)")
    p.add_argument("--previous", default=None, metavar="FILE|none",
                   help="an earlier bench_train JSON to compare with (default: the newest "
                        "matching one under benchmarks/results/; none: no comparison)")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help=f"trace {PROFILE_CALLS} calls of each single-run row into DIR and add "
                        "per-step kernel (GPU) or XLA thunk (CPU) times")
    p.add_argument("--before", dest="before", action="append", default=None,
                   metavar="PATH=VALUE",
                   help="settings of the code before a change (repeatable): each model's "
                        "joint row is also measured with them, in the same run (default for "
                        "small: model.decoder_head=upsample; 'none': no such rows)")
    p.add_argument("--stages", choices=("auto", "yes", "no"), default="auto",
                   help="also time the staged schedule's autoencoder and latent-dynamics "
                        "steps (auto: for small)")
    p.add_argument("--no-limit", action="store_true",
                   help="skip the large matmul that measures this machine's GFLOP/s limit")
    args = p.parse_args(argv)
    import jax

    if args.device != "auto":
        jax.config.update("jax_platforms", args.device if args.device == "cpu" else "cuda")
    from contactjax.config import preset, with_overrides

    size = C.resolve_size(args.size)
    dflt = DEFAULTS[size]
    if args.experiment:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
        from residual_vs_blackbox import experiment_config

        cfg = experiment_config("gpu")
    else:
        cfg = preset(dflt["preset"])
    data_changes = {k: v for k, v in (("batch_size", args.batch_size), ("H", args.H),
                                      ("stride", args.stride)) if v is not None}
    if data_changes:
        data = dataclasses.replace(cfg.data, **data_changes)
        need = (data.K - 1 + data.H) * data.stride + 1
        cfg = cfg.replace(data=dataclasses.replace(data, n_frames=max(data.n_frames, need)))
    if args.recon_every is not None:
        cfg = cfg.replace(model=dataclasses.replace(cfg.model, recon_every=args.recon_every))
    if args.hw is not None:
        cfg = cfg.replace(render=dataclasses.replace(cfg.render, width=args.hw, height=args.hw))
    if args.overrides:
        cfg = with_overrides(cfg, args.overrides)
    spc = args.steps_per_call or dflt["steps_per_call"]
    repeats = args.repeats or dflt["repeats"]
    sweep_runs = dflt["sweep_runs"] if args.sweep_runs is None else args.sweep_runs
    fuse = None if args.fuse == "auto" else args.fuse == "yes"
    before = dflt["before"] if args.before is None else tuple(
        b for b in args.before if b != "none")
    rows = []
    for kind in args.models.split(","):
        if before:
            rows.append(measure(with_overrides(cfg, before), kind, spc, repeats, fuse=fuse,
                                profile=args.profile, label=kind + BEFORE))
            print(C.table(rows[-1:], COLUMNS), flush=True)
        rows.append(measure(cfg, kind, spc, repeats, fuse=fuse, profile=args.profile))
        print(C.table(rows[-1:], COLUMNS), flush=True)
    if args.stages == "yes" or (args.stages == "auto" and dflt["stages"]):
        for r in stage_rows(cfg, spc, repeats, fuse=fuse, profile=args.profile):
            rows.append(r)
            print(C.table(rows[-1:], COLUMNS), flush=True)
    limit = None if args.no_limit else matmul_limit()
    for r in rows:
        r["of_limit"] = r["gflops"] / limit if limit else None
    if sweep_runs > 1:
        modes = {"loop": [False], "vmap": [True], "both": [False, True]}
        for sv in modes[args.sweep_batching]:
            rows.append(measure(cfg, "residual", spc, repeats, runs=sweep_runs, fuse=fuse,
                                sweep_vmap=sv))
            print(C.table(rows[-1:], COLUMNS), flush=True)
    prev_cols = []
    if args.previous != "none":
        files = None if args.previous is None else [Path(args.previous)]
        for row, old in zip(rows, previous_rows(rows, C.env()["device"], files), strict=True):
            if old is not None:
                row["prev_step_ms"] = old["step_ms"]
                row["speedup"] = old["step_ms"] / row["step_ms"]
                row["prev_date"] = old["date"]
                prev_cols = ["prev_step_ms", "speedup", "prev_date"]
    for r in rows:  # the speed-up of each joint row over its "before" row of this run
        base = next((b for b in rows if b["model"] == r["model"] + BEFORE), None)
        if base is not None:
            r["vs_before"] = base["step_ms"] / r["step_ms"]
    shapes = "experiment gpu config" if args.experiment else f"{dflt['preset']} preset"
    prof_cols = ["kernel_ms", "busy_ms"] if args.profile is not None else []
    result = C.report(f"train: fused train calls ({shapes} shapes)", rows,
                      args.out, columns=COLUMNS + ["vs_before", "peak_mem_gb"] + prof_cols
                      + prev_cols, extra={"limit_gflops": limit},
                      notes=[
                        "synthetic pool with the preset's shapes; step_ms = median call / "
                        "steps_per_call; train_min = trace + compile + steps x step time",
                        f"gflop: XLA's estimate per step (a while loop's body counted once: a "
                        f"lower bound with the adaptive ODE); gflops = gflop / step time; "
                        f"of_limit = gflops / the {limit and round(limit, 1)} GFLOP/s of a "
                        f"2048^3 float32 matmul measured in this run",
                        *([f"'{BEFORE.strip()}' rows: {' '.join(before)}; vs_before = their "
                           f"step_ms / the row's"] if before else []),
                        "ode_steps grows as the latent dynamics are learnt: a trained model's "
                        "steps are slower than these (fresh-init) ones",
                        *([f"config overrides: {' '.join(args.overrides)}"]
                          if args.overrides else []),
                        *([f"kernel_ms / busy_ms: per train step, summed kernel time and time "
                           f"the device ran a kernel ({PROFILE_CALLS} traced calls; traces in "
                           f"{args.profile})"] if prof_cols else [])])
    parts = part_rows(rows)
    if parts:
        print("\nper part of a train step (hlo_ops: the compiled program's ops; kernels, ms: "
              "the profile's)\n" + C.table(parts))
    for table in top_tables(rows, ("model",), n=12):
        if table:
            print("\n" + C.table(table))
    return result


if __name__ == "__main__":
    main()
