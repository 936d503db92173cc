"""Command-line front ends of training: `contactjax train` and `contactjax run` (the main job).

The CLI (contactjax/cli.py) wires them as sub-commands:

    t = sub.add_parser("train", help=...);  add_train_arguments(t)  -> train_command(args)
    r = sub.add_parser("run", help=...);    add_run_arguments(r)    -> run_command(args)

    contactjax train [--preset quick|paper] [--config FILE] [--set PATH=VALUE ...]
                     [--model residual|blackbox] [--out DIR] [--steps N] [--seed S]
                     [--sweep seeds=5 lr=1e-3,3e-4 ...] [--data DIR [--stream]] [--no-resume]
                     [--no-progress]
    contactjax run   [--preset quick|paper] [--config FILE] [--set PATH=VALUE ...] [--out DIR]
                     [--steps N] [--no-progress]

Both commands return an exit status: 0 done (or interrupted by SIGINT/SIGTERM after writing a
checkpoint: run the same command again to resume), 1 a run diverged (its last good checkpoint
is kept), 2 bad arguments (one line on stderr, `contactjax <cmd>: error: ...`).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_DIVERGED, EXIT_USAGE = 0, 1, 2
MODEL_KINDS = ("residual", "blackbox")


# ---------------------------------------------------------------------------- argument types


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (one-line error otherwise)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def seed_int(text: str) -> int:
    """argparse type: a seed in [0, 2^31)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= v < 2**31:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2^31), got {v}")
    return v


def sweep_token(text: str) -> str:
    """argparse type: one `name=v1,v2` token of --sweep, checked on its own."""
    from contactjax.train.sweep import parse_sweep

    try:
        parse_sweep([text])
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("sweep: ")) from None
    return text


def _common(parser: argparse.ArgumentParser) -> None:
    from contactjax.config import PRESETS

    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                        help="configuration preset (default: quick)")
    parser.add_argument("--config", type=Path, default=None,
                        help="a Config JSON file (overrides --preset)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="PATH=VALUE",
                        help="set one config field (repeatable), applied after --preset or "
                             "--config, e.g. --set model.contact_grad=stop --set "
                             "train.loss_weights.contact=0.5")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="training steps (default: the config's train.steps)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax train` to `parser` (a sub-parser); returns it."""
    _common(parser)
    parser.add_argument("--model", choices=MODEL_KINDS, default=None,
                        help="latent dynamics: the gated residual model of eq. 11 or the "
                             "black-box MLP baseline (default: the config's model.kind)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run directory (default: runs/train-<preset>-<model>); an "
                             "existing checkpoint of the same config is resumed")
    parser.add_argument("--seed", type=seed_int, default=None,
                        help="training seed (default: the config's train.seed)")
    parser.add_argument("--sweep", nargs="+", type=sweep_token, default=None,
                        metavar="NAME=V1,V2",
                        help="train the cartesian product of these settings as one "
                             "program, e.g. seeds=5 lr=1e-3,3e-4; sweepable: seed(s), lr, "
                             "weight_decay, clip_norm and the loss weights mask_m, mask_e, "
                             "flow_m, flow_e, contact, dynamics")
    parser.add_argument("--data", type=Path, default=None,
                        help="a dataset directory written by generate_dataset (default: "
                             "simulate and render the data on the device)")
    parser.add_argument("--stream", action="store_true",
                        help="with --data: stream batches from the host instead of loading "
                             "the dataset into device memory")
    parser.add_argument("--no-resume", action="store_true",
                        help="fail if the run directory already holds a checkpoint")
    return parser


def add_run_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax run` (the main job) to `parser`; returns it."""
    _common(parser)
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/<preset>): residual/ and "
                             "blackbox/ run directories, report.md, report.png, summary.json")
    return parser


# ---------------------------------------------------------------------------- config


def load_config(args: argparse.Namespace) -> Any:
    """The Config of the command line: --config or --preset, then --set, then
    --steps/--model/--seed.

    Raises:
      ValueError: an unreadable/invalid --config file, a bad --set or an invalid combination.
    """
    from contactjax.config import Config, preset, with_overrides

    if args.config is not None:
        if not args.config.is_file():
            raise ValueError(f"--config: no such file {str(args.config)!r}")
        try:
            cfg = Config.load(args.config)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--config {str(args.config)!r}: {e}") from None
    else:
        cfg = preset(args.preset)
    if getattr(args, "overrides", None):
        try:
            cfg = with_overrides(cfg, args.overrides)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--set: {e}") from None
    train_changes: dict[str, Any] = {}
    if getattr(args, "steps", None) is not None:
        train_changes["steps"] = args.steps
    if getattr(args, "seed", None) is not None:
        train_changes["seed"] = args.seed
    if train_changes:
        cfg = cfg.replace(train=dataclasses.replace(cfg.train, **train_changes))
    if getattr(args, "model", None) is not None:
        cfg = cfg.replace(model=dataclasses.replace(cfg.model, kind=args.model))
    return cfg


def _name(args: argparse.Namespace) -> str:
    return args.config.stem if args.config is not None else args.preset


def _error(cmd: str, message: str) -> int:
    print(f"contactjax {cmd}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _summarise(results: Any) -> int:
    from contactjax.nn import serialize
    from contactjax.train.checkpoint import checkpoint_path

    code = EXIT_OK
    for r in results:
        best = checkpoint_path(r.run_dir, "best")
        if best.exists():
            m = serialize.load_metadata(best)
            best_text = f"; best held-out loss {m['eval_loss']:.4g} at step {m['step']} ({best})"
        else:
            best_text = ""
        print(f"{r.run_dir}: {r.status} at step {r.step}"
              + (f" ({r.message})" if r.message and r.status != "finished" else "") + best_text)
        if r.status == "diverged":
            code = EXIT_DIVERGED
    return code


# ---------------------------------------------------------------------------- commands


def train_command(args: argparse.Namespace) -> int:
    """`contactjax train`: one run or a sweep; returns the exit status."""
    from contactjax.train import trainer
    from contactjax.train.sweep import parse_sweep, sweep_configs

    try:
        cfg = load_config(args)
        if args.stream and args.data is None:
            raise ValueError("--stream needs --data DIR")
        if args.data is not None and not args.data.is_dir():
            raise ValueError(f"--data: no such directory {str(args.data)!r}")
        out = args.out if args.out is not None else Path(
            "runs") / f"train-{_name(args)}-{cfg.model.kind}"
        configs = (sweep_configs(cfg, parse_sweep(args.sweep, base_seed=cfg.train.seed))
                   if args.sweep else None)
    except ValueError as e:
        return _error("train", str(e))
    kw = dict(data_dir=args.data, stream=args.stream, resume=not args.no_resume,
              progress=not args.no_progress)
    try:
        if configs is None:
            result = trainer.train(cfg, out, **kw)
        else:
            print(f"sweep: {len(configs)} runs in one program -> {out}/run_*/")
            result = trainer.train_sweep(configs, out, **kw)
    except trainer.TrainingDiverged as e:
        print(f"contactjax train: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    except ValueError as e:
        return _error("train", str(e))
    return _summarise(result.results)


def run_command(args: argparse.Namespace) -> int:
    """`contactjax run`: the main job (generate, train both models, evaluate, report)."""
    from contactjax.train import main_job, trainer

    try:
        cfg = load_config(args)
        out = args.out if args.out is not None else Path("runs") / _name(args)
    except ValueError as e:
        return _error("run", str(e))
    try:
        summary = main_job.run(cfg, out, progress=not args.no_progress)
    except trainer.TrainingDiverged as e:
        print(f"contactjax run: {e}", file=sys.stderr)
        return EXIT_DIVERGED
    except ValueError as e:
        return _error("run", str(e))
    if summary["status"] != "finished":
        print(f"contactjax run: {summary['status']}: {summary['message']}")
        return EXIT_OK
    print(f"report: {summary['report']}")
    return EXIT_OK


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr (`prog: error: ...`), exit status 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser with the `train` and `run` sub-commands (the CLI builds its own)."""
    parser = OneLineParser(prog="contactjax")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    add_train_arguments(sub.add_parser("train", help="train one model or a sweep"))
    add_run_arguments(sub.add_parser("run", help="the main job"))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (`python -m contactjax.train.commands train|run ...`)."""
    args = build_parser().parse_args(argv)
    return train_command(args) if args.command == "train" else run_command(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = ["OneLineParser", "add_run_arguments", "add_train_arguments", "build_parser",
           "load_config", "main",
           "positive_int", "run_command", "seed_int", "sweep_token", "train_command"]
