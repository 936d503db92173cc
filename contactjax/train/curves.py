"""When did a run converge? Time-to-convergence read from a run's metrics.jsonl.

    python -m contactjax.train.curves RUN_DIR [RUN_DIR ...] [--tol 0.02] [--json FILE]

A run converged in a held-out term (eval records) at the first evaluation from which every later
evaluation stays within `tol` (relative) of the best value the run reached. That alone would call
any run converged at its end, so a run whose last quarter of evaluations still improved on the
best of the earlier ones by more than `tol` is reported as still improving, not converged; one
whose final evaluation is worse than its best by more than `tol` has no such evaluation and is
reported as rose, not converged; and a run with fewer than `MIN_EVALS` evaluations of a term
is not judged at all. The row "all" is the last of the terms' convergence steps, when every
reconstruction and dynamics term converged (the total and the contact term are left out of it:
a contact classifier that over-fits raises both while the model still improves). The row
"model_sum" judges the objective of those five terms, their sum with the run's loss weights
(config.json; 1 without it): the terms trade against each other (a sharper reconstruction can
cost latent predictability), so the sum may settle while a term still moves.

A resumed run whose held-out set was changed (a "heldout_changed" event: another
DataConfig.eval_traj or TrainConfig.eval_batches) is judged on the evaluations after its last
change only, as earlier ones measured other trajectories; a term converged at the first of
those evaluations converged there *at the latest* (`heldout_since` gives the step).

Wall time is the trainer's own clock, stitched over resumed segments: each process logs the
seconds it spent making its data (a "data" event: simulating and rendering the pool, or reading
it from disk), its compile time (a "compiled" event) and `wall_s` from the start of its training
loop (evaluations included). The time of step s is the sum of the earlier segments' data,
compile and last `wall_s` times plus this segment's data and compile times and `wall_s`
(linearly interpolated between train records). Start-up outside these (imports, the device's
initialisation) is not counted. Runs of one sweep share their program, so each run's clock is
the sweep's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contactjax.config import LossWeights
from contactjax.train import checkpoint as ckpt
from contactjax.train.metrics_log import read_metrics

TERMS = ("loss", "dynamics", "mask_m", "mask_e", "flow_m", "flow_e", "contact")
MODEL_TERMS = ("dynamics", "mask_m", "mask_e", "flow_m", "flow_e")  # the row "all"
MIN_EVALS = 4


def wall_clock(records: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(steps, seconds) of every train record, on one clock across resumed segments.

    Args:
      records: all records of a metrics.jsonl in file order (`read_metrics(path, None)`).
    """
    steps, secs = [], []
    offset = 0.0  # finished segments' time
    seg_start, seg_last = 0.0, 0.0  # this segment's data + compile time, its loop time
    data_s = 0.0  # a "data" event comes before its segment's "compiled" event
    for r in records:
        if r.get("kind") == "event" and r.get("event") == "data":
            data_s += float(r.get("data_s", 0.0))
        elif r.get("kind") == "event" and r.get("event") == "compiled":
            offset += seg_start + seg_last  # a new process starts a new segment
            seg_start, seg_last = data_s + float(r.get("compile_s", 0.0)), 0.0
            data_s = 0.0
        elif r.get("kind") == "train" and "wall_s" in r:
            seg_last = float(r["wall_s"])
            steps.append(int(r["step"]))
            secs.append(offset + seg_start + seg_last)
    return np.asarray(steps, np.int64), np.asarray(secs, np.float64)


def _model_weights(run_dir: Path) -> dict[str, float]:
    """The run's loss weights of MODEL_TERMS (from config.json; 1 when there is none)."""
    has = (run_dir / ckpt.CONFIG_FILE).exists()
    w = ckpt.read_config(run_dir).train.loss_weights if has else LossWeights()
    return {k: float(getattr(w, k)) for k in MODEL_TERMS}


def converged_at(steps: Sequence[int], values: Sequence[float], tol: float
                 ) -> dict[str, Any]:
    """Convergence of one held-out curve (lower is better).

    Returns {"step": first step from which every value is within tol of the best (None if the
    curve is too short or non-finite, or if its final value is not within tol of the best),
    "best", "final", "still_improving": the last quarter of the evaluations improved on the
    earlier best by more than tol, "rose": the final value is above the best by more than tol
    (the curve got worse after its best: over-fitting, or drift of what it measures)}.

    Raises:
      ValueError: tol not in (0, 1), or steps and values of different lengths.
    """
    if not 0.0 < tol < 1.0:
        raise ValueError(f"tol: expected a relative tolerance in (0, 1), got {tol}")
    s = np.asarray(steps, np.int64)
    v = np.asarray(values, np.float64)
    if s.shape != v.shape or s.ndim != 1:
        raise ValueError(f"steps and values: expected equal 1-d lengths, got {s.shape} and "
                         f"{v.shape}")
    if len(v) < 2 or not np.all(np.isfinite(v)):
        return {"step": None, "best": None, "final": None, "still_improving": None,
                "rose": None}
    best = float(v.min())
    within = v <= best + tol * abs(best)
    q = max(1, len(v) // 4)
    early_best = float(v[:-q].min())
    still = bool(early_best - float(v[-q:].min()) > tol * abs(early_best))
    rose = not bool(within[-1])
    # first index from which every later value is within tol of the best (none if it rose)
    tail_ok = np.flip(np.cumprod(np.flip(within)).astype(bool))
    first = None if rose else int(s[int(np.argmax(tail_ok))])
    return {"step": first, "best": best, "final": float(v[-1]), "still_improving": still,
            "rose": rose}


def run_convergence(run_dir: str | Path, tol: float = 0.02,
                    terms: Sequence[str] = TERMS) -> list[dict[str, Any]]:
    """One row per held-out term of a run: convergence step, its wall time, best and final value
    (over the evaluations since the last held-out change, step `heldout_since`, if any).

    Raises:
      FileNotFoundError: no metrics.jsonl in run_dir.
      ValueError: it holds no eval records.
    """
    path = Path(run_dir) / ckpt.METRICS_FILE
    if not path.exists():
        raise FileNotFoundError(f"run_dir: no metrics.jsonl in {run_dir}")
    records = read_metrics(path, None)
    evals, since = _judged_evals(records, path)
    clock = wall_clock(records)
    t_steps, t_secs = clock
    total_s = float(t_secs[-1]) if len(t_secs) else math.nan
    # the columns every row ends with
    tail = {"last_step": int(t_steps[-1]) if len(t_steps) else 0,
            "total_minutes": total_s / 60.0, "heldout_since": since}
    weights = _model_weights(Path(run_dir))
    for r in evals:
        if all(isinstance(r.get(k), int | float) for k in MODEL_TERMS):
            r["model_sum"] = sum(weights[k] * float(r[k]) for k in MODEL_TERMS)
    rows = []
    for term in (*terms, "model_sum"):
        pts = [(int(r["step"]), float(r[term])) for r in evals
               if isinstance(r.get(term), int | float)]
        if pts:
            rows.append(_term_row(str(run_dir), term, pts, tol, clock, tail))
    model_rows = [r for r in rows if r["term"] in MODEL_TERMS]
    rows.sort(key=lambda r: r["term"] == "model_sum")  # after the terms, before "all"
    if model_rows:
        rows.append(_all_row(str(run_dir), model_rows, tail))
    return rows


def _judged_evals(records: list[dict[str, Any]], path: Path
                  ) -> tuple[list[dict[str, Any]], int | None]:
    """(the eval records after the last held-out change, that change's step or None).

    Raises:
      ValueError: there are none.
    """
    changed = [i for i, r in enumerate(records)
               if r.get("kind") == "event" and r.get("event") == "heldout_changed"]
    since = int(records[changed[-1]]["step"]) if changed else None
    evals = [r for r in records[(changed[-1] + 1 if changed else 0):] if r.get("kind") == "eval"]
    if not evals:
        raise ValueError(f"{path}: no eval records (the run evaluated nothing"
                         + ("" if since is None else
                            f" since its held-out set changed at step {since}") + ")")
    return evals, since


def _term_row(run: str, term: str, pts: list[tuple[int, float]], tol: float,
              clock: tuple[np.ndarray, np.ndarray], tail: dict[str, Any]) -> dict[str, Any]:
    """The row of one term from its (step, value) evaluations and the run's wall clock."""
    t_steps, t_secs = clock
    steps, vals = zip(*pts, strict=True)
    c = converged_at(steps, vals, tol)
    at = c["step"]
    wall = (float(np.interp(at, t_steps, t_secs)) if at is not None and len(t_steps)
            else None)
    converged = (None if len(pts) < MIN_EVALS or c["best"] is None
                 else c["still_improving"] is False and not c["rose"])
    return {"run": run, "term": term, "evals": len(pts), "converged": converged,
            "rose": c["rose"], "step": at, "minutes": None if wall is None else wall / 60.0,
            "best": c["best"], "final": c["final"], **tail}


def _all_row(run: str, model_rows: list[dict[str, Any]], tail: dict[str, Any]) -> dict[str, Any]:
    """The row "all": converged when every MODEL_TERMS row did, at the last of their steps."""
    flags = [r["converged"] for r in model_rows]
    done = all(f is True for f in flags)
    # the last term to converge sets the run's step and time
    last = max(model_rows, key=lambda r: r["step"]) if done else None
    return {"run": run, "term": "all", "evals": min(r["evals"] for r in model_rows),
            "converged": done if all(f is not None for f in flags) else None,
            "rose": any(r["rose"] is True for r in model_rows),
            "step": None if last is None else last["step"],
            "minutes": None if last is None else last["minutes"],
            "best": None, "final": None, **tail}


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--tol", type=float, default=0.02,
                   help="relative tolerance around the best held-out value (default 0.02)")
    p.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = p.parse_args(argv)
    rows = []
    for d in args.run_dirs:
        try:
            rows.extend(run_convergence(d, args.tol))
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
    cols = ["run", "term", "evals", "converged", "rose", "step", "minutes", "best", "final",
            "last_step", "total_minutes", "heldout_since"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps({"tol": args.tol, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
