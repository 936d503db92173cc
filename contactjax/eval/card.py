"""Model cards of shipped models: what trained a model, what it measured held out, and a small
check that anyone can run again.

    contactjax/shipped/NAME/
      config.json, checkpoint.ckpt   the model (`contactjax.model.api.save`)
      card.json                      the card, machine-readable (`make_card`)
      README.md                      the same for people (`card_markdown`)

The held-out numbers come from the evaluation of the job that trained the model (its
results.json, e.g. `contactjax run --preset cpu`). The check is the model's own evaluation on
CHECK_EVAL's few held-out trajectories, simulated from the model's data seed: continuous
metrics only (a mask's cross-entropy, the latent rollout error), which a float32 program on
another CPU reproduces to a small tolerance where an IoU could flip a pixel.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from contactjax.config import EvalConfig
from contactjax.eval.evaluate import evaluate_run
from contactjax.eval.runs import LoadedRun
from contactjax.eval.windows import DataCache, split_windows

CARD_FILE, CARD_README = "card.json", "README.md"
CHECK_EVAL = EvalConfig(horizon_s=0.5, n_traj=4, starts_per_traj=1, batch_size=4, baselines=(),
                        probe=False, hard_gate=False, ood=None, video=False)
CHECK_METRICS = ("mask_ce_m", "mask_ce_e", "latent_err")
# (metric, label, horizons in s) of the card's held-out table; t = 0 is the autoencoder alone
CARD_METRICS = (("iou_e", "object mask IoU", (0.0, 0.5, 1.0)),
                ("iou_m", "pusher mask IoU", (0.0, 0.5, 1.0)),
                ("object_pos_cm", "probe: object position error (cm)", (0.0, 1.0)),
                ("object_yaw_deg", "probe: object yaw error (deg)", (0.0,)),
                ("latent_err_rel", "latent rollout error / latent variance", (0.25, 0.5, 1.0)),
                ("latent_err_rel_rest_e", "object-half error at rest / variance", (1.0,)),
                ("contact_f1", "contact F1 (rolled out)", (0.0, 1.0)))
BASELINES = ("hold", "dmdc", "edmdc")


def card_check(run: LoadedRun) -> dict[str, dict[str, float]]:
    """The model's CHECK_METRICS on CHECK_EVAL's held-out trajectories, at t_0 and at the last
    horizon: {"t0": {metric: value}, "last": {metric: value}}."""
    ev = evaluate_run(run, CHECK_EVAL, split_windows(run, CHECK_EVAL, DataCache()))
    ph = ev.rows[0].per_horizon
    return {"t0": {k: float(ph[k][0]) for k in CHECK_METRICS if k != "latent_err"},
            "last": {k: float(ph[k][-1]) for k in CHECK_METRICS}}


def _at(per_horizon: dict[str, Any], horizons: list[float], metric: str, t: float) -> Any:
    """The mean of `metric` at horizon t (None where the evaluation has no such horizon)."""
    cell = per_horizon.get(metric)
    idx = [i for i, h in enumerate(horizons) if abs(h - t) < 1e-6]
    if cell is None or not idx:
        return None
    v = cell["mean"][idx[0]] if isinstance(cell, dict) else cell[idx[0]]
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def held_out_numbers(results: dict[str, Any], kind: str) -> dict[str, Any]:
    """A model's held-out numbers from an evaluation's results.json (`report.write_report`):
    per CARD_METRICS entry {label, horizon: value}, the baselines' latent errors at the same
    horizons, and the scalars (contact F1 and probe errors on encoded latents).

    Raises:
      ValueError: the results hold no soft-gated row of this model kind.
    """
    rows = results["aggregate"]["rows"]
    mine = [r for r in rows if r["model"] == kind and r["baseline"] is None
            and r.get("gate") in (None, "soft")]
    if not mine:
        raise ValueError(f"results: no row of the {kind} model (models: "
                         f"{sorted({r['model'] for r in rows})})")
    row = mine[0]
    hs = results["aggregate"]["horizons_s"]
    out: dict[str, Any] = {"split": row["split"], "n_seeds": row.get("n_seeds", 1),
                           "metrics": {}, "baselines": {}, "scalars": {}}
    for metric, label, times in CARD_METRICS:
        out["metrics"][metric] = {"label": label, **{
            f"{t:g} s": _at(row["per_horizon"], hs, metric, t) for t in times}}
    for r in rows:
        if r["baseline"] in BASELINES and r["model"] == kind and r["split"] == row["split"]:
            out["baselines"][r["baseline"]] = {
                f"{t:g} s": _at(r["per_horizon"], hs, "latent_err_rel", t)
                for t in CARD_METRICS[4][2]}
    for k in ("contact_f1_encoded", "object_pos_cm_encoded", "object_yaw_deg_encoded",
              "pusher_pos_cm_encoded"):
        v = row.get("scalars", {}).get(k)
        if v is not None:
            out["scalars"][k] = float(v["mean"] if isinstance(v, dict) else v)
    return out


def make_card(name: str, run: LoadedRun, job: dict[str, Any], results: dict[str, Any],
              check: dict[str, Any]) -> dict[str, Any]:
    """The card of shipped model `name`: run is the model, job the training job's summary.json
    (command, commit, timings), results its evaluation's results.json, check `card_check`."""
    cfg = run.config
    timings = job.get("timings_s", {})
    return {
        "name": name, "kind": run.kind, "command": job.get("command"),
        "commit": job.get("commit"), "date": job.get("date"), "device": job.get("device"),
        "jax": job.get("jax"), "seeds": {"train": cfg.train.seed, "data": cfg.data.seed},
        "wall_s": {k: v for k, v in timings.items()
                   if not k.startswith("train ") or k.startswith(f"train {run.kind}")
                   or "autoencoder" in k or "all stages" in k},
        "trained_on": {"trajectories": cfg.data.n_traj, "frames": cfg.data.n_frames,
                       "image": [cfg.render.height, cfg.render.width],
                       "schedule": cfg.train.schedule},
        "held_out": held_out_numbers(results, run.kind),
        "check": {"eval": json.loads(json.dumps(CHECK_EVAL.__dict__, default=str)), **check},
    }


def card_markdown(card: dict[str, Any]) -> str:
    """README.md of a shipped model from its card."""
    t = card["trained_on"]
    ho = card["held_out"]
    lines = [f"# {card['name']}", "",
             f"The {card['kind']} latent dynamics model (`contactjax.load({card['name']!r})`), "
             f"trained by `{card['command']}` at commit `{card['commit']}` on "
             f"{card['date']} ({card['device']}, JAX {card['jax']}); train seed "
             f"{card['seeds']['train']}, data seed {card['seeds']['data']}.", "",
             f"Trained on {t['trajectories']} simulated trajectories of {t['frames']} frames, "
             f"{t['image'][0]}x{t['image'][1]} RGB-D, {t['schedule']} schedule.", "",
             "## Wall time", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in card["wall_s"].items() if v is not None]
    lines += ["", f"## Held-out numbers ({ho['split']} split, {ho['n_seeds']} seed)", "",
              "| metric | " + " | ".join(sorted({h for m in ho["metrics"].values()
                                                   for h in m if h != "label"},
                                                  key=lambda h: float(h.split()[0]))) + " |"]
    hs = lines[-1].split(" | ")[1:]
    hs[-1] = hs[-1].rstrip(" |")
    lines.append("|---|" + "---|" * len(hs))
    for m in ho["metrics"].values():
        lines.append(f"| {m['label']} | " + " | ".join(
            "-" if m.get(h) is None else f"{m[h]:.3g}" for h in hs) + " |")
    for b, v in ho["baselines"].items():
        lines.append(f"| {b} baseline: latent rollout error / variance | " + " | ".join(
            "-" if v.get(h) is None else f"{v[h]:.3g}" for h in hs) + " |")
    lines += ["", "On encoded latents: " + ", ".join(
        f"{k} {v:.3g}" for k, v in ho["scalars"].items()) + ".", "",
        "## Check", "",
        "`tests/test_shipped.py` evaluates the model on "
        f"{card['check']['eval']['n_traj']} held-out trajectories simulated from its data "
        f"seed and compares with: t_0 {card['check']['t0']}, last horizon "
        f"{card['check']['last']}.", ""]
    return "\n".join(lines)


def write_card(directory: str | Path, card: dict[str, Any]) -> None:
    """directory/card.json and directory/README.md."""
    d = Path(directory)
    (d / CARD_FILE).write_text(json.dumps(card, indent=2))
    (d / CARD_README).write_text(card_markdown(card))


__all__ = ["CARD_FILE", "CARD_README", "CHECK_EVAL", "CHECK_METRICS", "card_check",
           "card_markdown", "held_out_numbers", "make_card", "write_card"]
