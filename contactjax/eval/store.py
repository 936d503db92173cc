"""Per-run results stored as they are computed (out/per_run/), so that an interrupted
evaluation resumes: a stored result is reused only for the same run directory, checkpoint,
step and EvalConfig (and result format version)."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from contactjax._files import atomic_write_bytes
from contactjax.config import EvalConfig
from contactjax.eval.results import RunEvaluation
from contactjax.eval.runs import LoadedRun

_RESULT_VERSION = 2


def _result_paths(out: Path, run: LoadedRun) -> tuple[Path, Path]:
    stem = run.name.replace("/", "__")
    return out / "per_run" / f"{stem}.json", out / "per_run" / f"{stem}.video.npz"


def _result_key(run: LoadedRun, ecfg: EvalConfig) -> dict[str, Any]:
    """What a stored per-run result must match to be reused."""
    return json.loads(json.dumps({"version": _RESULT_VERSION, "path": str(run.path.resolve()),
                                  "checkpoint": run.checkpoint, "step": run.step,
                                  "eval": dataclasses.asdict(ecfg)},
                                 default=str))


def save_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig, res: RunEvaluation) -> None:
    """Writes one run's result (atomically) so an interrupted evaluation loses nothing."""
    js, npz = _result_paths(out, run)
    js.parent.mkdir(parents=True, exist_ok=True)
    if res.video is not None:
        buf = io.BytesIO()
        np.savez(buf, rgb=res.video["rgb"], **{f"{g}.{k}": v for g in ("gt", "pred")
                                               for k, v in res.video[g].items()})
        atomic_write_bytes(npz, buf.getvalue())
    body = {"key": _result_key(run, ecfg), "result": res.to_json()}  # NaN kept as NaN
    atomic_write_bytes(js, json.dumps(body).encode())


def load_run_result(out: Path, run: LoadedRun, ecfg: EvalConfig) -> RunEvaluation | None:
    """A stored result of this run at this step under this EvalConfig, or None."""
    js, npz = _result_paths(out, run)
    try:
        stored = json.loads(js.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if stored.get("key") != _result_key(run, ecfg):
        return None
    res = RunEvaluation.from_json(stored["result"])
    if ecfg.video and npz.exists():
        with np.load(npz) as z:
            video: dict[str, Any] = {"rgb": z["rgb"], "gt": {}, "pred": {}}
            for name in z.files:
                if "." in name:
                    group, key = name.split(".", 1)
                    video[group][key] = z[name]
        res.video = video
    return res


__all__ = ["load_run_result", "save_run_result"]
