"""Control results: per-(model, planner, task) summaries, results.json, report.md, plot, GIFs.

A summary aggregates a setup's episode records (closed_loop.run_episodes): the success rate with
its 95% Wilson score interval (Wilson 1927; the interval to use for a binomial proportion near
0 or 1, Brown, Cai & DasGupta 2001), the final position and yaw errors, the simulated time to
success, the one-step latent prediction error, and the planning wall time per replanning step
(median over steps, in ms and Hz, at the batch size it ran with).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contactjax._figures import pyplot, save_png
from contactjax._files import atomic_write_text

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile
DIAGNOSIS = ("step_obj_err_m", "model_outcome_err_m", "model_goal_err_m", "goal_decode_err_m",
             "mask_xy_err_m")

# mask colours in videos: manipulator blue, object orange, goal outline red
M_RGB = np.array([0.25, 0.45, 1.0])
E_RGB = np.array([1.0, 0.55, 0.1])
GOAL_RGB = np.array([255, 0, 40], np.uint8)


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (two-sided, z = 1.96 for 95%).

    Raises:
      ValueError: n < 1 or successes outside [0, n].
    """
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n and n >= 1, got "
                         f"successes={successes}, n={n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _stats(values: Sequence[float | None]) -> dict[str, float | int | None]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return {"mean": None, "median": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(v.size)}


def summarize(records: Sequence[dict], timings: Sequence[dict], setup: dict) -> dict[str, Any]:
    """The summary of one setup.

    Args:
      records: episode records (closed_loop.run_episodes, one per episode).
      timings: per batch {"batch": B, "plan_ms": [ms per replanning step], "compile_s"}.
      setup: {"model", "model_kind", "planner", "task", ...} copied into the summary.

    Raises:
      ValueError: no records.
    """
    n = len(records)
    if n == 0:
        raise ValueError("summarize: no episode records")
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson_interval(k, n)
    ms = [m for t in timings for m in t["plan_ms"]]
    med = float(np.median(ms)) if ms else None
    # metres to cm; a field older episode files lack counts as missing
    cm = lambda key: _stats([None if r.get(key) is None else 100 * r[key]  # noqa: E731
                             for r in records])
    return {
        **setup,
        "episodes": n, "successes": k, "success_rate": k / n, "success_rate_ci95": [lo, hi],
        "final_pos_err_cm": cm("final_pos_err_m"),
        "final_yaw_err_deg": _stats([r["final_yaw_err_deg"] for r in records]),
        "final_pusher_pos_err_cm": cm("final_pusher_pos_err_m"),
        "final_pusher_yaw_err_deg": _stats([r["final_pusher_yaw_err_deg"] for r in records]),
        "final_finger_err_deg": _stats([r["final_finger_err_deg"] for r in records]),
        # episode files written before the coverage rule have no coverage
        "final_coverage": _stats([r.get("final_coverage") for r in records]),
        "time_to_success_s": _stats([r["time_to_success_s"] for r in records]),
        "pred_err": _stats([r["pred_err"] for r in records]),
        # control/diagnose.py's measures (learned models on push tasks; older files lack them)
        **{f"{k[:-2]}_cm": cm(k) for k in DIAGNOSIS},
        "flagged": sum(int(r["status"] != 0) for r in records),
        "plan_ms_per_step": {"median": med,
                             "p90": float(np.percentile(ms, 90)) if ms else None,
                             "batch": max((t["batch"] for t in timings), default=None),
                             "n": len(ms)},
        "plan_hz": 1e3 / med if med else None,
        "compile_s": max((t["compile_s"] for t in timings), default=None),
        "success_times_s": sorted(r["time_to_success_s"] for r in records if r["success"]),
    }


def success_curve(summary: dict, times_s: np.ndarray) -> np.ndarray:
    """[len(times_s)] fraction of the setup's episodes that succeeded by each time."""
    t = np.asarray(summary["success_times_s"], np.float64)
    return np.array([(t <= x).sum() for x in times_s]) / summary["episodes"]


def label(s: dict) -> str:
    """'model / planner / task' of a summary."""
    return f"{s['model']} / {s['planner']} / {s['task']}"


def plot_success(path: Path, summaries: Sequence[dict]) -> Path:
    """success-vs-time plot (one line per setup) as a PNG."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.2))
    t_max = max(s["time_limit_s"] for s in summaries)
    times = np.linspace(0.0, t_max, 200)
    # a colour per setup (tab10's repeat after ten), a line style per task
    colors = plt.get_cmap("tab10" if len(summaries) <= 10 else "tab20")
    styles = {"push": "-", "push_pose": "--", "reach": ":"}
    for i, s in enumerate(summaries):
        ax.step(times, success_curve(s, times), where="post", label=label(s),
                color=colors(i % colors.N), linestyle=styles.get(s["task"], "-."))
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("fraction of episodes succeeded")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return save_png(fig, path, dpi=110)


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def write_report(out: Path, summaries: Sequence[dict], notes: Sequence[str] = ()) -> Path:
    """out/results.json, out/success_vs_time.png and out/report.md for the summaries."""
    out = Path(out)
    atomic_write_text(out / "results.json", json.dumps({"results": list(summaries)}, indent=2))
    plot_success(out / "success_vs_time.png", summaries)
    head = ("| model | planner | task | episodes | success (95% Wilson) | final pos err cm "
            "(median) | final yaw err deg (median) | final coverage (median) | time to success s "
            "(median) | plan ms/step (batch) | plan Hz | one-step latent err |")
    lines = ["# Closed-loop control", "", *notes, "", head, "|" + "---|" * (head.count("|") - 1)]
    for s in summaries:
        lo, hi = s["success_rate_ci95"]
        p = s["plan_ms_per_step"]
        lines.append(
            f"| {s['model']} | {s['planner']} | {s['task']} | {s['episodes']} | "
            f"{s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | "
            f"{_fmt(s['final_pos_err_cm']['median'])} | "
            f"{_fmt(s['final_yaw_err_deg']['median'], '.1f')} | "
            f"{_fmt(s['final_coverage']['median'], '.3f')} | "
            f"{_fmt(s['time_to_success_s']['median'])} | "
            f"{_fmt(p['median'], '.1f')} ({p['batch']}) | {_fmt(s['plan_hz'], '.1f')} | "
            f"{_fmt(s['pred_err']['mean'], '.3g')} |")
    lines += ["", "![success vs time](success_vs_time.png)", "",
              "Time to success is simulated time; plan ms/step is the host wall time of one "
              "batched replanning step (compile excluded). The one-step latent error is the "
              "mean squared difference between the latent the model predicted for the state "
              "after the executed actions and the encoding of the frames observed there.", ""]
    lines += _diagnosis_lines(summaries)
    gifs = sorted(p.relative_to(out) for p in (out / "gifs").glob("*/*.gif"))
    if gifs:
        lines += ["## Episodes", "",
                  "Each GIF: the camera view with the goal's outline (red), the true masks, "
                  "the model's predicted masks (manipulator blue, object orange), one frame per "
                  "replanning step.", ""]
        lines += [f"- [{g}]({g})" for g in gifs]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _diagnosis_lines(summaries: Sequence[dict]) -> list[str]:
    """report.md's section on why learned models failed (control/diagnose.py)."""
    rows = [s for s in summaries if "failure_classes" in s]
    if not rows:
        return []
    head = ("| model | planner | task | failures | sim | task (oracle failed too) | model "
            "(outcome mispredicted) | planner (outcome predicted) | unknown | one-step "
            "object err cm | model's outcome err cm | model's own distance to goal cm | goal "
            "decode err cm | mask centroid err cm |")
    lines = ["## Why the learned models failed", "",
             "Each failed episode, sorted by measurement (control/diagnose.py): the model "
             "predicts the executed actions open loop from the first observation; positions "
             "are the centroids of decoded object masks on the object's plane. *task*: the "
             "oracle failed from the same start too; else *model*: the model's prediction of "
             "the executed plan missed the true outcome by more than the task's tolerance; "
             "else *planner*: the model knew the plan fell short. Medians over all episodes. The "
             "one-step object error: at each replanning step, the object in the masks the "
             "model predicted for the state after the executed actions, against the true "
             "object there (an episode's mean). The mask centroid error is this measure's own "
             "error on the true masks.", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    for s in rows:
        c = s["failure_classes"]
        med = lambda k, s=s: _fmt(s.get(k, {}).get("median"))  # noqa: E731
        lines.append(
            f"| {s['model']} | {s['planner']} | {s['task']} | {s['episodes'] - s['successes']} "
            f"| {c['sim']} | {c['task']} | {c['model']} | {c['planner']} | {c['unknown']} | "
            f"{med('step_obj_err_cm')} | {med('model_outcome_err_cm')} | "
            f"{med('model_goal_err_cm')} | "
            f"{med('goal_decode_err_cm')} | {med('mask_xy_err_cm')} |")
    return lines + [""]


# ---------------------------------------------------------------------------- videos


def outline(mask: np.ndarray) -> np.ndarray:
    """[H, W] bool: the pixels of `mask` with a 4-neighbour outside it (its boundary)."""
    m = np.pad(mask, 1)
    inner = m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask & ~inner


def _masks_rgb(mask_m: np.ndarray, mask_e: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 picture of (soft) masks in [0, 1]."""
    img = (mask_m[..., None] * M_RGB + mask_e[..., None] * E_RGB)
    return (255 * np.clip(img, 0.0, 1.0)).astype(np.uint8)


def episode_frames(steps: Sequence[dict], j: int, goal_m: np.ndarray, goal_e: np.ndarray,
                   task: str) -> np.ndarray:
    """[S, H, 3W, 3] uint8 video of episode j of a batch's recorded steps (run_episodes'
    `video`): camera view with the goal outline | true masks | predicted masks."""
    goal = outline(goal_m) if task == "reach" else outline(goal_e)
    out = []
    for s in steps:
        rgb = s["rgb"][j].copy()
        rgb[goal] = GOAL_RGB
        true = _masks_rgb(s["mask_m"][j].astype(np.float64), s["mask_e"][j].astype(np.float64))
        pred = _masks_rgb(s["pred"][j, 0], s["pred"][j, 1])
        out.append(np.concatenate([rgb, true, pred], axis=1))
    return np.stack(out)


__all__ = ["episode_frames", "label", "outline", "plot_success", "success_curve", "summarize",
           "wilson_interval", "write_report"]
