"""experiments/RESULTS.json: issue 25's and issue 31's targets, measured, in one
machine-readable file.

    python experiments/record.py SOURCE [SOURCE ...] --scale gpu|cpu [--command CMD]
        [--date YYYY-MM-DD] [--label NAME] [--model residual] [--baseline blackbox]
        [--targets representation|cpu_preset] [--note TEXT] [--record experiments/RESULTS.json]

A SOURCE is an evaluation's results.json (`contactjax evaluate`, `contactjax run`,
experiments/*.py; `.json.gz` too), in today's schema (`aggregate.rows` with typed fields) or
the 2026-12-13 one (`aggregate.splits` keyed by label), or a main job's summary.json of
2026-12-13 (`models.<kind>.evaluation`). Every target the source can measure becomes one
record, replacing a record of the same target and label; the others are kept. Each target
then shows, at its top level, the record of record: GPU scale before CPU scale, then more
seeds, then the later date (every record stays in its "records" list).

What is measured (split "in_distribution", else "held_out"; the model's soft-gated rollout
from x(t_0) only): per-horizon metrics at the target's time (t_0 = 0 s; a target whose time
lies beyond the source's last horizon is not measured), contact F1 on encoded latents, the
learned model's latent rollout error over the best of hold / DMDc / eDMDc (per seed, the
worst ratio over horizons and baselines; below 1 = better at every horizon), and the residual
model's scale-normalised rollout error at 2 s over the black box's.

`met`: true when at least 3 seeds give a 95 % interval entirely on the goal's side (for the
residual / black-box ratio: the ratio meets 0.7 and the two models' intervals do not
overlap); false when the mean misses the goal; null when nothing was measured, or the mean
meets the goal on fewer than 3 seeds or with an interval that reaches past it ("why" says
which).
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root

from contactjax.eval.results import BASELINE_LABELS, GATES, Variant  # noqa: E402

RECORD = Path(__file__).resolve().parent / "RESULTS.json"
VS_BASELINES = ("hold", "dmdc", "edmdc")
MIN_SEEDS = 3
H_TOL_S = 1e-3  # a horizon within this of the target's time is that time
SCALES = ("gpu", "cpu")


@dataclass(frozen=True)
class Target:
    """One row of an issue's table. kind: "horizon" (per-horizon metric at t_s), "scalar",
    "vs_baselines" (against `baselines` at the horizons from `from_s` on), "vs_blackbox" (the
    ratio at t_s, goal = the largest ratio) or "external" (measured elsewhere). group: the
    table it belongs to (GROUPS)."""

    id: str
    label: str
    op: str
    goal: float
    unit: str
    kind: str
    metric: str = ""
    t_s: float = 0.0
    group: str = "representation"
    baselines: tuple[str, ...] = VS_BASELINES
    from_s: float = 0.0


TARGETS = (
    Target("object_iou_t0", "object mask IoU at t_0", ">=", 0.95, "", "horizon", "iou_e", 0.0),
    Target("object_iou_1s", "object mask IoU at 1 s", ">=", 0.85, "", "horizon", "iou_e", 1.0),
    Target("object_iou_2s", "object mask IoU at 2 s", ">=", 0.7, "", "horizon", "iou_e", 2.0),
    Target("pusher_iou_t0", "pusher mask IoU at t_0", ">=", 0.9, "", "horizon", "iou_m", 0.0),
    Target("pusher_iou_1s", "pusher mask IoU at 1 s", ">=", 0.8, "", "horizon", "iou_m", 1.0),
    Target("contact_f1_encoded", "contact F1, encoded latents", ">=", 0.95, "", "scalar",
           "contact_f1_encoded"),
    Target("contact_f1_1s", "contact F1, rolled out to 1 s", ">=", 0.9, "", "horizon",
           "contact_f1", 1.0),
    Target("probe_object_pos_t0", "linear probe, object position at t_0", "<=", 1.0, "cm",
           "horizon", "object_pos_cm", 0.0),
    Target("probe_object_pos_1s", "linear probe, object position at 1 s", "<=", 2.0, "cm",
           "horizon", "object_pos_cm", 1.0),
    Target("probe_object_yaw_t0", "linear probe, object yaw (mod symmetry) at t_0", "<=", 10.0,
           "deg", "horizon", "object_yaw_deg", 0.0),
    Target("learned_vs_baselines", "learned model / best of eDMDc, DMDc, persistence: latent "
           "rollout error, worst horizon (< 1: better at every horizon)", "<", 1.0, "",
           "vs_baselines", "latent_err"),
    Target("residual_vs_blackbox_2s", "residual / black-box rollout error (scale-normalised) "
           "at 2 s, intervals apart", "<=", 0.7, "", "vs_blackbox", "latent_err_rel", 2.0),
    Target("push_success", "closed-loop push success (control issue)", ">=", 0.9, "",
           "external"),
)
# The cpu preset's goals (issue 31): `contactjax run --preset cpu`'s models, 3 seeds, scale cpu.
CPU_TARGETS = tuple(Target(*args, group="cpu_preset", **kw) for args, kw in (
    (("cpu_object_iou_t0", "cpu preset: object mask IoU at t_0", ">=", 0.9, "", "horizon",
      "iou_e", 0.0), {}),
    (("cpu_object_iou_1s", "cpu preset: object mask IoU at 1 s", ">=", 0.75, "", "horizon",
      "iou_e", 1.0), {}),
    (("cpu_pusher_iou_t0", "cpu preset: pusher mask IoU at t_0", ">=", 0.8, "", "horizon",
      "iou_m", 0.0), {}),
    (("cpu_contact_f1_encoded", "cpu preset: contact F1, encoded latents", ">=", 0.9, "",
      "scalar", "contact_f1_encoded"), {}),
    (("cpu_probe_object_pos_t0", "cpu preset: linear probe, object position at t_0", "<=",
      1.5, "cm", "horizon", "object_pos_cm", 0.0), {}),
    (("cpu_probe_object_yaw_t0", "cpu preset: linear probe, object yaw at t_0", "<=", 15.0,
      "deg", "horizon", "object_yaw_deg", 0.0), {}),
    (("cpu_learned_vs_hold_dmdc", "cpu preset: learned / best of hold, DMDc, latent rollout "
      "error, worst horizon (< 1: better at every horizon)", "<", 1.0, "", "vs_baselines",
      "latent_err"), {"baselines": ("hold", "dmdc")}),
    (("cpu_learned_vs_edmdc_0.2s", "cpu preset: learned / eDMDc, latent rollout error, worst "
      "horizon from 0.2 s on", "<", 1.0, "", "vs_baselines", "latent_err"),
     {"baselines": ("edmdc",), "from_s": 0.2}),
    (("cpu_residual_vs_blackbox_1s", "cpu preset: residual / black-box rollout error "
      "(scale-normalised) at 1 s, intervals apart", "<=", 0.8, "", "vs_blackbox",
      "latent_err_rel", 1.0), {}),
))
GROUPS = {"representation": TARGETS, "cpu_preset": CPU_TARGETS}
ALL_TARGETS = TARGETS + CPU_TARGETS


# ---------------------------------------------------------------------------- sources


@dataclass
class Source:
    """One evaluation, normalised: rows[(split, variant)] = {"per_horizon": {m: {"mean",
    "lo", "hi", "n"}}, "scalars": {m: {"mean", "lo", "hi", "n"}}}, runs = per seed
    {(split, variant): {m: [H+1] floats}}."""

    horizons_s: list[float]
    rows: dict[tuple[str, Variant], dict[str, Any]]
    runs: list[dict[tuple[str, Variant], dict[str, list[float]]]]
    meta: dict[str, Any]


def _num(v: Any) -> float:
    return math.nan if v is None or isinstance(v, str) else float(v)


def _variants_by_label(kinds: Sequence[str]) -> dict[str, Variant]:
    """The labels the 2026-12-13 schema keyed its rows by, from the typed variants."""
    vs = [Variant(k, g) for k in kinds for g in GATES]
    vs += [Variant(k, None, b) for k in kinds for b in BASELINE_LABELS]
    return {v.label: v for v in vs}


def _from_rows(d: dict[str, Any]) -> Source:
    """Today's schema (`contactjax.eval.report.write_report`)."""
    key = lambda r: (r["split"], Variant(r["model"], r["gate"], r["baseline"]))  # noqa: E731
    rows = {key(r): {"per_horizon": r["per_horizon"], "scalars": r["scalars"]}
            for r in d["aggregate"]["rows"]}
    runs = [{key(r): r["per_horizon"] for r in run["rows"]} for run in d.get("runs", [])]
    return Source(d["aggregate"]["horizons_s"], rows, runs, dict(d.get("meta", {})))


def _from_splits(d: dict[str, Any]) -> Source:
    """The 2026-12-13 schema: aggregate.splits[split][label], runs[i].splits[split][label]."""
    labels = _variants_by_label(("residual", "blackbox"))
    unknown = {lb for s in d["aggregate"]["splits"].values() for lb in s} - set(labels)
    if unknown:
        raise ValueError(f"rows {sorted(unknown)}: not a variant label of residual/blackbox")
    rows = {(split, labels[lb]): e for split, s in d["aggregate"]["splits"].items()
            for lb, e in s.items()}
    runs = [{(split, labels[lb]): e["per_horizon"] for split, s in run["splits"].items()
             for lb, e in s.items()} for run in d.get("runs", [])]
    return Source(d["aggregate"]["horizons_s"], rows, runs, dict(d.get("meta", {})))


def _from_main_job_summary(d: dict[str, Any]) -> Source:
    """A 2026-12-13 main job's summary.json: one seed per model, split "held_out"."""
    names = {"iou_e": "iou_e", "iou_m": "iou_m", "relative_rollout_error": "latent_err_rel",
             "rollout_error": "latent_err"}
    rows, run, hs = {}, {}, None
    for kind, m in d["models"].items():
        ev = m["evaluation"]
        hs = ev["horizon_s"]
        ph = {new: [_num(v) for v in ev[old]] for old, new in names.items() if old in ev}
        key = ("held_out", Variant(kind))
        run[key] = ph
        rows[key] = {"per_horizon": {k: {"mean": v, "lo": [math.nan] * len(v),
                                         "hi": [math.nan] * len(v), "n": 1}
                                     for k, v in ph.items()}, "scalars": {}}
    meta = {k: d[k] for k in ("device", "date", "name") if k in d}
    return Source(hs, rows, [run], meta)


def read_source(path: Path) -> Source:
    """Reads an evaluation results.json(.gz) or a main job summary.json.

    Raises:
      ValueError: a file of none of the known layouts.
    """
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        d = json.load(f)
    if isinstance(d.get("aggregate"), dict) and "rows" in d["aggregate"]:
        return _from_rows(d)
    if isinstance(d.get("aggregate"), dict) and "splits" in d["aggregate"]:
        return _from_splits(d)
    if isinstance(d.get("models"), dict):
        return _from_main_job_summary(d)
    raise ValueError(f"{path}: neither an evaluation's results.json (aggregate.rows or "
                     f"aggregate.splits) nor a main job's summary.json (models); top-level "
                     f"keys: {sorted(d)}")


# ---------------------------------------------------------------------------- measuring


def judge(op: str, goal: float, mean: float, lo: float, hi: float, n: int
          ) -> tuple[bool | None, str]:
    """(met, why) by the module docstring's rule."""
    if not math.isfinite(mean):
        return None, "not measured"
    ok = {">=": lambda v: v >= goal, "<=": lambda v: v <= goal, "<": lambda v: v < goal}[op]
    if not ok(mean):
        return False, "the mean misses the goal"
    if n < MIN_SEEDS:
        return None, f"the mean meets the goal, but on {n} seed(s) (< {MIN_SEEDS})"
    if ok(lo) and ok(hi):
        return True, f"the 95% interval of {n} seeds meets the goal"
    return None, "the mean meets the goal, but the 95% interval reaches past it"


def horizon_index(hs: Sequence[float], t: float) -> int | None:
    """Index of the horizon at t seconds (within H_TOL_S), or None."""
    i = min(range(len(hs)), key=lambda j: abs(hs[j] - t))
    return i if abs(hs[i] - t) <= H_TOL_S else None


def _split(src: Source) -> str | None:
    splits = {s for s, _ in src.rows}
    return next((s for s in ("in_distribution", "held_out") if s in splits), None)


def _entry(e: dict[str, Any], i: int | None) -> tuple[float, float, float, int]:
    pick = (lambda v: _num(v)) if i is None else (lambda v: _num(v[i]))
    return pick(e["mean"]), pick(e["lo"]), pick(e["hi"]), int(e["n"])


def _vs_baselines(src: Source, split: str, model: str, wanted: Sequence[str] = VS_BASELINES,
                  from_s: float = 0.0) -> dict[str, Any] | None:
    """Per seed: the worst (largest) learned / baseline latent error over the horizons after
    t_0 from `from_s` on and the `wanted` baselines; the mean and 95% interval over seeds."""
    from contactjax.eval.stats import t_interval

    learned = Variant(model)
    worst, where = [], []
    first = max(1, next((h for h, t in enumerate(src.horizons_s) if t >= from_s - H_TOL_S),
                        len(src.horizons_s)))
    present = [b for b in wanted
               if any((split, Variant(model, None, b)) in run for run in src.runs)]
    for run in src.runs:
        if (split, learned) not in run or not present:
            continue
        a = run[(split, learned)]["latent_err"]
        cand = [(_num(a[h]) / _num(run[(split, Variant(model, None, b))]["latent_err"][h]), b, h)
                for b in present if (split, Variant(model, None, b)) in run
                for h in range(first, len(a))]
        cand = [c for c in cand if math.isfinite(c[0])]
        if cand:
            r, b, h = max(cand)
            worst.append(r)
            where.append(f"{BASELINE_LABELS[b]} at {src.horizons_s[h]:.3g} s")
    if not worst:
        return None
    ci = t_interval(worst)
    missing = [BASELINE_LABELS[b] for b in wanted if b not in present]
    note = "worst per seed: " + "; ".join(f"{r:.3g} ({w})" for r, w in zip(worst, where,
                                                                            strict=True))
    if missing:
        note += f"; not evaluated: {', '.join(missing)}"
    return {"mean": ci.mean, "lo": ci.lo, "hi": ci.hi, "n": ci.n, "note": note,
            "complete": not missing}


def _vs_blackbox(src: Source, split: str, model: str, baseline: str, t: float,
                 goal: float = 0.7) -> dict[str, Any] | None:
    i = horizon_index(src.horizons_s, t)
    a, b = src.rows.get((split, Variant(model))), src.rows.get((split, Variant(baseline)))
    if i is None or a is None or b is None or "latent_err_rel" not in a["per_horizon"] \
            or "latent_err_rel" not in b["per_horizon"]:
        return None
    ma, la, ha, na = _entry(a["per_horizon"]["latent_err_rel"], i)
    mb, lb, hb, nb = _entry(b["per_horizon"]["latent_err_rel"], i)
    ratio = ma / mb if mb > 0 else math.nan
    if not math.isfinite(ratio):
        met, why = None, "not measured"
    elif ratio > goal:
        met, why = False, f"the ratio misses {goal:g}"
    elif min(na, nb) < MIN_SEEDS:
        met, why = None, (f"the ratio meets {goal:g}, but on {min(na, nb)} seed(s) "
                          f"(< {MIN_SEEDS})")
    elif ha < lb:
        met, why = True, f"the ratio meets {goal:g} and the 95% intervals do not overlap"
    else:
        met, why = None, f"the ratio meets {goal:g}, but the 95% intervals overlap"
    note = (f"{model} {ma:.4g} [{la:.4g}, {ha:.4g}] vs {baseline} {mb:.4g} [{lb:.4g}, "
            f"{hb:.4g}] ({na} and {nb} seeds)")
    return {"mean": ratio, "lo": math.nan, "hi": math.nan, "n": min(na, nb), "met": met,
            "why": why, "note": note, "horizon_s": src.horizons_s[i]}


def measure(target: Target, src: Source, model: str = "residual",
            baseline: str = "blackbox") -> dict[str, Any] | None:
    """The target's value in one source: {"value", "interval", "n_seeds", "met", "why",
    "horizon_s", "note"}, or None when the source cannot measure it."""
    split = _split(src)
    row = src.rows.get((split, Variant(model))) if split else None
    res: dict[str, Any] | None = None
    if target.kind == "horizon" and row is not None and target.metric in row["per_horizon"]:
        i = horizon_index(src.horizons_s, target.t_s)
        if i is not None:
            m, lo, hi, n = _entry(row["per_horizon"][target.metric], i)
            res = {"mean": m, "lo": lo, "hi": hi, "n": n, "horizon_s": src.horizons_s[i]}
    elif target.kind == "scalar" and row is not None and target.metric in row["scalars"]:
        m, lo, hi, n = _entry(row["scalars"][target.metric], None)
        res = {"mean": m, "lo": lo, "hi": hi, "n": n}
    elif target.kind == "vs_baselines" and split:
        res = _vs_baselines(src, split, model, target.baselines, target.from_s)
    elif target.kind == "vs_blackbox" and split:
        res = _vs_blackbox(src, split, model, baseline, target.t_s, target.goal)
    if res is None or not math.isfinite(res["mean"]):
        return None
    if "met" not in res:
        res["met"], res["why"] = judge(target.op, target.goal, res["mean"], res["lo"],
                                       res["hi"], res["n"])
        if res["met"] is True and res.get("complete") is False:
            res["met"], res["why"] = None, "better than the baselines evaluated, not all three"
    interval = [res["lo"], res["hi"]] if math.isfinite(res["lo"]) else None
    return {"value": res["mean"], "interval": interval, "n_seeds": res["n"], "met": res["met"],
            "why": res["why"], "split": split, "model": model,
            "horizon_s": res.get("horizon_s"), "note": res.get("note", "")}


# ---------------------------------------------------------------------------- the record


def refresh(target: Target, records: list[dict[str, Any]]) -> dict[str, Any]:
    """A target's entry: its goal, the record of record's fields at the top, every record."""
    records = sorted(records, key=lambda r: r["date"], reverse=True)  # later first ...
    records.sort(key=lambda r: (r["scale"] != "gpu", -r["n_seeds"]))  # ... within (scale, n)
    top = records[0] if records else {}
    return {"id": target.id, "target": target.label,
            "goal": {"op": target.op, "value": target.goal, "unit": target.unit},
            "measured": top.get("value"), "interval": top.get("interval"),
            "n_seeds": top.get("n_seeds"), "met": top.get("met"),
            "why": top.get("why", "not measured"), "scale": top.get("scale"),
            "command": top.get("command"), "date": top.get("date"),
            "source": top.get("source"), "records": records}


def update(record: dict[str, Any], src: Source, label: str, info: dict[str, Any],
           model: str = "residual", baseline: str = "blackbox",
           group: str = "representation") -> list[str]:
    """Puts every target of `group` that `src` measures into `record` (in place) under
    `label`; returns the ids of the targets it measured. The other groups' entries stay."""
    by_id = {t["id"]: t for t in record.get("targets", [])}
    done = []
    for target in GROUPS[group]:
        old = [r for r in by_id.get(target.id, {}).get("records", []) if r["source"] != label]
        m = measure(target, src, model, baseline)
        if m is not None:
            old.append({"source": label, **info, **m})
            done.append(target.id)
        by_id[target.id] = refresh(target, old)
    record["targets"] = [by_id[t.id] for t in ALL_TARGETS if t.id in by_id]
    record["about"] = __doc__[__doc__.index("A SOURCE"):].strip()
    return done


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sources", nargs="+", type=Path)
    p.add_argument("--scale", choices=SCALES, required=True,
                   help="gpu: the issue's setting (the paper or experiment preset); cpu: a "
                        "small CPU-scale run")
    p.add_argument("--command", default=None, help="default: the source's meta.command")
    p.add_argument("--date", default=None, help="default: the source's meta.date")
    p.add_argument("--label", default=None, help="default: DIR/NAME of each source")
    p.add_argument("--model", default="residual")
    p.add_argument("--baseline", default="blackbox")
    p.add_argument("--note", default="")
    p.add_argument("--targets", choices=sorted(GROUPS), default="representation",
                   help="which issue's goals: representation (issue 25) or cpu_preset "
                        "(issue 31)")
    p.add_argument("--record", type=Path, default=RECORD)
    args = p.parse_args(argv)
    if args.label is not None and len(args.sources) > 1:
        p.error("--label names one source; give one source per call")
    record = json.loads(args.record.read_text()) if args.record.exists() else {}
    for path in args.sources:
        if not path.is_file():
            p.error(f"{path}: no such file")
        try:
            src = read_source(path)
        except (ValueError, KeyError, json.JSONDecodeError) as e:
            p.error(f"{path}: {e}")
        command = args.command or src.meta.get("command")
        date = args.date or src.meta.get("date")
        if not command or not date or len(str(date)) < 10:
            p.error(f"{path}: give --command and --date YYYY-MM-DD (the file has "
                    f"command={command!r}, date={date!r})")
        label = args.label or f"{path.parent.name}/{path.name.split('.')[0]}"
        info = {"scale": args.scale, "command": command, "date": str(date)[:10],
                "file": str(path), "comment": args.note}
        done = update(record, src, label, info, args.model, args.baseline, args.targets)
        print(f"{label}: {len(done)} target(s): {', '.join(done) or 'none'}")
    args.record.write_text(json.dumps(_json_safe(record), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
