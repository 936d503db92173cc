"""Planner settings on the oracle (MJX as the planner's model): success and time to success.

The oracle's model is exact, so a setting that fails here fails for the planner's own
reasons; this is how the PlannerConfig defaults were chosen (experiments/RESULTS.md). Each
SPEC is comma-separated PlannerConfig fields, e.g. `horizon=8,action_repeat=3,samples=48`
(`kind=mppi` for MPPI). The environment is the default scene at --image pixels (the oracle
does not look at the images, so their size only changes the cost of rendering).

    python experiments/control_oracle_tuning.py --task push --episodes 4 \\
        "horizon=8,action_repeat=3,samples=48,elites=6,iterations=4" \\
        "horizon=4,action_repeat=3,samples=48,elites=6,iterations=4"
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np

from contactjax.config import Config, PlannerConfig, RenderConfig, TaskConfig
from contactjax.control import closed_loop, tasks
from contactjax.control import env as envlib


def _planner(spec: str) -> PlannerConfig:
    kw = dict(item.split("=", 1) for item in spec.split(",") if item)
    typed = {k: (v if k in ("kind", "ode") else float(v) if "." in v else int(v))
             for k, v in kw.items()}
    return PlannerConfig(**typed)


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("specs", nargs="+", help="PlannerConfig fields, comma-separated")
    p.add_argument("--task", default="push", choices=("reach", "push", "push_pose"))
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image", type=int, default=16, help="rendered frame size (pixels)")
    args = p.parse_args(argv)
    cfg = Config(render=RenderConfig(width=args.image, height=args.image, chunk=64))
    env = envlib.make_env(cfg)
    task = TaskConfig(name=args.task, episodes=args.episodes, seed=args.seed)
    episodes = tasks.evaluation_set(env, task)
    print(f"goals moved {np.round(100 * np.asarray(episodes.goal_dist), 1).tolist()} cm",
          flush=True)
    rows = []
    for spec in args.specs:
        ctrl = closed_loop.Controller(kind="oracle", task=task, planner=_planner(spec))
        t0 = time.perf_counter()
        out = closed_loop.run_episodes(env, ctrl, episodes, jax.random.key(0))
        rows.append({
            "spec": spec, "task": args.task,
            "success": f"{sum(r['success'] for r in out.records)}/{len(out.records)}",
            "time_to_success_s": [r["time_to_success_s"] for r in out.records],
            "final_pos_err_cm": [round(100 * r["final_pos_err_m"], 2) for r in out.records],
            "plan_ms_median": float(np.median(out.plan_ms)) if out.plan_ms else None,
            "wall_s": time.perf_counter() - t0})
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
