"""Staged training's first stage alone, scored on held-out frames: how the cpu preset's
autoencoder settings were chosen (experiments/RESULTS.md, "The cpu preset").

    python experiments/autoencoder_stage.py OUT [--preset cpu] [--data DIR] [--set PATH=VALUE ...]
        [--frames 512]

Trains stage 1 (`contactjax.train.staged`: the encoder, the shared decoder and the contact
classifier on windows of H = 1) of the config into OUT (resumable), then decodes `--frames`
held-out frames of the config's held-out pool (evenly spread over its trajectories) and writes
OUT/ae_result.json: the mean mask IoU of each half over the frames where that body is visible,
the stage-1 classifier's contact F1, the last held-out losses and the stage's wall seconds.
`--data DIR` reads the pools from a dataset of `contactjax generate` made with the same
configuration (else they are simulated).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from contactjax.config import resolve  # noqa: E402
from contactjax.data.windows import gather_windows, spread_windows  # noqa: E402
from contactjax.model import model  # noqa: E402
from contactjax.train import staged, trainer  # noqa: E402
from contactjax.train.engine import FitData, Monitor  # noqa: E402
from contactjax.train.metrics_log import read_metrics  # noqa: E402


def frame_scores(params, config, pool, n_frames: int) -> dict[str, float]:
    """Mask IoU per half (frames where the body is visible) and contact F1 at single frames."""
    spec = model.ModelSpec.from_config(config)
    data = dataclasses.replace(config.data, H=1)
    traj, t0 = spread_windows(np.asarray(pool.ok), pool.n_frames, data, n_frames)

    @jax.jit
    def score(tr, ts):
        b = gather_windows(pool, tr, ts, data)
        x = model.encode_times(params, spec, b.frames)[:, 0]
        dec = model.decode(params, spec, x)
        out = {}
        for s in "me":
            pred, true = dec[f"mask_{s}"] > 0, getattr(b, f"mask_{s}")[:, 0] > 0.5
            union = jnp.sum(pred | true, axis=(1, 2))
            out[f"iou_{s}"] = jnp.sum(pred & true, axis=(1, 2)) / jnp.maximum(union, 1)
            out[f"seen_{s}"] = jnp.any(true, axis=(1, 2))
        c, y = model.contact_logits(params, spec, x) > 0, b.contact[:, 0] > 0.5
        out.update(tp=c & y, fp=c & ~y, fn=~c & y)
        return out

    chunks = [jax.device_get(score(traj[i:i + 64], t0[i:i + 64]))
              for i in range(0, len(traj), 64)]
    cat = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    tp, fp, fn = (int(cat[k].sum()) for k in ("tp", "fp", "fn"))
    return {"iou_m": float(cat["iou_m"][cat["seen_m"]].mean()),
            "iou_e": float(cat["iou_e"][cat["seen_e"]].mean()),
            "contact_f1": 2 * tp / max(2 * tp + fp + fn, 1), "frames": int(len(traj))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--frames", type=int, default=512)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    cfg = resolve(a.preset, None, a.overrides)
    pools = (trainer.load_pools(a.data, cfg) if a.data is not None else trainer.make_pools(cfg))
    ae_cfg = staged.autoencoder_config(cfg)
    traj, t0 = trainer.eval_indices(pools[1], ae_cfg)
    t = time.perf_counter()
    stage = staged._run_stage(staged.autoencoder_task(ae_cfg), ae_cfg, a.out,
                              FitData(train=pools[0], eval=(pools[1], jnp.asarray(traj),
                                                            jnp.asarray(t0))),
                              Monitor(progress=not a.no_progress))
    wall = time.perf_counter() - t
    res = {"preset": a.preset, "overrides": a.overrides, "wall_s": wall,
           "steps": ae_cfg.train.steps, **frame_scores(stage.params, ae_cfg, pools[1], a.frames)}
    last = read_metrics(a.out / "metrics.jsonl", "eval")[-1]
    res["heldout_losses"] = {k: last[k] for k in ("mask_m", "mask_e", "flow_m", "flow_e",
                                                  "contact")}
    (a.out / "ae_result.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
