"""The evaluation report: aggregation over seeds, targets, a markdown table, plots, JSON, and
the videos of `video`.

Input is a list of `results.RunEvaluation`s (from `contactjax.eval.evaluate`). Each row names
its rollout by fields (`results.Variant`: the model kind whose latent space it is, the gate of
the learned vector field, or a classical baseline fitted in that latent space). Each (split,
variant, metric, horizon) is aggregated over the runs (seeds) that have it: the mean and
Student's t 95 % interval (`stats.t_interval`); with one seed the interval is undefined and the
report says so. The main job writes its brief evaluation with the same writer, adding its
training sections (`write_report(..., sections=...)`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contactjax._figures import pyplot, save_png
from contactjax.eval.results import Aggregate, AggregateRow, RunEvaluation, Variant, check_horizons
from contactjax.eval.stats import t_interval
from contactjax.eval.video import write_videos

SPLIT_TITLES = {"in_distribution": "In distribution (held-out trajectories, training ranges)",
                "ood": "Out of distribution (objects and frictions outside the training ranges)",
                "held_out": "Held out (the training run's own held-out trajectories and window "
                            "length)"}

# metric key -> (label, unit, lower_is_better)
METRICS: dict[str, tuple[str, str, bool]] = {
    "latent_err": ("latent rollout error, squared distance (eq. 19)", "latent units^2", True),
    "latent_err_rel": ("latent rollout error / latent variance", "", True),
    "latent_err_contact": ("latent rollout error at times in contact", "latent units^2", True),
    "latent_err_free": ("latent rollout error at times in free motion", "latent units^2", True),
    "latent_err_rel_contact": ("latent rollout error / variance, in contact", "", True),
    "latent_err_rel_free": ("latent rollout error / variance, free motion", "", True),
    "mask_ce_m": ("manipulator mask cross-entropy", "nats/px", True),
    "mask_ce_e": ("object mask cross-entropy", "nats/px", True),
    "iou_m": ("manipulator mask IoU", "", False),
    "iou_e": ("object mask IoU", "", False),
    "flow_mse_m": ("manipulator masked flow MSE", "px^2", True),
    "flow_mse_e": ("object masked flow MSE", "px^2", True),
    "epe_m": ("manipulator flow end-point error", "px", True),
    "epe_e": ("object flow end-point error", "px", True),
    "contact_acc": ("contact accuracy (rolled-out latents)", "", False),
    "contact_precision": ("contact precision (rolled-out latents)", "", False),
    "contact_recall": ("contact recall (rolled-out latents)", "", False),
    "contact_f1": ("contact F1 (rolled-out latents)", "", False),
    "object_pos_cm": ("probe: object position error", "cm", True),
    "object_yaw_deg": ("probe: object yaw error", "deg", True),
    "pusher_pos_cm": ("probe: pusher position error", "cm", True),
    "pusher_yaw_deg": ("probe: pusher yaw error", "deg", True),
    "finger_deg": ("probe: finger angle error", "deg", True),
}
TABLE_METRICS = ("latent_err", "latent_err_rel", "latent_err_rel_contact", "latent_err_rel_free",
                 "iou_m", "iou_e", "mask_ce_e", "epe_m", "epe_e",
                 "flow_mse_e", "contact_f1", "object_pos_cm", "object_yaw_deg", "pusher_pos_cm")
PLOT_METRICS = ("latent_err_rel", "latent_err", "iou_e", "iou_m", "epe_e", "epe_m",
                "contact_f1", "object_pos_cm", "object_yaw_deg", "pusher_pos_cm")
SCALAR_LABELS = {
    "contact_f1_encoded": "contact F1 on encoded latents (all window times)",
    "contact_acc_encoded": "contact accuracy on encoded latents",
    "contact_precision_encoded": "contact precision on encoded latents",
    "contact_recall_encoded": "contact recall on encoded latents",
    "contact_rate": "fraction of window times in contact (ground truth)",
    "diverged_fraction": "fraction of rollouts that became non-finite",
    "object_pos_cm_encoded": "probe object position error on encoded latents (cm)",
    "object_yaw_deg_encoded": "probe object yaw error on encoded latents (deg)",
    "pusher_pos_cm_encoded": "probe pusher position error on encoded latents (cm)",
    "latent_scale": "latent variance (mean squared distance from the mean)",
    "n_windows": "evaluated windows",
    "sindy_degree": "SINDYc library degree (picked on held-out training windows)",
    "sindy_threshold": "SINDYc STLSQ threshold (picked likewise)",
}


# ---------------------------------------------------------------------------- aggregation


def _interval_dict(values: Sequence[float]) -> dict[str, float | int]:
    ci = t_interval(values)
    return {"mean": ci.mean, "lo": ci.lo, "hi": ci.hi, "n": ci.n,
            "values": [float(v) for v in values]}


def _per_horizon(rows: Sequence[Mapping[str, list[float]]]) -> dict[str, dict[str, Any]]:
    metrics = list(dict.fromkeys(m for r in rows for m in r))
    out = {}
    for m in metrics:
        cols = np.stack([np.asarray(r[m], np.float64) for r in rows if m in r])  # [seeds, H+1]
        cis = [t_interval(cols[:, i]) for i in range(cols.shape[1])]
        out[m] = {"mean": [c.mean for c in cis], "lo": [c.lo for c in cis],
                  "hi": [c.hi for c in cis], "n": int(cols.shape[0])}
    return out


def aggregate(runs: Sequence[RunEvaluation]) -> Aggregate:
    """Mean and 95 % t interval over runs of every (split, variant, metric[, horizon]).

    Args:
      runs: per-run results.

    Returns:
      the Aggregate: one AggregateRow per (split, variant) in first-seen order. Intervals are
      NaN with one seed.

    Raises:
      ValueError: with no runs, or runs at different horizons.
    """
    horizons = check_horizons(runs)
    keys = list(dict.fromkeys((row.split, row.variant) for r in runs for row in r.rows))
    out = []
    for split, variant in keys:
        recs = [(r.run, r.row(split, variant)) for r in runs]
        recs = [(name, row) for name, row in recs if row is not None]
        skeys = list(dict.fromkeys(k for _, row in recs for k in row.scalars))
        scalars = {k: _interval_dict([float(row.scalars[k]) for _, row in recs
                                      if k in row.scalars]) for k in skeys}
        out.append(AggregateRow(split=split, variant=variant, runs=[n for n, _ in recs],
                                per_horizon=_per_horizon([row.per_horizon for _, row in recs]),
                                scalars=scalars))
    return Aggregate(horizons_s=horizons, rows=out)


def horizon_index(horizons_s: Sequence[float], t: float) -> int:
    """Index of the evaluated horizon closest to t seconds."""
    h = np.asarray(horizons_s, np.float64)
    return int(np.argmin(np.abs(h - t)))


# ---------------------------------------------------------------------------- targets


def _fmt(v: float, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    a = abs(v)
    if a != 0 and (a >= 1e4 or a < 1e-3):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def _cell(mean: float, lo: float, hi: float) -> str:
    if math.isnan(lo):
        return _fmt(mean)
    return f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]"


def _at(entry: AggregateRow | None, metric: str, i: int) -> tuple | None:
    """(mean, lo, hi, seeds) of a metric at horizon i of an aggregate row, or None."""
    if entry is None or metric not in entry.per_horizon:
        return None
    e = entry.per_horizon[metric]
    return e["mean"][i], e["lo"][i], e["hi"][i], e["n"]


def _ratio_row(name: str, a: tuple | None, b: tuple | None) -> dict[str, Any]:
    """The target row "a <= 0.7 x b with non-overlapping intervals" (`_at` values)."""
    if a is None or b is None or a[0] is None or b[0] is None:
        return {"target": name, "measured": "not measured", "status": "n/a", "note": ""}
    ratio = a[0] / b[0] if b[0] > 0 else math.inf
    n = min(a[3], b[3])
    measured = f"{_cell(*a[:3])} vs {_cell(*b[:3])} (ratio {_fmt(ratio)})"
    if n < 2:
        status, note = ("n/a", f"{n} seed: no interval, ratio only "
                        f"({'meets' if ratio <= 0.7 else 'misses'} 0.7)")
    else:
        apart = a[2] < b[1]
        status = "pass" if ratio <= 0.7 and apart else "fail"
        note = f"{n} seeds; intervals {'do not overlap' if apart else 'overlap'}"
    return {"target": name, "measured": measured, "status": status, "note": note}


def check_targets(agg: Aggregate, *, split: str = "in_distribution",
                  model: str = "residual", baseline: str = "blackbox",
                  t_mask_s: float = 1.0, t_probe_s: float = 1.0) -> list[dict[str, Any]]:
    """The issue's targets against the measured values (reported, never asserted).

    Targets: contact F1 >= 0.95 (classifier on encoded latents); the model's latent rollout error
    at the longest horizon <= 0.7 x the black box's, mean over seeds with non-overlapping 95 %
    intervals (checked on the raw eq. 19 error and, as a scale-free check, on the error divided
    by each model's latent variance; and the scale-free error at times in contact and at times
    in free motion separately, to say where a difference comes from); decoded object-mask IoU
    >= 0.7 at `t_mask_s`; probe object position error <= 1 cm at `t_probe_s`.

    Returns:
      rows {"target", "measured", "status": "pass" | "fail" | "n/a", "note"}.
    """
    rows: list[dict[str, Any]] = []
    hs = agg.horizons_s
    mod, base = agg.row(split, Variant(model)), agg.row(split, Variant(baseline))

    def threshold_row(name, val, ok_fn, note=""):
        if val is None:
            rows.append({"target": name, "measured": "not measured", "status": "n/a",
                         "note": note})
            return
        mean, lo, hi = val[0], val[1], val[2]
        status = "pass" if ok_fn(mean) else "fail"
        rows.append({"target": name, "measured": _cell(mean, lo, hi), "status": status,
                     "note": note or (f"{val[3]} seed(s)" if len(val) > 3 else "")})

    f1 = None
    if mod is not None and "contact_f1_encoded" in mod.scalars:
        s = mod.scalars["contact_f1_encoded"]
        f1 = (s["mean"], s["lo"], s["hi"], s["n"])
    threshold_row(f"{model}: contact F1 >= 0.95", f1, lambda v: v >= 0.95)

    last = len(hs) - 1
    # the last two rows answer "where": the same comparison at times in contact / in free motion
    for metric, label in (("latent_err", "raw"), ("latent_err_rel", "scale-normalised"),
                          ("latent_err_rel_contact", "scale-normalised, times in contact"),
                          ("latent_err_rel_free", "scale-normalised, times in free motion")):
        name = (f"{model} latent rollout error ({label}) at {hs[last]:.3g} s <= 0.7 x "
                f"{baseline}'s, non-overlapping 95% CIs")
        rows.append(_ratio_row(name, _at(mod, metric, last), _at(base, metric, last)))

    i_mask = horizon_index(hs, t_mask_s)
    threshold_row(f"{model}: object-mask IoU >= 0.7 at {hs[i_mask]:.3g} s",
                  _at(mod, "iou_e", i_mask), lambda v: v >= 0.7)
    i_probe = horizon_index(hs, t_probe_s)
    threshold_row(f"{model}: probe object-position error <= 1 cm at {hs[i_probe]:.3g} s",
                  _at(mod, "object_pos_cm", i_probe), lambda v: v <= 1.0)
    return rows


# ---------------------------------------------------------------------------- markdown


def _table_horizons(hs: Sequence[float], wanted: Sequence[float] = (0.25, 0.5, 1.0, 2.0)
                    ) -> list[int]:
    """The table's horizon columns: the wanted times that were evaluated and the last one; for
    horizons shorter than the wanted times, the quarter, half and end of the window."""
    last = len(hs) - 1
    idx = [horizon_index(hs, t) for t in wanted if t <= hs[-1] + 1e-9]
    if len(idx) < 2:
        idx = [last // 4, last // 2]
    return sorted({i for i in idx if i > 0} | {last})


def _split_section(agg: Aggregate, split: str, idx: Sequence[int]) -> list[str]:
    """The markdown lines of one split: seeds, the per-horizon table at horizons idx, the
    scalar table."""
    hs, rows = agg.horizons_s, agg.split_rows(split)
    lines = ["", f"## {SPLIT_TITLES.get(split, split)}", ""]
    lines.append("Seeds per model: " + ", ".join(f"{r.variant.label}: {r.n_seeds}"
                                                 for r in rows) +
                 (" (1 seed: no interval)" if min(r.n_seeds for r in rows) < 2 else ""))
    lines += ["", "| model | metric | " + " | ".join(f"{hs[i]:.3g} s" for i in idx) + " |",
              "|---|---|" + "---|" * len(idx)]
    for metric in TABLE_METRICS:
        label, unit, _ = METRICS[metric]
        for r in rows:
            if metric not in r.per_horizon:
                continue
            m = r.per_horizon[metric]
            cells = [_cell(m["mean"][i], m["lo"][i], m["hi"][i]) for i in idx]
            div = r.scalars.get("diverged_fraction", {}).get("mean")
            if div is not None and div >= 1.0:  # say why there is no value
                cells = ["diverged" if c == "n/a" else c for c in cells]
            lines.append(f"| {r.variant.label} | {label}{f' ({unit})' if unit else ''} | " +
                         " | ".join(cells) + " |")
    lines += ["", "| model | " + " | ".join(SCALAR_LABELS) + " |",
              "|---|" + "---|" * len(SCALAR_LABELS)]
    for r in rows:
        cells = []
        for k in SCALAR_LABELS:
            s = r.scalars.get(k)
            cells.append(_cell(s["mean"], s["lo"], s["hi"]) if s else "")
        lines.append(f"| {r.variant.label} | " + " | ".join(cells) + " |")
    lines += ["", "Scalar columns: " + "; ".join(f"{k} = {v}" for k, v in
                                                SCALAR_LABELS.items()) + "."]
    return lines


def markdown_report(agg: Aggregate, targets: Sequence[Mapping[str, Any]],
                    meta: Mapping[str, Any], plots: Mapping[str, str], videos: Sequence[str],
                    *, title: str = "contactjax evaluation report",
                    sections: Sequence[str] = ()) -> str:
    """The report as markdown text (tables of mean [95 % CI] over seeds).

    `sections`: markdown placed after the header facts and before the evaluation (the main
    job's training tables).
    """
    idx = _table_horizons(agg.horizons_s)
    lines = [f"# {title}", ""]
    for k, v in meta.items():
        lines.append(f"- **{k}**: {v}")
    for sec in sections:
        lines += ["", sec.rstrip("\n")]
    lines += ["", "Cells are the mean over seeds with Student's t 95% interval in brackets; a "
              "cell without brackets comes from a single seed (no interval can be formed). Every "
              "rollout starts from the encoding of x(t_0) only and sees no later image.", ""]
    lines += ["## Targets", "", "| target | measured | status | note |", "|---|---|---|---|"]
    for r in targets:
        lines.append(f"| {r['target']} | {r['measured']} | **{r['status']}** | {r['note']} |")
    for split in agg.splits:
        lines += _split_section(agg, split, idx)
    if plots:
        lines += ["", "## Plots", ""]
        for name, path in plots.items():
            lines += [f"![{name}]({path})", ""]
    if videos:
        lines += ["## Videos", "", "Ground truth (top) and decoded rollout (bottom): RGB input, "
                  "manipulator mask, object mask, manipulator flow, object flow.", ""]
        lines += [f"- [{Path(v).name}]({v})" for v in videos]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- plots


_BASELINE_STYLES = {"dmdc": ":", "edmdc": "-.", "sindyc": (0, (4, 1, 1, 1, 1, 1))}


def _style(v: Variant) -> dict[str, Any]:
    """Line style: colour by latent space (model kind), dash by baseline / hard gate."""
    color = {"residual": "C0", "blackbox": "C3"}.get(v.model, "C2")
    if not v.learned:
        return {"color": color, "ls": _BASELINE_STYLES.get(v.baseline, "--"), "lw": 1.2,
                "alpha": 0.8}
    return {"color": color, "ls": "--" if v.gate == "hard" else "-", "lw": 2.0, "alpha": 1.0}


def plot_metric(agg: Aggregate, split: str, metric: str, path: str | Path) -> Path:
    """Error (or score) vs horizon as a PNG with two panels.

    Left: the learned models (and the hard-gated rollout), mean over seeds with the 95 % t band.
    Right: the same means together with the classical baselines fitted in each model's latent
    space (no bands; log scale when the values span more than two decades).
    """
    hs = np.asarray(agg.horizons_s)
    label, unit, lower = METRICS.get(metric, (metric, "", True))
    entries = {r.variant: r.per_horizon[metric] for r in agg.split_rows(split)
               if metric in r.per_horizon}
    fig, axes = pyplot().subplots(1, 2, figsize=(10.0, 3.8), dpi=110)
    for panel, ax in enumerate(axes):
        shown = []
        for var, m in entries.items():
            if panel == 0 and not var.learned:
                continue
            mean = np.asarray(m["mean"], np.float64)
            st = _style(var)
            ax.plot(hs, mean, label=f"{var.label} (n={m['n']})", **st)
            shown.append(mean)
            lo, hi = np.asarray(m["lo"], np.float64), np.asarray(m["hi"], np.float64)
            if panel == 0 and np.all(np.isfinite(lo)):
                ax.fill_between(hs, lo, hi, color=st["color"], alpha=0.15, lw=0)
        vals = np.concatenate(shown) if shown else np.array([])
        pos = vals[np.isfinite(vals) & (vals > 0)]
        if lower and pos.size and pos.max() / max(pos.min(), 1e-12) > 100 and panel == 1:
            ax.set_yscale("log")
        ax.set_xlabel("horizon after t_0 (s of simulated time)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="best")
        ax.set_title("learned models (95% t band over seeds)" if panel == 0 else
                     "with classical baselines (means)", fontsize=8)
    axes[0].set_ylabel(f"{label}{f' ({unit})' if unit else ''}", fontsize=8)
    fig.suptitle(f"{SPLIT_TITLES.get(split, split).split(' (')[0]}: {label}", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


# ---------------------------------------------------------------------------- everything


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj



def write_report(out_dir: str | Path, runs: Sequence[RunEvaluation], *,
                 meta: Mapping[str, Any] | None = None,
                 plot_metrics: Sequence[str] = PLOT_METRICS,
                 title: str = "contactjax evaluation report", sections: Sequence[str] = (),
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Aggregates runs and writes report.md, results.json, plots/*.png and videos/*.gif.

    Args:
      out_dir: output directory (created).
      runs: per-run results; each one's video payload (if any) becomes a GIF per model kind.
      meta: facts printed at the top (configs, device, dates).
      plot_metrics: the metrics that get a PNG per split.
      title, sections: the report's title and markdown sections placed before the evaluation
        (the main job's training tables).
      extra: more entries for results.json (the main job's training summary).

    Returns:
      {"report": path, "json": path, "plots": [paths], "videos": [paths]}.

    Raises:
      ValueError: see `aggregate`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(runs)
    # the targets are judged on held-out data in distribution: the simulated split, else the
    # first one there is (the main job's held-out pool)
    targets = check_targets(agg, split="in_distribution" if "in_distribution" in agg.splits
                            else agg.splits[0])
    plots: dict[str, str] = {}
    paths: dict[str, Any] = {"plots": []}
    for split in agg.splits:
        for metric in plot_metrics:
            if not any(metric in r.per_horizon for r in agg.split_rows(split)):
                continue
            p = plot_metric(agg, split, metric, out / "plots" / f"{split}_{metric}.png")
            plots[f"{split}: {metric}"] = str(p.relative_to(out))
            paths["plots"].append(p)
    paths["videos"] = write_videos(out, runs)
    rel_videos = [str(v.relative_to(out)) for v in paths["videos"]]
    text = markdown_report(agg, targets, dict(meta or {}), plots, rel_videos, title=title,
                           sections=sections)
    (out / "report.md").write_text(text)
    payload = {"meta": dict(meta or {}), **dict(extra or {}), "targets": targets,
               "aggregate": agg.to_json(), "runs": [r.to_json() for r in runs]}
    (out / "results.json").write_text(json.dumps(_json_safe(payload), indent=1))
    paths["report"] = out / "report.md"
    paths["json"] = out / "results.json"
    return paths


__all__ = ["METRICS", "SPLIT_TITLES", "aggregate", "check_targets", "horizon_index",
           "markdown_report", "plot_metric", "write_report"]
