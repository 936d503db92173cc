"""Copies a trained run's model into the package as a shipped model, `contactjax.load(NAME)`.

    python experiments/ship_model.py RUN_DIR NAME [--checkpoint best|latest] [--max-mb 10]
        [--job JOB_DIR]

Writes contactjax/shipped/NAME/config.json and checkpoint.ckpt: the parameters only (a
training checkpoint also holds the optimizer's moments, twice the parameters again), so a
shipped model stays well under 10 MB. With `--job` (the directory of the `contactjax run`
that trained RUN_DIR, default RUN_DIR's parent when it holds a summary.json and a
results.json) it also writes the model card (`contactjax.eval.card`): card.json and
README.md with the job's command, commit, seeds, wall time and held-out numbers, and the
check that tests/test_shipped.py runs again. The cpu models are trained by `contactjax run
--preset cpu`, the paper models by `contactjax run --preset paper`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactjax.config import Config
from contactjax.eval.card import card_check, make_card, write_card
from contactjax.eval.runs import load_run
from contactjax.model import api

JOB_FILES = ("summary.json", "results.json")


def ship(run_dir: str | Path, name: str, which: str = "best", max_mb: float = 10.0,
         root: Path = api.SHIPPED_DIR, job: str | Path | None = None) -> Path:
    """Writes root/name/{config.json, checkpoint.ckpt} from run_dir's `which` checkpoint, and
    the model card from the job directory `job` (default: run_dir's parent if it is one)."""
    if not name or Path(name).name != name or name.startswith("."):
        raise ValueError(f"name: expected a bare directory name, got {name!r}")
    model = api.load(run_dir, which)
    config = Config.load(Path(run_dir) / api.CONFIG_FILE)
    out = Path(root) / name
    api.save(model, out, config)
    job = _job_dir(run_dir, job)
    if job is not None:
        write_card(out, _card(name, out, job))
    if _megabytes(out) > max_mb:
        raise ValueError(f"{out}: {_megabytes(out):.1f} MB exceeds --max-mb {max_mb}")
    return out


def _job_dir(run_dir: str | Path, job: str | Path | None) -> Path | None:
    """The training job's directory: `job`, else run_dir's parent if it holds a job's files."""
    candidate = Path(job) if job is not None else Path(run_dir).resolve().parent
    have = all((candidate / f).is_file() for f in JOB_FILES)
    if job is not None and not have:
        raise ValueError(f"--job {job}: expected {' and '.join(JOB_FILES)} of a `contactjax "
                         f"run` there")
    return candidate if have else None


def _card(name: str, shipped: Path, job: Path) -> dict:
    """The card of the model just written to `shipped`, from the job's summary and results."""
    summary = json.loads((job / "summary.json").read_text())
    results = json.loads((job / "results.json").read_text())
    run = load_run(shipped, name)
    return make_card(name, run, summary, results, card_check(run))


def _megabytes(directory: Path) -> float:
    return sum(f.stat().st_size for f in directory.iterdir()) / 2**20


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("name")
    p.add_argument("--checkpoint", choices=sorted(api.CHECKPOINTS), default="best")
    p.add_argument("--max-mb", type=float, default=10.0)
    p.add_argument("--job", type=Path, default=None,
                   help="the `contactjax run` directory that trained RUN_DIR (default: its "
                        "parent, when it holds summary.json and results.json)")
    a = p.parse_args(argv)
    try:
        out = ship(a.run_dir, a.name, a.checkpoint, a.max_mb, job=a.job)
    except (OSError, ValueError) as e:
        print(f"ship_model: error: {e}", file=sys.stderr)
        return 2
    print(f"{out}: {_megabytes(out):.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
