"""The run directory: config.json, checkpoint.ckpt, metrics.jsonl.

    run_dir/
      config.json        the full `Config` of the run (contactjax.config JSON)
      checkpoint.ckpt    the latest good `TrainState` (contactjax.nn.serialize format); its
                         metadata: {"step", "config" (JSON text), "model_kind", "status"}
      metrics.jsonl      one JSON object per line: {"kind": "train" | "eval" | "event", "step"}
      report.md / *.png  (the main job only)

`load_checkpoint(run_dir)` without a template returns the state as nested dicts: the model
parameters are `tree["params"]` (what `contactjax.load(run_dir)` needs). A sweep writes one such
directory per run: `run_dir/run_000/`, ...

A checkpoint is written atomically (serialize.save: temp file, fsync, rename), and
`save_checkpoint` refuses a state with non-finite parameters, so a good checkpoint is never
replaced by a diverged one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from contactjax._files import atomic_write_text
from contactjax._types import PyTree
from contactjax.config import Config
from contactjax.nn import serialize

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.ckpt"
METRICS_FILE = "metrics.jsonl"


def checkpoint_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINT_FILE


def _all_finite(tree: PyTree) -> bool:
    for x in jax.tree_util.tree_leaves(tree):
        a = np.asarray(x)
        if np.issubdtype(a.dtype, np.inexact) and not np.all(np.isfinite(a)):
            return False
    return True


def save_checkpoint(run_dir: str | Path, state: PyTree, config: Config,
                    status: str = "running") -> Path:
    """Writes `state` (one run's TrainState, host or device arrays) to run_dir/checkpoint.ckpt.

    Raises:
      ValueError: if the state's parameters or optimizer state are not finite (a diverged state
        must never replace the last good checkpoint).
    """
    if not _all_finite((state.params, state.opt_state)):
        raise ValueError(f"save_checkpoint: refusing to write a non-finite state to {run_dir} "
                         f"(the last good checkpoint is kept)")
    meta = {"step": int(np.asarray(state.step)), "config": config.to_json(),
            "model_kind": config.model.kind, "status": status}
    return serialize.save(checkpoint_path(run_dir), state, meta)


def load_checkpoint(run_dir: str | Path, template: PyTree | None = None) -> tuple[PyTree, dict]:
    """(state, metadata) from run_dir/checkpoint.ckpt; with a template, its exact structure.

    Raises:
      FileNotFoundError: no checkpoint there.
      contactjax.nn.CheckpointError (ValueError): a corrupt file or one that does not match
        the template (e.g. another model size).
    """
    return serialize.load(checkpoint_path(run_dir), template)


def write_config(run_dir: str | Path, config: Config) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CONFIG_FILE
    atomic_write_text(path, config.to_json())
    return path


def read_config(run_dir: str | Path) -> Config:
    return Config.load(Path(run_dir) / CONFIG_FILE)


def shapes_differ(a: Config, b: Config) -> list[str]:
    """The stage configs whose change makes a checkpoint of `a` unusable for `b` (or unfair).

    Everything but the TrainConfig's step count and cadence must match to resume.
    """
    out = [name for name in ("sim", "render", "data", "ode", "model") if getattr(a, name) !=
           getattr(b, name)]
    ta, tb = json.loads(a.to_json())["train"], json.loads(b.to_json())["train"]
    for k in ("steps", "eval_every", "checkpoint_every"):
        ta.pop(k, None)
        tb.pop(k, None)
    if ta != tb:
        out.append("train")
    return out


def describe(meta: dict[str, Any]) -> str:
    return f"step {meta.get('step')} ({meta.get('model_kind')}, {meta.get('status')})"


__all__ = ["CHECKPOINT_FILE", "CONFIG_FILE", "METRICS_FILE", "checkpoint_path",
           "load_checkpoint", "read_config", "save_checkpoint", "shapes_differ",
           "write_config"]
