"""The `contactjax` command line.

    contactjax generate --preset quick --out DIR [--config FILE] [--n-traj N] [--n-frames T]
                        [--seed S] [--chunk C] [--overwrite]
    contactjax bench [--only sim,render,...] [--out FILE] [--size small|full]

Bad arguments print one line `contactjax: error: ...` and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors on one line (no usage block) with exit status 2."""

    def error(self, message: str):
        raise _UsageError(message)


class _UsageError(Exception):
    pass


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= v < 2**31:
        raise argparse.ArgumentTypeError(f"expected a seed in [0, 2^31), got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from contactjax.config import PRESETS

    p = _Parser(prog="contactjax", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    g = sub.add_parser("generate", help="simulate trajectories and write them to a directory")
    g.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help="configuration preset (default: quick)")
    g.add_argument("--config", type=Path, default=None,
                   help="a Config JSON file (overrides --preset)")
    g.add_argument("--out", type=Path, required=True, help="output directory")
    g.add_argument("--n-traj", type=_positive_int, default=None,
                   help="trajectories (default: the config's data.n_traj)")
    g.add_argument("--n-frames", type=_positive_int, default=None,
                   help="frames per trajectory (default: the config's data.n_frames)")
    g.add_argument("--seed", type=_seed, default=0, help="PRNG seed (default 0)")
    g.add_argument("--chunk", type=_positive_int, default=None,
                   help="trajectories per file (default: the config's data.shard_traj)")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="run the benchmarks (benchmarks/bench_*.py)")
    b.add_argument("--only", default=None,
                   help="comma-separated benchmark names, e.g. sim,render (default: all)")
    b.add_argument("--out", type=Path, default=None, help="write the combined JSON here")
    b.add_argument("--size", choices=("small", "full"), default=None,
                   help="problem sizes (default: full on GPU, small on CPU)")
    return p


def _load_config(args) -> Any:
    from contactjax.config import Config, preset

    if args.config is not None:
        if not args.config.is_file():
            raise ValueError(f"--config: no such file {str(args.config)!r}")
        try:
            return Config.load(args.config)
        except (ValueError, TypeError) as e:
            raise ValueError(f"--config {str(args.config)!r}: {e}") from e
    return preset(args.preset)


def generate(config, out: str | Path, *, n_traj: int | None = None, n_frames: int | None = None,
             seed: int = 0, chunk: int | None = None, overwrite: bool = False,
             progress: bool = True) -> Path:
    """Simulates `n_traj` trajectories in chunks and writes them to `out` (see contactjax.sim.io).

    Every chunk is one `simulate` call of the same shape (one compiled program); the last chunk is
    simulated full size and truncated. Chunk k uses key fold_in(PRNGKey(seed), k).

    Args:
      config: a Config; n_traj / n_frames / chunk default to config.data's n_traj, n_frames and
        shard_traj.
      out: output directory.
      seed: PRNG seed; overwrite: replace an existing dataset; progress: show a tqdm bar.

    Returns:
      The manifest's path.

    Raises:
      ValueError: bad sizes, or `out` already holds a dataset and overwrite is False.
    """
    import jax
    from tqdm import tqdm

    from contactjax.sim.io import TrajectoryWriter
    from contactjax.sim.rollout import simulate

    n_traj = config.data.n_traj if n_traj is None else n_traj
    n_frames = config.data.n_frames if n_frames is None else n_frames
    chunk = min(config.data.shard_traj if chunk is None else chunk, n_traj)
    for name, v in (("n_traj", n_traj), ("n_frames", n_frames), ("chunk", chunk)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}={v!r} is invalid; expected an integer >= 1")
    writer = TrajectoryWriter(out, config, overwrite=overwrite)
    key = jax.random.PRNGKey(seed)
    n_chunks = -(-n_traj // chunk)
    with tqdm(total=n_traj, unit="traj", desc="simulate", disable=not progress) as bar:
        for k in range(n_chunks):
            traj = simulate(jax.random.fold_in(key, k), config.sim, chunk, n_frames,
                            on_failure="ignore")
            take = min(chunk, n_traj - k * chunk)
            if take < chunk:
                traj = traj._replace(**{f: getattr(traj, f)[:take]
                                        for f in traj._fields if f != "time"})
            writer.write(jax.device_get(traj))
            bar.update(take)
    path = writer.close(seed=seed, chunk_traj=chunk)
    from contactjax.sim.io import read_manifest

    s = read_manifest(out)["summary"]
    if s["ok"] < s["total"]:
        print(f"contactjax: warning: {s['total'] - s['ok']} of {s['total']} trajectories flagged "
              f"(nan={s['nan']}, blowup={s['blowup']}, off_table={s['off_table']}); kept with "
              "their status in the dataset", file=sys.stderr)
    return path


def _cmd_generate(args) -> int:
    config = _load_config(args)
    path = generate(config, args.out, n_traj=args.n_traj, n_frames=args.n_frames, seed=args.seed,
                    chunk=args.chunk, overwrite=args.overwrite, progress=not args.no_progress)
    from contactjax.sim.io import read_manifest

    m = read_manifest(path.parent)
    print(f"wrote {m['n_traj']} trajectories x {m['n_frames']} frames to {path.parent} "
          f"({len(m['chunks'])} chunks; contact in {m['contact_fraction']:.1%} of frames)")
    return 0


def _cmd_bench(args) -> int:
    from benchmarks.runner import run_all

    only = None
    if args.only:
        only = [s.strip() for s in args.only.split(",") if s.strip()]
    result = run_all(only=only, size=args.size, out=args.out)
    return 0 if not result["failed"] else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `contactjax` console script; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command == "generate":
            return _cmd_generate(args)
        if args.command == "bench":
            return _cmd_bench(args)
    except _UsageError as e:
        print(f"contactjax: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, TypeError, OSError) as e:
        print(f"contactjax: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("contactjax: interrupted", file=sys.stderr)
        return 130
    return EXIT_USAGE  # pragma: no cover - argparse requires a command


if __name__ == "__main__":
    sys.exit(main())
