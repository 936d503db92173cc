"""The cpu preset's goals over seeds (issue 31, item 3): one main job per seed, then one
evaluation of every seed's two models together, so each metric has a mean and a 95% interval.

    python experiments/cpu_preset.py --out OUT [--seeds 0,1,2] [--jobs 1] [--no-evaluate]
        [--set PATH=VALUE] [--no-progress]

Seed S is `contactjax run --preset cpu --set data.seed=S --set train.seed=S --out OUT/seed_S`:
its own data, autoencoder, both kinds and report, with the stage times in its summary.json
(a seed whose job finished is not run again; OUT/seed_S may be a link to a job run by hand).
`--jobs 2` runs two seeds at once (on 2 cores two trainings get ~1.6x the throughput of one;
a seed's wall time is then not the preset's: time the preset with --jobs 1). Then every
finished seed's residual/ and blackbox/ are evaluated with the main job's full evaluation
(`main_job.FULL_EVAL`: 1 s rollouts of held-out windows, the pose probe, hold / DMDc /
eDMDc) into OUT/evaluation/ (report.md, results.json: the source for `experiments/record.py
--scale cpu --targets cpu_preset`). Resumable: the main jobs resume, the evaluation reuses
each finished run's stored result.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root

from contactjax.main_job import FULL_EVAL, MODEL_KINDS  # noqa: E402


def seed_command(seed: int, out: Path, sets: list[str], progress: bool) -> list[str]:
    """The main job of one seed, as a command line."""
    cmd = [sys.executable, "-m", "contactjax", "run", "--preset", "cpu",
           "--set", f"data.seed={seed}", "--set", f"train.seed={seed}",
           "--out", str(out / f"seed_{seed}")]
    for s in sets:
        cmd += ["--set", s]
    return cmd + ([] if progress else ["--no-progress"])


def run_seed(seed: int, out: Path, sets: list[str], progress: bool) -> tuple[int, int, float]:
    """Runs (or resumes) one seed's main job, its output in OUT/seed_S.log; returns (seed,
    exit status, wall seconds). A seed whose job finished is left as it is (running it again
    would evaluate again and overwrite its report and stage times)."""
    t0 = time.perf_counter()
    if job_finished(out / f"seed_{seed}"):
        return seed, 0, 0.0
    with open(out / f"seed_{seed}.log", "a") as log:
        rc = subprocess.call(seed_command(seed, out, sets, progress), stdout=log,
                             stderr=subprocess.STDOUT)
    return seed, rc, time.perf_counter() - t0


def job_finished(job: Path) -> bool:
    try:
        return json.loads((job / "summary.json").read_text()).get("status") == "finished"
    except (OSError, ValueError):
        return False


def finished_runs(out: Path, seeds: list[int]) -> list[Path]:
    """The run directories of every seed whose main job finished, kind by kind."""
    runs = []
    for kind in MODEL_KINDS:
        for s in seeds:
            d = out / f"seed_{s}" / kind
            if job_finished(out / f"seed_{s}") and d.is_dir():
                runs.append(d)
    return runs


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"--seeds: expected distinct integers, got {text!r}")
    return seeds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--jobs", type=int, default=1, help="seeds trained at once (default 1)")
    p.add_argument("--no-evaluate", action="store_true", help="train only")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    if a.jobs < 1:
        raise SystemExit(f"--jobs: expected >= 1, got {a.jobs}")
    a.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(a.jobs) as pool:
        done = list(pool.map(lambda s: run_seed(s, a.out, a.set, not a.no_progress), seeds))
    failed = [s for s, rc, _ in done if rc != 0]
    for s, rc, wall in done:
        print(f"seed {s}: exit {rc}, {wall / 60:.1f} min (log: {a.out}/seed_{s}.log)")
    if failed:
        print(f"seeds {failed} did not finish; run the same command again to resume them")
        return 1
    if a.no_evaluate:
        return 0
    from contactjax.eval import evaluate_runs
    runs = finished_runs(a.out, seeds)
    meta = {"command": "python experiments/cpu_preset.py " + " ".join(argv or sys.argv[1:])}
    paths = evaluate_runs(runs, FULL_EVAL, a.out / "evaluation", progress=not a.no_progress,
                          meta=meta)
    print(f"report: {paths['report']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
