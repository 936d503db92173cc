"""`contactjax train`: its arguments and the command (wired in by contactjax/cli.py).

    contactjax train [--preset quick|paper] [--config FILE] [--set PATH=VALUE ...]
                     [--model residual|blackbox] [--out DIR] [--steps N] [--seed S]
                     [--sweep seeds=5 lr=1e-3,3e-4 ... [--processes N]]
                     [--data DIR [--stream]] [--no-resume] [--no-progress]

Exit status: 0 done (or interrupted by SIGINT/SIGTERM after writing a checkpoint: run the same
command again to resume), 1 a run diverged (its last good checkpoint is kept), 2 bad arguments
(one line on stderr).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from contactjax._args import positive_int, seed_int
from contactjax.config import Config
from contactjax.nn import serialize
from contactjax.train import staged, trainer
from contactjax.train.checkpoint import checkpoint_path
from contactjax.train.concurrent import Launch, train_processes
from contactjax.train.engine import RunResult
from contactjax.train.sweep import parse_sweep, sweep_configs

EXIT_OK, EXIT_DIVERGED = 0, 1
MODEL_KINDS = ("residual", "blackbox")


def sweep_token(text: str) -> str:
    """argparse type: one `name=v1,v2` token of --sweep, checked on its own."""
    try:
        parse_sweep([text])
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("sweep: ")) from None
    return text


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds the arguments of `contactjax train` (besides the shared config options)."""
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
    parser.add_argument("--processes", type=positive_int, default=None, metavar="N",
                        help="with --sweep: train its runs as N concurrent processes on this "
                             "machine (one GPU runs several launch-bound runs at once); "
                             "default: one program, run after run")
    parser.add_argument("--data", type=Path, default=None,
                        help="a dataset directory written by generate_dataset (default: "
                             "simulate and render the data on the device)")
    parser.add_argument("--stream", action="store_true",
                        help="with --data: stream batches from the host instead of loading "
                             "the dataset into device memory")
    parser.add_argument("--no-resume", action="store_true",
                        help="fail if the run directory already holds a checkpoint")
    return parser


def _summarise(results: list[RunResult]) -> int:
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


def train_command(args: argparse.Namespace, config: Config, name: str) -> int:
    """`contactjax train`: one run or a sweep of `config`; returns the exit status.

    Args:
      args: the parsed arguments (add_train_arguments).
      config: the command line's Config (--preset/--config, --set, --steps, --seed, --model).
      name: the config's name (preset or file stem), for the default run directory.

    Raises:
      ValueError: bad arguments or settings (the CLI prints one line).
    """
    if args.stream and args.data is None:
        raise ValueError("--stream needs --data DIR")
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data: no such directory {str(args.data)!r}")
    if args.processes is not None and not args.sweep:
        raise ValueError("--processes needs --sweep (the runs to start)")
    out = args.out if args.out is not None else Path("runs") / f"train-{name}-{config.model.kind}"
    configs = (sweep_configs(config, parse_sweep(args.sweep, base_seed=config.train.seed))
               if args.sweep else None)
    staged_run = config.train.schedule == "staged"
    if staged_run and (configs is not None or args.stream or args.no_resume):
        raise ValueError("train.schedule=staged: --sweep, --stream and --no-resume are for the "
                         "joint schedule (a staged run resumes each stage; train seeds one "
                         "command each)")
    kw = dict(data_dir=args.data, stream=args.stream, resume=not args.no_resume,
              progress=not args.no_progress)
    try:
        if staged_run:
            return _summarise(staged.train_staged(config, out, data_dir=args.data,
                                                  progress=not args.no_progress).results)
        if configs is None:
            return _summarise(trainer.train(config, out, **kw).results)
        if args.processes is not None:
            print(f"sweep: {len(configs)} runs, {args.processes} processes at a time -> "
                  f"{out}/run_*/ (each run's log: run_*/train.log)")
            launch = Launch(processes=args.processes, data_dir=args.data, stream=args.stream,
                            resume=not args.no_resume)
            return _summarise(train_processes(configs, out, launch,
                                              progress=not args.no_progress))
        print(f"sweep: {len(configs)} runs in one program -> {out}/run_*/")
        return _summarise(trainer.train_sweep(configs, out, **kw).results)
    except trainer.TrainingDiverged as e:
        print(f"contactjax train: {e}", file=sys.stderr)
        return EXIT_DIVERGED


__all__ = ["add_train_arguments", "sweep_token", "train_command"]
