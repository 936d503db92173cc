"""Trained runs to evaluate: a run directory (or a sweep's run_*/ children) loaded through
the public API, or parameters already in memory (`LoadedRun`)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from contactjax._types import PyTree
from contactjax.config import Config
from contactjax.model import api
from contactjax.model.model import ModelSpec
from contactjax.nn import serialize
from contactjax.train.checkpoint import checkpoint_path, read_config


@dataclass(frozen=True, eq=False)
class LoadedRun:
    """A trained model, its config and where it came from."""

    name: str
    path: Path
    config: Config
    spec: ModelSpec
    params: PyTree
    step: int
    checkpoint: str = "latest"  # which of the run's checkpoints: "latest" or "best"

    @property
    def kind(self) -> str:
        return self.config.model.kind

    @property
    def seed(self) -> int:
        return self.config.train.seed


def load_run(run_dir: str | Path, name: str | None = None,
             checkpoint: str = "latest") -> LoadedRun:
    """Loads a run directory through the public API (`contactjax.load`) plus its config.

    Args:
      run_dir: a run directory of `contactjax train`.
      name: the run's name in reports (default: the directory's name).
      checkpoint: "latest" (checkpoint.ckpt) or "best" (best.ckpt, the lowest held-out loss).

    Raises:
      FileNotFoundError: if the directory has no config.json or no such checkpoint.
      ValueError: a checkpoint that does not match its config (see `contactjax.load`), or an
        unknown `checkpoint`.
    """
    path = Path(run_dir)
    if not (path / api.CONFIG_FILE).exists():
        raise FileNotFoundError(f"{path}: not a run directory (no config.json); expected the "
                                f"output of `contactjax train`")
    model = api.load(path, checkpoint)
    meta = serialize.load_metadata(checkpoint_path(path, checkpoint))
    return LoadedRun(name=name or path.name, path=path, config=read_config(path),
                     spec=model.spec, params=model.params, step=int(meta.get("step", -1)),
                     checkpoint=checkpoint)


def expand_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories: each path itself if it holds config.json, else its run_*/ children.

    Raises:
      FileNotFoundError: if a path holds neither a run nor a sweep of runs.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / api.CONFIG_FILE).exists():
            out.append(p)
            continue
        kids = (sorted(c for c in p.glob("*") if (c / api.CONFIG_FILE).exists())
                if p.is_dir() else [])
        if not kids:
            raise FileNotFoundError(f"{p}: no config.json here or in its sub-directories; "
                                    f"expected a run directory of `contactjax train`")
        out += kids
    return out


def unique_names(dirs: Sequence[Path]) -> list[str]:
    """Each run's name in reports: its directory's, or parent/directory where two agree."""
    names = [d.name for d in dirs]
    if len(set(names)) == len(names):
        return names
    return [f"{d.parent.name}/{d.name}" for d in dirs]


__all__ = ["LoadedRun", "expand_run_dirs", "load_run", "unique_names"]
