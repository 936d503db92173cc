"""The planner's settings tuned on a learned model's latents: how the defaults for learned
models (`control.closed_loop.LATENT_PLANNER`, `LATENT_COST`) were chosen
(experiments/RESULTS.md, "Control with the cpu models").

    python experiments/control_sweep.py --run cpu-residual --out DIR [--task push]
        [--episodes 16] [--seed 1] [--batch 16] [--base NAME=VALUE,...]
        [--variants "name:k=v,k=v;name:k=v"]

Every variant is the base settings (`--base`, over PlannerConfig's defaults and the task's
`default_cost`) with a few PlannerConfig or CostConfig fields replaced (a field name picks
its config; CostConfig's are w_m, w_e, terminal_weight, action_weight, mask_weight). Each
runs the same closed-loop episodes of the task's evaluation set drawn with `--seed` (default
1: the tuning episodes are not the evaluation set of `contactjax control`, whose seed is 0) and
appends one line to DIR/sweep.jsonl: successes, the median final object error and its ratio
to the start's distance, the one-step prediction error, the planning time per replanning step
of the batch. A rerun skips the variants already in the file, so a
killed sweep resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root

import jax  # noqa: E402
import numpy as np  # noqa: E402

from contactjax.config import Config, CostConfig, PlannerConfig, TaskConfig  # noqa: E402
from contactjax.control import closed_loop, tasks  # noqa: E402
from contactjax.control import env as envlib  # noqa: E402
from contactjax.model import api  # noqa: E402

COST_FIELDS = {f.name for f in dataclasses.fields(CostConfig)}
PLANNER_FIELDS = {f.name for f in dataclasses.fields(PlannerConfig)}

# one field (or two that belong together) changed at a time from the base
VARIANTS = (
    "base:;"
    "ode_model:ode=model;"
    "h4:horizon=4;h12:horizon=12;h16:horizon=16;"
    "s64:samples=64,elites=8;s256:samples=256,elites=32;"
    "it2:iterations=2;it8:iterations=8;"
    "wm0.05:w_m=0.05;wm1:w_m=1.0;"
    "aw0:action_weight=0;aw0.01:action_weight=0.01;"
    "term1:terminal_weight=1;term16:terminal_weight=16;"
    "mask1:mask_weight=1;mask10:mask_weight=10;"
    "std0.3:init_std=0.3;std1:init_std=1.0"
)
BASE = "ode=rk4,samples=128,elites=16,iterations=4"


def _value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_fields(text: str) -> dict:
    """`k=v,k=v` -> {k: v} (ints, floats, else strings); unknown fields are an error."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        k, sep, v = item.partition("=")
        if not sep or k not in COST_FIELDS | PLANNER_FIELDS:
            raise ValueError(f"{item!r}: expected FIELD=VALUE with a PlannerConfig or "
                             f"CostConfig field, got {k!r}")
        out[k] = _value(v)
    return out


def parse_variants(text: str) -> list[tuple[str, dict]]:
    """`name:k=v,...;name:...` -> [(name, fields)]."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        name, _, fields = item.partition(":")
        out.append((name.strip(), parse_fields(fields)))
    return out


def controller(task: TaskConfig, fields: dict) -> closed_loop.Controller:
    """The latent Controller of the fields over PlannerConfig's and the oracle's CostConfig
    defaults (so a sweep's rows do not change when the learned-model defaults do)."""
    planner = {k: v for k, v in fields.items() if k in PLANNER_FIELDS}
    cost = {k: v for k, v in fields.items() if k in COST_FIELDS}
    return closed_loop.Controller(
        kind="latent", task=task, planner=PlannerConfig(**planner),
        cost=dataclasses.replace(closed_loop.default_cost(task.name, "oracle"), **cost))


def run_variant(env, model, episodes, task, fields: dict, batch: int, seed: int) -> dict:
    """Closed-loop episodes of one variant, batch by batch; their summary."""
    ctrl = controller(task, fields)
    records, plan_ms, compile_s = [], [], 0.0
    t0 = time.perf_counter()
    n = int(np.asarray(episodes.index).shape[0])
    for start in range(0, n, batch):
        eps = tasks.take(episodes, np.arange(start, min(n, start + batch)))
        out = closed_loop.run_episodes(env, ctrl, eps, jax.random.fold_in(jax.random.key(seed),
                                                                          1), model=model)
        records += out.records
        plan_ms += out.plan_ms
        compile_s += out.compile_s
    err = np.array([r["final_pos_err_m"] for r in records])
    dist = np.array([r["goal_dist_m"] for r in records])
    return {"successes": int(sum(r["success"] for r in records)), "episodes": len(records),
            "median_final_err_m": float(np.median(err)),
            "median_err_ratio": float(np.median(err / dist)),
            "mean_pred_err": float(np.mean([r["pred_err"] for r in records])),
            "plan_ms_per_step": float(np.median(plan_ms)) if plan_ms else None,
            "compile_s": compile_s, "wall_s": time.perf_counter() - t0,
            "planner": dataclasses.asdict(ctrl.planner), "cost": dataclasses.asdict(ctrl.cost)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a trained model (run directory or name)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--task", default="push")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--base", default=BASE, help="k=v,... over PlannerConfig's defaults")
    p.add_argument("--variants", default=VARIANTS)
    a = p.parse_args(argv)
    base = parse_fields(a.base)
    variants = parse_variants(a.variants)
    model = api.load(a.run)
    cfg = Config.load(api.run_directory(a.run) / api.CONFIG_FILE)
    env = envlib.make_env(cfg)
    task = TaskConfig(name=a.task, episodes=a.episodes, seed=a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    log = a.out / "sweep.jsonl"
    done = {(r["run"], r["task"], r["name"], json.dumps(r["fields"], sort_keys=True))
            for r in map(json.loads, log.read_text().splitlines())} if log.is_file() else set()
    episodes = tasks.evaluation_set(env, task)
    for name, fields in variants:
        fields = {**base, **fields}
        if (a.run, a.task, name, json.dumps(fields, sort_keys=True)) in done:
            continue
        row = {"run": a.run, "task": a.task, "name": name, "fields": fields, "seed": a.seed,
               **run_variant(env, model, episodes, task, fields, a.batch, a.seed)}
        with log.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"{name:>10}: {row['successes']:2d}/{row['episodes']} success, median err "
              f"{100 * row['median_final_err_m']:.1f} cm (ratio {row['median_err_ratio']:.2f}),"
              f" pred {row['mean_pred_err']:.3f}, {row['plan_ms_per_step']:.0f} ms/step, "
              f"{row['wall_s']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
