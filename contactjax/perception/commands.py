"""`contactjax label`: perception labels for a recording, or a simulated dataset relabelled.

    contactjax label RECORDING --out DATASET [--eval-episodes N] [--shard-traj N]
    contactjax label --from-dataset SIM_DATASET --out DATASET [--noise none|kinect] [--seed S]
    (both: [--perception FIELD=VALUE ...] PerceptionConfig fields, e.g. --perception
     icp_method=point_to_point;
     [--no-resume] [--no-progress])

Then `contactjax train --config DATASET/config.json --data DATASET` (a recording) or
`contactjax train --preset P --data DATASET` (relabelled from a dataset of preset P).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from contactjax._args import UsageError, as_usage_errors, positive_int, seed_int
from contactjax.config import (
    DEPTH_NOISE_PRESETS,
    PerceptionConfig,
    depth_noise_preset,
    from_dict,
    perception_preset,
    to_dict,
)
from contactjax.data.shards import CorruptShardError, ManifestMismatchError
from contactjax.perception.recording import RecordingError
from contactjax.perception.relabel import label_recording, relabel_dataset

EXIT_OK, EXIT_USAGE = 0, 2
# What the user gave is wrong (each names the file or option); anything else is a bug and keeps
# its traceback.
INPUT_ERRORS = (UsageError, RecordingError, CorruptShardError, ManifestMismatchError,
                FileNotFoundError)


def add_label_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax label` to `parser` (a sub-parser); returns it."""
    parser.add_argument("recording", nargs="?", type=Path, default=None,
                        help="a recording directory (perception/recording.py's format)")
    parser.add_argument("--from-dataset", type=Path, default=None, dest="from_dataset",
                        help="relabel this simulated dataset from its depth and "
                             "proprioception instead")
    parser.add_argument("--out", type=Path, required=True, help="the dataset directory to write")
    parser.add_argument("--noise", choices=DEPTH_NOISE_PRESETS, default="none",
                        help="with --from-dataset: depth noise added before labelling "
                             "(default: none); also picks the perception preset")
    parser.add_argument("--seed", type=seed_int, default=0, help="the noise seed (default 0)")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="recording: held-out episodes, the last ones (default: 1 in 8)")
    parser.add_argument("--shard-traj", type=positive_int, default=16,
                        help="recording: episodes per shard (default 16)")
    parser.add_argument("--perception", dest="overrides", action="append", default=[],
                        metavar="FIELD=VALUE",
                        help="a PerceptionConfig field (repeatable), e.g. "
                             "icp_method=point_to_point")
    parser.add_argument("--no-resume", action="store_true",
                        help="relabel every shard instead of keeping complete ones")
    parser.add_argument("--no-progress", action="store_true", help="no progress lines")
    return parser


def perception_config(noise: str, overrides: list[str]) -> PerceptionConfig:
    """The noise preset's PerceptionConfig with FIELD=VALUE overrides (values read as JSON).

    Raises:
      ValueError: a malformed override or an unknown field or bad value.
    """
    data = to_dict(perception_preset(noise))
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or key not in data:
            raise ValueError(f"--perception {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{sorted(data)}")
        try:
            data[key] = json.loads(text)
        except json.JSONDecodeError:
            data[key] = text
    return from_dict(PerceptionConfig, data)


def label_command(args: argparse.Namespace) -> int:
    """`contactjax label`; returns the exit status (2 with one line on stderr on bad input;
    other errors propagate with their traceback)."""
    def fail(msg: str) -> int:
        print(f"contactjax label: error: {msg}", file=sys.stderr)
        return EXIT_USAGE

    if (args.recording is None) == (args.from_dataset is None):
        return fail("give either RECORDING or --from-dataset SIM_DATASET")
    progress = None if args.no_progress else (lambda line: print(line, flush=True))
    try:
        with as_usage_errors():
            pcfg = perception_config(args.noise, args.overrides)
        if args.from_dataset is not None:
            m = relabel_dataset(args.from_dataset, args.out, pcfg, depth_noise_preset(args.noise),
                                seed=args.seed, resume=not args.no_resume, progress=progress)
        else:
            if args.noise != "none":
                return fail("--noise applies to --from-dataset only (a recording has its "
                            "sensor's own noise)")
            m = label_recording(args.recording, args.out, pcfg, eval_episodes=args.eval_episodes,
                                shard_traj=args.shard_traj, resume=not args.no_resume,
                                progress=progress)
    except INPUT_ERRORS as e:
        return fail(str(e))
    icp = [e["icp"] for e in m["shards"].values()]
    pairs = sum(s["pairs"] for s in icp)
    conv = sum(s["converged"] for s in icp)
    c = m["train_counts"]
    agree = c.get("contact_agreement")
    truth = ("n/a (no geometric contact in a recording)" if agree is None
             else f"{agree:.1%} of frames")
    print(f"wrote {c['n_traj']} training + {m['eval_counts']['n_traj']} held-out trajectories "
          f"to {args.out}; object visible in {c['visible_fraction']:.1%} of frames; ICP "
          f"converged on {conv} of {pairs} frame pairs; contact label = geometric contact: "
          f"{truth}")
    return EXIT_OK


__all__ = ["add_label_arguments", "label_command", "perception_config"]
