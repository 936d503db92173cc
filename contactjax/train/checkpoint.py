"""The run directory: config.json, checkpoint.ckpt, best.ckpt, metrics.jsonl.

    run_dir/
      config.json        the full `Config` of the run (contactjax.config JSON)
      checkpoint.ckpt    the latest good `TrainState` (contactjax.nn.serialize format); its
                         metadata: {"step", "config" (JSON text), "model_kind", "status"}
      best.ckpt          the `TrainState` at the evaluation with the lowest weighted held-out
                         loss so far; metadata as above plus "eval_loss" and "heldout" (the
                         held-out set's settings, `HELDOUT_FIELDS`, that loss was measured on)
      metrics.jsonl      one JSON object per line (contactjax/train/metrics_log.py)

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

import numpy as np

from contactjax._files import atomic_write_text
from contactjax._types import PyTree
from contactjax.config import Config
from contactjax.model.api import BEST_FILE, CHECKPOINT_FILE, CONFIG_FILE, checkpoint_file
from contactjax.nn import serialize
from contactjax.train.metrics_log import METRICS_FILE
from contactjax.train.step import tree_all_finite


def checkpoint_path(run_dir: str | Path, which: str = "latest") -> Path:
    """run_dir/checkpoint.ckpt ("latest") or run_dir/best.ckpt ("best")."""
    return Path(run_dir) / checkpoint_file(which)


def save_checkpoint(run_dir: str | Path, state: PyTree, config: Config,
                    status: str = "running", *, eval_loss: float | None = None) -> Path:
    """Writes `state` (one run's TrainState, host or device arrays) to run_dir/checkpoint.ckpt,
    or, given the held-out `eval_loss` it reached, to run_dir/best.ckpt.

    Raises:
      ValueError: if the state's parameters or optimizer state are not finite (a diverged state
        must never replace the last good checkpoint).
    """
    if not bool(tree_all_finite((state.params, state.opt_state))):
        raise ValueError(f"save_checkpoint: refusing to write a non-finite state to {run_dir} "
                         f"(the last good checkpoint is kept)")
    meta = {"step": int(np.asarray(state.step)), "config": config.to_json(),
            "model_kind": config.model.kind, "status": status}
    if eval_loss is None:
        return serialize.save(checkpoint_path(run_dir), state, meta)
    meta.update(eval_loss=float(eval_loss), heldout=heldout_settings(config))
    return serialize.save(checkpoint_path(run_dir, "best"), state, meta)


def best_loss_to_beat(run_dir: str | Path, step: int, config: Config) -> float:
    """The held-out loss a run resumed at `step` must beat to replace its best.ckpt.

    inf (the next evaluation writes a new best.ckpt) when there is none, when it was written
    past `step` (after the checkpoint the run resumes from: that evaluation is run again), or
    when it was measured on another held-out set.
    """
    path = checkpoint_path(run_dir, "best")
    if not path.exists():
        return float("inf")
    meta = serialize.load_metadata(path)
    if (meta.get("step", step + 1) > step or "eval_loss" not in meta
            or meta.get("heldout") != heldout_settings(config)):
        return float("inf")
    return float(meta["eval_loss"])


def load_checkpoint(run_dir: str | Path, template: PyTree | None = None,
                    which: str = "latest") -> tuple[PyTree, dict]:
    """(state, metadata) from run_dir/checkpoint.ckpt (or best.ckpt for which="best"); with a
    template, its exact structure.

    Raises:
      FileNotFoundError: no checkpoint there.
      contactjax.nn.CheckpointError (ValueError): a corrupt file or one that does not match
        the template (e.g. another model size).
    """
    return serialize.load(checkpoint_path(run_dir, which), template)


def write_config(run_dir: str | Path, config: Config) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / CONFIG_FILE
    atomic_write_text(path, config.to_json())
    return path


def read_config(run_dir: str | Path) -> Config:
    return Config.load(Path(run_dir) / CONFIG_FILE)


# Settings a resumed run may change: the step count, the cadence, and the held-out set (which
# trajectories and windows are evaluated, never what is trained: the held-out pool has its own
# key). A changed held-out set is logged by the trainer (`heldout_changes`).
RESUME_FREE = {"data": ("eval_traj",),
               "train": ("steps", "eval_every", "checkpoint_every", "eval_batches")}
HELDOUT_FIELDS = (("data", "eval_traj"), ("train", "eval_batches"))


def shapes_differ(a: Config, b: Config) -> list[str]:
    """The stage configs whose change makes a checkpoint of `a` unusable for `b` (or unfair).

    Everything but `RESUME_FREE` (the step count, the eval/checkpoint cadence and the held-out
    set's size) must match to resume.
    """
    ja, jb = json.loads(a.to_json()), json.loads(b.to_json())
    out = []
    for name in ("sim", "render", "data", "ode", "model", "train"):
        sa, sb = dict(ja[name]), dict(jb[name])
        for k in RESUME_FREE.get(name, ()):
            sa.pop(k, None)
            sb.pop(k, None)
        if sa != sb:
            out.append(name)
    return out


def heldout_settings(config: Config) -> dict[str, Any]:
    """{"stage.field": value} of the settings that pick the held-out set."""
    return {f"{stage}.{k}": getattr(getattr(config, stage), k) for stage, k in HELDOUT_FIELDS}


def heldout_changes(a: Config, b: Config) -> dict[str, list[Any]]:
    """{"stage.field": [old, new]} for the held-out set's settings that differ from a to b."""
    old, new = heldout_settings(a), heldout_settings(b)
    return {k: [old[k], new[k]] for k in old if old[k] != new[k]}


__all__ = ["BEST_FILE", "CHECKPOINT_FILE", "CONFIG_FILE", "METRICS_FILE", "best_loss_to_beat",
           "checkpoint_path", "heldout_changes", "heldout_settings", "load_checkpoint",
           "read_config", "save_checkpoint", "shapes_differ", "write_config"]
