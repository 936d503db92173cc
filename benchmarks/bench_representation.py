"""Representation options: what each encoder / decoder costs (ModelConfig.encoder, .decoder).

Rows: one per (preset, variant) with the preset's model and image size (quick: 32x32, channels
(16, 32, 64) / (64, 32, 16); paper: 64x64, (32, 64, 128) / (128, 64, 32)). Columns:
params (the autoencoder's), enc_mflop (XLA's cost estimate of one encode: K frames -> x),
dec_mflop (one decode: one latent half -> mask logit and flow at full resolution),
window_mflop (the forward autoencoder work of one training window: H + 1 encodes and
2 ceil((H + 1) / recon_every) decodes), their ratio to today's model (conv + upsample) of the
same preset, and the measured time of a jitted forward + backward of encode + decode (both
halves) of `batch` samples, median over repeats (`fwd_bwd_ms`, compile apart).
XLA counts a multiply-add as 2 flops; its estimate is the program's, not the device's.

    python benchmarks/bench_representation.py [--size small|full] [--out FILE]

small times the quick preset's shapes only (CPU, batch 16); full times both presets' (batch 256).
The cost estimates are given for both presets either way. The training step itself:
`python benchmarks/bench_train.py --size full --models residual --set model.encoder=keypoints`.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C

VARIANTS: dict[str, dict[str, Any]] = {
    "conv + upsample (today)": {},
    "coordconv": dict(encoder="coordconv"),
    "keypoints (1 stride-2 conv)": dict(encoder="keypoints", keypoint_downsample=1),
    "keypoints (2 stride-2 convs)": dict(encoder="keypoints", keypoint_downsample=2),
    "broadcast decoder": dict(decoder="broadcast"),
    "keypoints + broadcast": dict(encoder="keypoints", decoder="broadcast"),
    "latent_norm layer": dict(latent_norm="layer"),
}
SIZES = {"small": dict(timed=("quick",), batch=16, repeats=7),
         "full": dict(timed=("quick", "paper"), batch=256, repeats=10)}
COLUMNS = ["preset", "variant", "params", "enc_mflop", "dec_mflop", "window_mflop",
           "enc_x", "dec_x", "window_x", "compile_s", "fwd_bwd_ms", "batch"]


def _flops(fn: Any, *args: Any) -> float:
    """XLA's flop estimate of jit(fn)(*args) (NaN where the backend gives none)."""
    import jax

    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return float("nan")
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan")))


def measure(preset_name: str, variant: dict[str, Any], batch: int | None) -> dict[str, Any]:
    """One row: cost estimates and (when `batch`) the compiled forward + backward ("run")."""
    import jax
    import jax.numpy as jnp

    from contactjax.config import preset
    from contactjax.model import autoencoder as ae
    from contactjax.nn.layers import param_count

    cfg = preset(preset_name)
    mcfg = dataclasses.replace(cfg.model, **variant)
    ch = tuple(cfg.render.channels)
    hw = (cfg.render.height, cfg.render.width)
    shape = (cfg.data.K, *hw, ae.channel_count(ch))
    params = ae.init_autoencoder(jax.random.PRNGKey(0), mcfg, shape)
    d = mcfg.latent_dim
    enc = _flops(lambda p, f: ae.encode(p, mcfg, ch, f), params, jnp.ones((1, *shape)))
    dec = _flops(lambda p, z: ae.decode(p, mcfg, hw, z), params, jnp.ones((1, d)))
    n_times = cfg.data.H + 1
    window = n_times * enc + 2 * math.ceil(n_times / mcfg.recon_every) * dec
    row = {"preset": preset_name, "params": param_count(params), "enc_mflop": enc / 1e6,
           "dec_mflop": dec / 1e6, "window_mflop": window / 1e6}
    if batch:
        def loss(p, f):
            x = ae.encode(p, mcfg, ch, f)
            lo, fl = ae.decode(p, mcfg, hw, x.reshape(-1, d))
            return jnp.mean(jax.nn.softplus(lo)) + jnp.mean(fl ** 2)

        frames = jax.random.uniform(jax.random.key(1), (batch, *shape))
        step, compile_s = C.compile_time(jax.jit(jax.value_and_grad(loss)), params, frames)
        row.update(compile_s=compile_s, batch=batch,
                   run=lambda: C.block(step(params, frames)))
    return row


def add_times(group: list[dict[str, Any]], repeats: int) -> None:
    """fwd_bwd_ms of every row, timed in turn (a, b, c, a, b, c, ...) so that the machine's
    load falls on all variants alike."""
    times = C.time_interleaved({r["variant"]: r["run"] for r in group}, repeats=repeats,
                               warmup=2)
    for r in group:
        r["fwd_bwd_ms"] = 1e3 * times[r["variant"]]["median_s"]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.splitlines()[0])
    args = p.parse_args(argv)
    size = SIZES[C.resolve_size(args.size)]
    rows = []
    for preset_name in ("quick", "paper"):
        timed = preset_name in size["timed"]
        group = []
        for name, variant in VARIANTS.items():
            row = measure(preset_name, variant, size["batch"] if timed else None)
            group.append({"variant": name, **row})
        if timed:
            add_times(group, size["repeats"])
        ref = group[0]
        for row in group:
            for k in ("enc", "dec", "window"):
                row[f"{k}_x"] = row[f"{k}_mflop"] / ref[f"{k}_mflop"]
            row.pop("run", None)
        rows += group
    notes = ["*_mflop: XLA's cost estimate (flops / 1e6) per sample; *_x: over today's model "
             "(conv + upsample) of the same preset; window: (H + 1) encodes + "
             "2 ceil((H + 1) / recon_every) decodes; fwd_bwd_ms: value_and_grad of encode + "
             "decode of both halves of `batch` samples, median"]
    return C.report("representation: encoder / decoder cost", rows, args.out, notes=notes,
                    columns=COLUMNS)


if __name__ == "__main__":
    main()
