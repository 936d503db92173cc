"""One training step of the 64x64 RGB-D conv autoencoder: contactjax.nn vs flax + optax.

The network is the size the model stage uses: input K=3 stacked frames x 4 channels (RGB-D)
= 12 channels at 64x64; encoder convs 32-64-128 (3x3, stride 2) each followed by GroupNorm(8)
(or nothing, `norm=none`) and ReLU; a Dense bottleneck to 2 x 16 latents (x_m, x_e); a shared
decoder applied to each latent: Dense to 8x8x128, ReLU, transposed convs 64-32 (4x4, stride 2,
norm, ReLU) and a last transposed conv to 3 channels (mask logit + 2 flow) at 64x64.
Loss: mean squared error to a fixed random target. One step = forward + backward + optimizer
update, jitted, with params and optimizer state donated.

Optimizers: ours is `adamw` with global-norm clipping, warm-up + cosine schedule, the default
decay mask and the non-finite guard; the comparison is `optax.chain(clip_by_global_norm,
adamw(warmup_cosine_decay_schedule, mask=ndim>=2))`, which has no non-finite guard (ours does
strictly more work). flax and optax are comparison-only imports; without them only our rows
are printed. Timing alternates the two in rounds (A B, B A, ...: 6 rounds at the full size);
`ratio` compares the best round medians, `ratio_rounds` is the mean of the per-round ratios with
its 95% t interval [ratio_lo, ratio_hi], the noise the comparison has to beat. `gflop`,
`hlo_mb` and `kernels` describe each compiled step (XLA's cost estimate and the number of
kernel-launching instructions), so a gap can be traced to the program; `leaves` and
`dispatch_us` (the median time until the jitted call returns, before the wait for its result)
give the host's side of a step. `--guard both` adds our optimizer without its non-finite guard
("contactjax (no guard)", `skip_nonfinite=False`) to the same rounds, to see how much of a gap
the guard's extra work explains. `--profile DIR` then traces 20 steps of each
(`benchmarks/_profile.py`, traces kept in DIR) and adds per step the summed kernel time
(`kernel_ms`), the time the device was busy (`busy_ms`) and the program's device span
(`module_ms`), with each step's top kernels and top XLA instructions in two more tables:
whether a gap is in the kernels or between them, and which instruction it is (GPU only; a CPU
trace has no device plane); each compiled program's HLO is written beside its trace. Both
networks compute the same function; the transposed convolutions are where the two libraries'
programs differ (ours: sub-pixel form, `contactjax.nn.layers.ConvTranspose2D`).

    python benchmarks/bench_nn.py [--size small|full] [--out FILE] [--norm group|none|both]
                                  [--guard on|off|both] [--profile DIR]
"""

from __future__ import annotations

import functools
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _common as C
from benchmarks._profile import profile_program, top_tables
from contactjax.eval.stats import t_interval

H = W = 64
K, C_FRAME = 3, 4
LATENT = 16
ENC = (32, 64, 128)
DEC = (64, 32)
OUT_CH = 3
LR, WD, CLIP, WARMUP, TOTAL = 1e-3, 1e-4, 1.0, 100, 10_000
SIZES = {"small": {"batch": 8, "repeats": 5, "min_time": 1.0, "rounds": 2},
         "full": {"batch": 256, "repeats": 50, "min_time": 3.0, "rounds": 6}}
PROFILE_STEPS = 20  # traced steps per row with --profile


def _loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    return jnp.mean(jnp.square(pred - target))


# ---------------------------------------------------------------------------- contactjax.nn


def ours(norm: bool, batch: int, guard: bool = True) -> tuple[Any, Any, Any]:
    """(step, params, opt_state) for our layers and optimizer (`guard`: its non-finite guard)."""
    from contactjax.nn import layers as L
    from contactjax.nn import optim as O

    def block(conv: L.Layer) -> list[L.Layer]:
        return [conv, *([L.GroupNorm(8)] if norm else []), L.Relu]

    enc = L.serial(*[layer for c in ENC for layer in block(L.Conv2D(c, 3, stride=2))],
                   L.Flatten(), L.Dense(2 * LATENT))
    dec = L.serial(L.Dense(8 * 8 * ENC[-1]), L.Relu, L.Reshape((8, 8, ENC[-1])),
                   *[layer for c in DEC for layer in block(L.ConvTranspose2D(c, 4, stride=2))],
                   L.ConvTranspose2D(OUT_CH, 4, stride=2))
    k1, k2 = jax.random.split(jax.random.key(0))
    (_, z), p_enc = enc.init(k1, (batch, H, W, K * C_FRAME))
    (_, h, w, c), p_dec = dec.init(k2, (2 * batch, LATENT))
    if z != 2 * LATENT or (h, w, c) != (H, W, OUT_CH):  # init predicts every shape
        raise RuntimeError(f"autoencoder shapes: latents {z}, output {(h, w, c)}")
    params = {"encoder": p_enc, "decoder": p_dec}

    def loss_fn(p, x, target):
        z = enc.apply(p["encoder"], x).reshape(-1, LATENT)  # [2B, 16]: x_m and x_e
        pred = dec.apply(p["decoder"], z).reshape(target.shape)
        return _loss(pred, target)

    opt = O.adamw(LR, weight_decay=WD, clip_norm=CLIP,
                  schedule=O.warmup_cosine(WARMUP, TOTAL), skip_nonfinite=guard)

    def step(p, s, x, target):
        loss, g = jax.value_and_grad(loss_fn)(p, x, target)
        p, s, _ = opt.update(g, s, p)
        return p, s, loss

    return step, params, opt.init(params)


# ---------------------------------------------------------------------------- flax + optax


def flax_optax(norm: bool, batch: int) -> tuple[Any, Any, Any]:
    """The same network in flax.linen with optax (comparison only)."""
    import flax.linen as nn
    import optax

    class Encoder(nn.Module):
        @nn.compact
        def __call__(self, x):
            for c in ENC:
                x = nn.Conv(c, (3, 3), strides=(2, 2), padding="SAME")(x)
                if norm:
                    x = nn.GroupNorm(num_groups=8, epsilon=1e-5)(x)
                x = nn.relu(x)
            return nn.Dense(2 * LATENT)(x.reshape(x.shape[0], -1))

    class Decoder(nn.Module):
        @nn.compact
        def __call__(self, z):
            h = nn.relu(nn.Dense(8 * 8 * ENC[-1])(z)).reshape(-1, 8, 8, ENC[-1])
            for c in DEC:
                h = nn.ConvTranspose(c, (4, 4), strides=(2, 2), padding="SAME")(h)
                if norm:
                    h = nn.GroupNorm(num_groups=8, epsilon=1e-5)(h)
                h = nn.relu(h)
            return nn.ConvTranspose(OUT_CH, (4, 4), strides=(2, 2), padding="SAME")(h)

    enc, dec = Encoder(), Decoder()
    k1, k2 = jax.random.split(jax.random.key(0))
    params = {"encoder": enc.init(k1, jnp.zeros((batch, H, W, K * C_FRAME)))["params"],
              "decoder": dec.init(k2, jnp.zeros((2 * batch, LATENT)))["params"]}

    def loss_fn(p, x, target):
        z = enc.apply({"params": p["encoder"]}, x).reshape(-1, LATENT)
        pred = dec.apply({"params": p["decoder"]}, z).reshape(target.shape)
        return _loss(pred, target)

    schedule = optax.warmup_cosine_decay_schedule(0.0, LR, WARMUP, TOTAL, 0.0)
    tx = optax.chain(optax.clip_by_global_norm(CLIP),
                     optax.adamw(schedule, weight_decay=WD,
                                 mask=lambda p: jax.tree_util.tree_map(lambda x: x.ndim >= 2, p)))

    def step(p, s, x, target):
        loss, g = jax.value_and_grad(loss_fn)(p, x, target)
        updates, s = tx.update(g, s, p)
        return optax.apply_updates(p, updates), s, loss

    return step, params, tx.init(params)


# ---------------------------------------------------------------------------- timing


def _cost(compiled: Any) -> dict[str, float]:
    """XLA's static cost estimate (flops, bytes accessed) of a compiled step, if available."""
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return {}
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    return dict(ca or {})


# Entry-computation instructions that launch no kernel.
_NO_KERNEL = {"parameter", "constant", "bitcast", "tuple", "get-tuple-element"}


def _kernels(compiled: Any) -> float:
    """Instructions of the compiled step's entry computation that run as kernels (fusions,
    library calls such as convolutions, copies ...): about the kernel launches of one step.
    NaN where the backend gives no HLO text."""
    try:
        lines = compiled.as_text().splitlines()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return float("nan")
    start = next((i for i, ln in enumerate(lines) if ln.startswith("ENTRY")), None)
    if start is None:
        return float("nan")
    n = 0
    for ln in lines[start + 1:]:
        if ln.startswith("}"):
            break
        m = re.search(r" = .*? ([a-z][\w\-]*)\(", ln)
        n += bool(m) and m.group(1) not in _NO_KERNEL
    return float(n)


def prepare(impl: str, build, norm: bool, batch: int) -> dict[str, Any]:
    """Builds and compiles one implementation's step; returns its runner and facts."""
    from contactjax.nn.layers import param_count

    step, params, state = build(norm, batch)
    kx, kt = jax.random.split(jax.random.key(1))
    x = jax.random.uniform(kx, (batch, H, W, K * C_FRAME))
    target = jax.random.normal(kt, (batch, 2, H, W, OUT_CH))
    n_params = param_count(params)
    jitted = jax.jit(step, donate_argnums=(0, 1))
    compiled, compile_s = C.compile_time(jitted, params, state, x, target)
    carry = {"p": params, "s": state, "loss": None}
    cost = _cost(compiled)
    dispatch: list[float] = []  # seconds until the call returns: the host's share of a step

    def run() -> None:
        t = time.perf_counter()
        carry["p"], carry["s"], carry["loss"] = compiled(carry["p"], carry["s"], x, target)
        dispatch.append(time.perf_counter() - t)
        C.block((carry["p"], carry["s"], carry["loss"]))

    return {"impl": impl, "norm": "group" if norm else "none", "batch": batch,
            "params": n_params, "compile_s": compile_s, "run": run, "carry": carry,
            "compiled": compiled, "dispatch": dispatch,
            "leaves": len(jax.tree_util.tree_leaves((params, state))),
            "gflop": cost.get("flops", float("nan")) / 1e9,
            "hlo_mb": cost.get("bytes accessed", float("nan")) / 1e6,
            "kernels": _kernels(compiled),
            "medians": [], "mins": [], "n": 0}


def measure(prepared: list[dict[str, Any]], size: dict) -> list[dict[str, Any]]:
    """Times the prepared steps in rounds A B, B A, A B, ... (drift and clock warm-up hit both
    alike); each row reports the best of its round medians, and with two implementations the
    rows before the last (the reference) get the per-round ratios' mean and 95% t interval."""
    for r in range(size["rounds"]):
        for item in (prepared if r % 2 == 0 else prepared[::-1]):
            t = C.time_fn(item["run"], repeats=size["repeats"], warmup=3,
                          min_time=size["min_time"])
            item["medians"].append(t["median_s"])
            item["mins"].append(t["min_s"])
            item["n"] += t["n"]
    rows = []
    for item in prepared:
        med = min(item["medians"])
        rows.append({"impl": item["impl"], "norm": item["norm"], "batch": item["batch"],
                     "params": item["params"], "compile_s": item["compile_s"],
                     "gflop": item["gflop"], "hlo_mb": item["hlo_mb"],
                     "kernels": item["kernels"], "leaves": item["leaves"],
                     "dispatch_us": 1e6 * float(np.median(item["dispatch"])),
                     "step_ms": 1e3 * med, "min_ms": 1e3 * min(item["mins"]), "n": item["n"],
                     # each round's median: their spread is the noise floor
                     "round_medians_ms": [1e3 * m for m in item["medians"]],
                     "samples_per_s": item["batch"] / med,
                     "final_loss": float(item["carry"]["loss"])})
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--norm", choices=("group", "none", "both"), default="both")
    p.add_argument("--guard", choices=("on", "off", "both"), default="on",
                   help="our optimizer with its non-finite guard, without it, or both rows")
    p.add_argument("--batch", type=int, default=None, help="override the size's batch")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help=f"trace {PROFILE_STEPS} steps of each row into DIR and sum their "
                        "GPU kernels")
    args = p.parse_args(argv)
    size = dict(SIZES[C.resolve_size(args.size)])
    batch = args.batch or size["batch"]
    norms = {"group": [True], "none": [False], "both": [True, False]}[args.norm]
    guards = {"on": [("contactjax", True)], "off": [("contactjax (no guard)", False)],
              "both": [("contactjax", True), ("contactjax (no guard)", False)]}[args.guard]
    notes = [f"input [{batch}, {H}, {W}, {K * C_FRAME}] float32, latents 2x{LATENT}, decoder "
             f"output [{2 * batch}, {H}, {W}, {OUT_CH}]; step = fwd + bwd + optimizer, jitted, "
             "donated; ratio = ours / flax+optax step time (< 1: ours faster), best round "
             "medians; ratio_rounds [ratio_lo, ratio_hi]: mean per-round ratio, 95% t interval; "
             "gflop / hlo_mb: "
             "XLA's static cost estimate (flops, bytes accessed) of the compiled step; "
             "kernels: instructions of its entry computation that launch a kernel; "
             "leaves: arrays passed in and out per step; dispatch_us: median time until the "
             "jitted call returns (flattening, argument handling, launch), before the wait"]
    try:
        import flax
        import optax

        have_flax = True
        notes.append(f"flax {flax.__version__}, optax {optax.__version__}")
    except ImportError:
        have_flax = False
        notes.append("flax/optax not installed: comparison rows skipped")
    rows = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*donated buffers.*")
        for norm in norms:
            prepared = [prepare(name, functools.partial(ours, guard=g), norm, batch)
                        for name, g in guards]
            if have_flax:
                prepared.append(prepare("flax+optax", flax_optax, norm, batch))
            group = measure(prepared, size)
            if args.profile is not None:
                for item, row in zip(prepared, group, strict=True):
                    add_profile(row, item, args.profile)
            if have_flax:
                ref = group[-1]
                for row in group[:-1]:
                    if row["params"] != ref["params"]:
                        notes.append(f"param counts differ: {row['impl']} {row['params']}, "
                                     f"flax {ref['params']}")
                    row["ratio"] = row["step_ms"] / ref["step_ms"]
                    per_round = np.divide(row["round_medians_ms"], ref["round_medians_ms"])
                    ci = t_interval(per_round)
                    row.update(ratio_rounds=ci.mean, ratio_lo=ci.lo, ratio_hi=ci.hi)
            rows.extend(group)
    cols = ["impl", "norm", "batch", "params", "gflop", "hlo_mb", "kernels", "leaves",
            "dispatch_us", "compile_s", "step_ms",
            "min_ms", "n", "samples_per_s", "ratio", "ratio_rounds", "ratio_lo", "ratio_hi",
            "final_loss"]
    if args.profile is not None:
        cols += ["kernel_ms", "busy_ms", "module_ms"]
        notes.append(f"kernel_ms / busy_ms / module_ms: per step, summed kernel time, time the "
                     f"device ran a kernel, the program's device span ({PROFILE_STEPS} traced "
                     f"steps; traces in {args.profile})")
    result = C.report("nn: autoencoder train step", rows, args.out, notes=notes, columns=cols)
    for table in top_tables(rows, ("impl", "norm")) if args.profile is not None else []:
        if table:
            print("\n" + C.table(table))
    return result


def add_profile(row: dict[str, Any], item: dict[str, Any], trace_root: Path) -> None:
    """Traces PROFILE_STEPS steps of a prepared step and adds their kernel summary to `row`."""
    summary = profile_program(item["run"], item["compiled"], trace_root,
                              f"{row['impl']}-{row['norm']}", PROFILE_STEPS)
    row["profile"] = summary
    for key in ("kernel_ms", "busy_ms", "module_ms"):
        row[key] = summary.get(key)


if __name__ == "__main__":
    main()
