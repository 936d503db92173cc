"""`contactjax evaluate RUN_DIR...`: argument parsing and the command (wired in by cli.py).

    contactjax evaluate RUN_DIR [RUN_DIR ...] [--out DIR] [--horizon S] [--n-traj N]
        [--starts-per-traj N] [--batch-size B] [--fit-traj N]
        [--baselines hold,dmdc,edmdc,sindyc|none]
        [--edmd-dictionary poly|rbf] [--no-ood] [--ood-size LO,HI] [--ood-mass LO,HI]
        [--ood-friction LO,HI] [--no-hard-gate] [--no-video] [--no-progress]

A RUN_DIR is a directory of `contactjax train` (config.json + checkpoint.ckpt) or a sweep
directory whose run_*/ children are runs. Writes report.md, results.json, plots/ and videos/.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from contactjax._args import as_usage_errors
from contactjax.config import BASELINE_KINDS, EvalConfig, OODConfig
from contactjax.eval.evaluate import evaluate_runs
from contactjax.eval.runs import expand_run_dirs


def _pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers), got {text!r}") from None
    return (lo, hi)


def _baselines(text: str) -> tuple[str, ...]:
    if text.strip().lower() == "none":
        return ()
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in BASELINE_KINDS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown baseline(s) {bad}; expected a comma-separated "
                                         f"subset of {list(BASELINE_KINDS)} or 'none'")
    return names


def _positive(kind: type):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got "
                                             f"{text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {v}")
        return v

    return parse


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax evaluate` to `parser` (a sub-parser)."""
    d, o = EvalConfig(), OODConfig()
    parser.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR",
                        help="run directories of `contactjax train`, or sweep directories")
    parser.add_argument("--out", type=Path, default=None,
                        help="report directory (default: the first RUN_DIR/evaluation)")
    parser.add_argument("--horizon", type=_positive(float), default=d.horizon_s,
                        help=f"longest rollout horizon in seconds (default {d.horizon_s})")
    parser.add_argument("--n-traj", type=_positive(int), default=d.n_traj,
                        help=f"held-out trajectories per split (default {d.n_traj})")
    parser.add_argument("--starts-per-traj", type=_positive(int), default=d.starts_per_traj,
                        help=f"windows per held-out trajectory (default {d.starts_per_traj})")
    parser.add_argument("--batch-size", type=_positive(int), default=d.batch_size,
                        help=f"windows per evaluation call (default {d.batch_size})")
    parser.add_argument("--fit-traj", type=_positive(int), default=d.fit_traj,
                        help="training trajectories for the probe and baselines "
                             f"(default {d.fit_traj})")
    parser.add_argument("--baselines", type=_baselines, default=d.baselines,
                        help=f"comma-separated subset of {','.join(BASELINE_KINDS)}, or none "
                             f"(default: all)")
    parser.add_argument("--edmd-dictionary", choices=("poly", "rbf"), default=d.edmd_dictionary,
                        help=f"eDMDc dictionary (default {d.edmd_dictionary})")
    parser.add_argument("--checkpoint", choices=("latest", "best"), default="latest",
                        help="evaluate each run's latest checkpoint or its best (the lowest "
                             "held-out loss during training, best.ckpt)")
    parser.add_argument("--no-ood", action="store_true", help="skip the out-of-distribution split")
    parser.add_argument("--ood-size", type=_pair, default=o.size_range,
                        help=f"OOD object size range LO,HI in m (default {o.size_range})")
    parser.add_argument("--ood-mass", type=_pair, default=o.mass_range,
                        help=f"OOD object mass range LO,HI in kg (default {o.mass_range})")
    parser.add_argument("--ood-friction", type=_pair, default=o.friction_range,
                        help=f"OOD friction range LO,HI (default {o.friction_range})")
    parser.add_argument("--no-hard-gate", action="store_true",
                        help="skip the hard-gated rollout of residual models")
    parser.add_argument("--no-video", action="store_true", help="write no GIFs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--fresh", action="store_true",
                        help="evaluate every run again (default: reuse OUT/per_run/ results of "
                             "the same run, step and settings, e.g. after an interruption)")
    return parser


def eval_config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The EvalConfig of parsed arguments (validated: ValueError names the field)."""
    ood = None if args.no_ood else OODConfig(size_range=args.ood_size, mass_range=args.ood_mass,
                                             friction_range=args.ood_friction)
    return EvalConfig(horizon_s=float(args.horizon), n_traj=args.n_traj,
                      starts_per_traj=args.starts_per_traj, batch_size=args.batch_size,
                      fit_traj=args.fit_traj, baselines=tuple(args.baselines),
                      edmd_dictionary=args.edmd_dictionary,
                      hard_gate=not args.no_hard_gate, ood=ood, video=not args.no_video)


def evaluate_command(args: argparse.Namespace) -> int:
    """Runs `contactjax evaluate` with parsed arguments; prints the targets and the paths.

    Returns:
      0 on success (targets that fail are reported, not an error).

    Raises:
      UsageError / FileNotFoundError: bad settings or run directories (the CLI prints one line).
    """
    with as_usage_errors():
        ecfg = eval_config_from_args(args)
    dirs = expand_run_dirs(args.run_dirs)
    out = args.out if args.out is not None else Path(args.run_dirs[0]) / "evaluation"
    paths = evaluate_runs(dirs, ecfg, out, progress=not args.no_progress,
                          resume=not args.fresh, checkpoint=args.checkpoint)
    targets = json.loads(Path(paths["json"]).read_text())["targets"]
    width = max(len(t["target"]) for t in targets)
    for t in targets:
        print(f"{t['target']:<{width}}  {t['status']:>4}  {t['measured']}")
    print(f"report: {paths['report']}\nresults: {paths['json']}")
    return 0


__all__ = ["add_evaluate_arguments", "eval_config_from_args", "evaluate_command"]
