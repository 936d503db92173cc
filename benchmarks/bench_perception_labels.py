"""Perception labels against the analytic labels on simulated data, per depth-noise preset.

Question: how close are the labels `contactjax label` makes from depth, proprioception and the
F/T sensor alone (`contactjax.perception.validate`) to the simulator's analytic ones: the
object mask's IoU, its flow's end-point error, the ICP motion's error in mm and degrees, and
contact agreement, with noise-free depth and with Kinect-like noise, against the goals in
`validate.GOALS`? One row per noise preset (`validate.goal_rows`); the JSON also holds every
metric of `validate.compare` ("results") and the goals. It measures accuracy, not speed.

    python benchmarks/bench_perception_labels.py [--size small|full] [--noise none,kinect]
        [--seed S] [--out FILE]

`--size small`: 8 trajectories x 40 frames; `full`: 64 x 100 (64x64 frames, the default
pusher + box scene; `validate.validation_config`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _common as C


def _noise_names(text: str) -> list[str]:
    from contactjax.config import DEPTH_NOISE_PRESETS

    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [n for n in names if n not in DEPTH_NOISE_PRESETS]
    if bad or not names:
        raise ValueError(f"--noise {text!r}: expected comma-separated names from "
                         f"{list(DEPTH_NOISE_PRESETS)}")
    return names


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = C.parser(__doc__.split("\n")[0])
    p.add_argument("--noise", default="none,kinect",
                   help="comma-separated depth-noise presets (default none,kinect)")
    p.add_argument("--seed", type=int, default=0, help="simulation and noise seed (default 0)")
    args = p.parse_args(argv)
    try:
        names = _noise_names(args.noise)
    except ValueError as e:
        p.error(str(e))
    from contactjax.config import depth_noise_preset, perception_preset
    from contactjax.perception import validate as V

    size = C.resolve_size(args.size)
    config = V.validation_config(size)
    results = {name: V.validate(config, perception_preset(name), depth_noise_preset(name),
                                config.data.n_traj, args.seed) for name in names}
    notes = [f"{config.data.n_traj} trajectories x {config.data.n_frames} frames, "
             f"{config.render.width}x{config.render.height}, seed {args.seed}",
             "goals (validate.GOALS): " + "; ".join(
                 f"{k}: " + ", ".join(f"{m} {v}" for m, v in g.items())
                 for k, g in V.GOALS.items())]
    return C.report("perception_labels", V.goal_rows(results), args.out, notes=notes,
                    extra={"size": size, "goals": V.GOALS, "results": results})


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"  total {time.perf_counter() - t0:.1f}s")
