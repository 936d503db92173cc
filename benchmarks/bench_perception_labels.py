"""Perception labels against the analytic labels on simulated data, per depth-noise preset.

Question: how close are the labels `contactjax label` makes from depth, proprioception and the
F/T sensor alone (`contactjax.perception.validate`) to the simulator's analytic ones: the
object mask's IoU, its flow's end-point error, the ICP motion's error in mm and degrees, and
contact agreement, with noise-free depth and with Kinect-like noise, against the goals in
`validate.GOALS`? One row per noise preset (`validate.goal_rows`); the JSON also holds every
metric of `validate.compare` ("results") and the goals. It measures accuracy, not speed.

    python benchmarks/bench_perception_labels.py [--size small|full] [--noise none,kinect]
        [--res 32,64] [--seed S] [--out FILE]
    python benchmarks/bench_perception_labels.py --datasets SRC RELABELLED [--out FILE]

`--size small`: 8 trajectories x 40 frames; `full`: 64 x 100 (the default pusher + box scene
at each `--res`, `validate.validation_config`; a row per noise preset and size). `--datasets`
instead scores a dataset relabelled by `contactjax label --from-dataset SRC` against SRC's
analytic masks (`validate.compare_datasets`).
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
    p.add_argument("--res", default="64",
                   help="comma-separated image sizes (square), e.g. 32,64 (default 64)")
    p.add_argument("--datasets", nargs=2, type=Path, default=None, metavar=("SRC", "RELABELLED"),
                   help="instead: compare a dataset relabelled by `contactjax label "
                        "--from-dataset SRC` with SRC's analytic masks")
    args = p.parse_args(argv)
    from contactjax.config import depth_noise_preset, perception_preset
    from contactjax.perception import validate as V

    if args.datasets is not None:
        out = V.compare_datasets(*args.datasets)
        row = {"source": str(args.datasets[0]), "relabelled": str(args.datasets[1]),
               **{k: v for k, v in out.items() if not isinstance(v, dict | list)}}
        return C.report("perception_labels (relabelled dataset)", [row], args.out,
                        extra={"comparison": out})
    try:
        names = _noise_names(args.noise)
        sizes = [int(r) for r in args.res.split(",") if r.strip()]
    except ValueError as e:
        p.error(str(e))
    size = C.resolve_size(args.size)
    results = {}
    for res in sizes:
        config = V.validation_config(size, res)
        for name in names:
            key = name if res == 64 else f"{name}@{res}"
            results[key] = V.validate(config, perception_preset(name), depth_noise_preset(name),
                                      config.data.n_traj, args.seed)
    notes = [f"{config.data.n_traj} trajectories x {config.data.n_frames} frames at "
             f"{', '.join(f'{r}x{r}' for r in sizes)} (rows named NOISE@RES below 64x64), "
             f"seed {args.seed}",
             "goals (validate.GOALS): " + "; ".join(
                 f"{k}: " + ", ".join(f"{m} {v}" for m, v in g.items())
                 for k, g in V.GOALS.items())]
    return C.report("perception_labels", V.goal_rows(results), args.out, notes=notes,
                    extra={"size": size, "resolutions": sizes, "goals": V.GOALS,
                           "results": results})


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"  total {time.perf_counter() - t0:.1f}s")
