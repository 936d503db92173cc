"""Copies a trained run's model into the package as a shipped model, `contactjax.load(NAME)`.

    python experiments/ship_model.py RUN_DIR NAME [--checkpoint best|latest] [--max-mb 10]

Writes contactjax/shipped/NAME/config.json and checkpoint.ckpt: the parameters only (a
training checkpoint also holds the optimizer's moments, twice the parameters again), so the
two shipped paper-preset models stay well under the package's 20 MB. The shipped models are
trained by `contactjax run --preset paper` (benchmarks/RESULTS.md, "Still to measure").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from contactjax.config import Config
from contactjax.model import api


def ship(run_dir: str | Path, name: str, which: str = "best", max_mb: float = 10.0,
         root: Path = api.SHIPPED_DIR) -> Path:
    """Writes root/name/{config.json, checkpoint.ckpt} from run_dir's `which` checkpoint."""
    if not name or Path(name).name != name or name.startswith("."):
        raise ValueError(f"name: expected a bare directory name, got {name!r}")
    model = api.load(run_dir, which)
    config = Config.load(Path(run_dir) / api.CONFIG_FILE)
    out = Path(root) / name
    api.save(model, out, config)
    if _megabytes(out) > max_mb:
        raise ValueError(f"{out}: {_megabytes(out):.1f} MB exceeds --max-mb {max_mb}")
    return out


def _megabytes(directory: Path) -> float:
    return sum(f.stat().st_size for f in directory.iterdir()) / 2**20


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("name")
    p.add_argument("--checkpoint", choices=sorted(api.CHECKPOINTS), default="best")
    p.add_argument("--max-mb", type=float, default=10.0)
    a = p.parse_args(argv)
    try:
        out = ship(a.run_dir, a.name, a.checkpoint, a.max_mb)
    except (OSError, ValueError) as e:
        print(f"ship_model: error: {e}", file=sys.stderr)
        return 2
    print(f"{out}: {_megabytes(out):.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
