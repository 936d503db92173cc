"""The `contactjax` command line.

    contactjax generate [CONFIG OPTIONS] --out DIR [--n-traj N] [--n-frames T] [--seed S]
                        [--chunk C] [--preview] [--no-resume]
    contactjax train    [CONFIG OPTIONS] [--model residual|blackbox] [--sweep seeds=5 lr=...]
    contactjax run      [CONFIG OPTIONS] [--out DIR]      (the main job)
    contactjax evaluate RUN_DIR [RUN_DIR ...] [--out DIR]
    contactjax label    RECORDING --out DIR | --from-dataset DIR --out DIR [--noise kinect]
    contactjax control  [CONFIG OPTIONS] (--run RUN_DIR | --model oracle|none|random)
                        [--task push] [--planner cem] [--out DIR]
    contactjax bench    [--only sim,render,...] [--out FILE] [--size small|full]

CONFIG OPTIONS, the same for every command that reads a Config (one shared parser; control's
--preset also sizes its episodes and planners):
    --preset quick|paper    a preset (default quick)
    --config FILE           a Config JSON file instead of the preset (`Config.save` writes one)
    --set PATH=VALUE        set one config field afterwards, repeatable
                            (e.g. --set model.contact_grad=full --set data.n_traj=128)

The user's bad input (arguments, settings, a missing file, a corrupt checkpoint, shard or
recording) prints one line `contactjax: error: ...` and exits with status 2. Anything else is
a bug or a failure of the run: it keeps its traceback and exits with status 1.

Every command but `bench` (which measures compile times) uses JAX's persistent compilation
cache, so a resumed or repeated command skips most XLA compiles: in $JAX_COMPILATION_CACHE_DIR
if set, else in $CONTACTJAX_COMPILE_CACHE, else in ~/.cache/contactjax/jax;
CONTACTJAX_COMPILE_CACHE=off turns it off.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax

from contactjax import parallel
from contactjax._args import UsageError, as_usage_errors, positive_int, seed_int
from contactjax.config import PRESETS, Config, resolve
from contactjax.control.commands import add_control_arguments, control_command
from contactjax.data import generate_dataset
from contactjax.data.shards import CorruptShardError, ManifestMismatchError
from contactjax.eval.commands import add_evaluate_arguments, evaluate_command
from contactjax.main_job import MODEL_KINDS, add_run_arguments, run_command
from contactjax.nn.serialize import CheckpointError
from contactjax.perception.commands import add_label_arguments, label_command
from contactjax.perception.recording import RecordingError
from contactjax.train import checkpoint as ckpt
from contactjax.train.commands import add_train_arguments, train_command
from contactjax.train.sweep import parse_sweep, run_name, sweep_configs

EXIT_USAGE = 2
# The user's input, not a bug: a bad argument or setting, a missing file, a corrupt checkpoint,
# shard or recording. Each names what is wrong in its message.
INPUT_ERRORS = (UsageError, FileNotFoundError, CheckpointError, CorruptShardError,
                ManifestMismatchError, RecordingError)


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors on one line (no usage block) with exit status 2."""

    def error(self, message: str):
        raise UsageError(message)


def config_options() -> argparse.ArgumentParser:
    """The parent parser of every command that reads a Config: --preset, --config, --set."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("configuration")
    g.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help="configuration preset (default: quick)")
    g.add_argument("--config", type=Path, default=None,
                   help="a Config JSON file (instead of --preset)")
    g.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="PATH=VALUE",
                   help="set one config field (repeatable), applied after --preset or "
                        "--config, e.g. --set model.contact_grad=stop --set "
                        "train.loss_weights.contact=0.5")
    return p


def _training_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--steps", type=positive_int, default=None,
                   help="training steps (default: the config's train.steps)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group(
        "multi-host", "one process per host (jax.distributed); or set JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES and JAX_PROCESS_ID")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service")
    g.add_argument("--num-processes", type=positive_int, default=None,
                   help="number of processes (hosts) in the run")
    g.add_argument("--process-id", type=int, default=None, help="this process's index")
    return p


def _add_generate_arguments(g: argparse.ArgumentParser) -> None:
    g.add_argument("--out", type=Path, required=True, help="output directory")
    g.add_argument("--n-traj", type=positive_int, default=None,
                   help="training trajectories (default: the config's data.n_traj)")
    g.add_argument("--n-frames", type=positive_int, default=None,
                   help="frames per trajectory (default: the config's data.n_frames)")
    g.add_argument("--seed", type=seed_int, default=None, dest="data_seed",
                   help="dataset seed (default: the config's data.seed)")
    g.add_argument("--chunk", type=positive_int, default=None,
                   help="trajectories per shard (default: the config's data.shard_traj)")
    g.add_argument("--preview", action="store_true",
                   help="also write preview.png and preview.gif (RGB, depth, masks, flow)")
    g.add_argument("--no-resume", action="store_true",
                   help="regenerate every shard instead of keeping complete ones")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="contactjax", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    cfg, training = config_options(), _training_options()
    _add_generate_arguments(sub.add_parser(
        "generate", parents=[cfg], help="simulate and render a labelled dataset into a directory"))
    add_train_arguments(sub.add_parser(
        "train", parents=[cfg, training],
        help="train the residual model or the black-box baseline, or a sweep"))
    add_run_arguments(sub.add_parser(
        "run", parents=[cfg, training],
        help="the main job: generate, train both models, evaluate, report"))
    add_evaluate_arguments(sub.add_parser(
        "evaluate", help="evaluate trained runs: errors vs horizon, baselines, report"))
    add_label_arguments(sub.add_parser(
        "label", help="perception labels of an RGB-D recording, or relabel a simulated dataset"))
    add_control_arguments(sub.add_parser(
        "control", parents=[cfg],
        help="closed-loop control episodes: planners on learned models, the oracle"))
    b = sub.add_parser("bench", help="run the benchmarks (benchmarks/bench_*.py)")
    b.add_argument("--only", default=None,
                   help="comma-separated benchmark names, e.g. sim,render (default: all)")
    b.add_argument("--out", type=Path, default=None, help="write the combined JSON here")
    b.add_argument("--size", choices=("small", "full"), default=None,
                   help="problem sizes (default: full on GPU, small on CPU)")
    return p


def command_config(args: argparse.Namespace) -> tuple[Config, str]:
    """(the Config, its name) of a command's arguments: --preset or --config, then --set, then
    the command's own settings (--steps, --seed, --model, generate's sizes).

    Raises:
      UsageError: one line naming the option.
    """
    with as_usage_errors():
        cfg = resolve(args.preset, args.config, args.overrides)
        name = args.config.stem if args.config is not None else args.preset
        train = {k: v for k, v in (("steps", getattr(args, "steps", None)),
                                   ("seed", getattr(args, "seed", None))) if v is not None}
        if train:
            cfg = cfg.replace(train=dataclasses.replace(cfg.train, **train))
        if getattr(args, "model", None) is not None:
            cfg = cfg.replace(model=dataclasses.replace(cfg.model, kind=args.model))
        data = {k: v for k, v in (("n_traj", getattr(args, "n_traj", None)),
                                  ("n_frames", getattr(args, "n_frames", None)),
                                  ("seed", getattr(args, "data_seed", None)),
                                  ("shard_traj", getattr(args, "chunk", None))) if v is not None}
        if data:
            cfg = cfg.replace(data=dataclasses.replace(cfg.data, **data))
    return cfg, name


def _run_dirs(args: argparse.Namespace, config: Config, name: str
              ) -> list[tuple[Path, Config]]:
    """(run directory, its Config) of every run `train` or `run` will write, as those commands
    place them (train_command's and run_command's defaults)."""
    if args.command == "run":
        out = args.out if args.out is not None else Path("runs") / name
        return [(out / k, config.replace(model=dataclasses.replace(config.model, kind=k)))
                for k in MODEL_KINDS]
    out = (args.out if args.out is not None
           else Path("runs") / f"train-{name}-{config.model.kind}")
    if not args.sweep:
        return [(out, config)]
    configs = sweep_configs(config, parse_sweep(args.sweep, base_seed=config.train.seed))
    return [(out / run_name(i), c) for i, c in enumerate(configs)]


def check_training_input(args: argparse.Namespace, config: Config, name: str) -> None:
    """The input checks of `train` and `run` that the trainer makes only after building its
    data: argument combinations, the sweep, held-out trajectories, and run directories that
    hold a checkpoint (of another configuration, or with --no-resume).

    Raises:
      UsageError: naming the option or the directory.
    """
    if args.command == "train":
        if args.stream and args.data is None:
            raise UsageError("--stream needs --data DIR")
        if args.data is not None and not args.data.is_dir():
            raise UsageError(f"--data: no such directory {str(args.data)!r}")
        if args.processes is not None and not args.sweep:
            raise UsageError("--processes needs --sweep (the runs to start)")
    if config.data.eval_traj == 0:
        raise UsageError("data.eval_traj=0: training needs held-out trajectories")
    resume = not getattr(args, "no_resume", False)
    with as_usage_errors():
        dirs = _run_dirs(args, config, name)
    for d, c in dirs:
        if not ckpt.checkpoint_path(d).exists():
            continue
        if not resume:
            raise UsageError(f"run_dir {d} already holds a checkpoint; resume it or choose "
                             f"another directory")
        old = ckpt.read_config(d) if (d / ckpt.CONFIG_FILE).exists() else None
        if old is not None and ckpt.shapes_differ(old, c):
            raise UsageError(f"run_dir {d} holds a run with a different configuration "
                             f"({', '.join(ckpt.shapes_differ(old, c))}); choose another "
                             f"directory")


def _cmd_generate(args: argparse.Namespace, config: Config) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = generate_dataset(config, args.out, preview=args.preview, resume=not args.no_resume,
                             progress=not args.no_progress)
    for w in caught:
        print(f"contactjax: warning: {w.message}", file=sys.stderr)
    c = m["train_counts"]
    print(f"wrote {c['n_traj']} training + {m['eval_counts']['n_traj']} held-out trajectories x "
          f"{config.data.n_frames} frames ({config.render.width}x{config.render.height}) to "
          f"{args.out}; {c['n_excluded']} flagged by the sim; object visible in "
          f"{c['visible_fraction']:.1%} of frames"
          + ("; preview.png, preview.gif" if args.preview else ""))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    # benchmarks/ is a sibling package, imported only for this command
    from benchmarks.runner import run_all, selection

    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    with as_usage_errors():
        selection(only, args.size)
    result = run_all(only=only, size=args.size, out=args.out)
    return 0 if not result["failed"] else 1


def compile_cache_dir(env: dict[str, str], configured: str | None) -> str | None:
    """Where the CLI points JAX's compilation cache (None: leave JAX as it is).

    A cache JAX already has (`configured`, e.g. from JAX_COMPILATION_CACHE_DIR) is kept;
    otherwise $CONTACTJAX_COMPILE_CACHE ("off": none) or ~/.cache/contactjax/jax.
    """
    if configured:
        return None
    choice = env.get("CONTACTJAX_COMPILE_CACHE", "")
    if choice.lower() in ("off", "0", "none"):
        return None
    return choice or str(Path.home() / ".cache" / "contactjax" / "jax")


def _use_compile_cache() -> None:
    path = compile_cache_dir(dict(os.environ), jax.config.jax_compilation_cache_dir)
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", path)


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "bench":
        return _cmd_bench(args)
    _use_compile_cache()
    if args.command == "evaluate":
        return evaluate_command(args)
    if args.command == "label":
        return label_command(args)
    if args.command == "control":
        return control_command(args)
    config, name = command_config(args)
    if args.command == "generate":
        return _cmd_generate(args, config)
    with as_usage_errors(ValueError):
        parallel.initialize(args.coordinator, args.num_processes, args.process_id)
    check_training_input(args, config, name)
    if args.command == "train":
        return train_command(args, config, name)
    return run_command(args, config, name)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `contactjax` console script; returns the exit status.

    The user's input errors (`INPUT_ERRORS`) print one line and return 2; any other exception
    propagates with its traceback (the interpreter then exits with status 1).
    """
    try:
        return _dispatch(build_parser().parse_args(argv))
    except INPUT_ERRORS as e:
        print(f"contactjax: error: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("contactjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
