"""Staged training's later stages from a finished autoencoder stage, then the full evaluation:
how the cpu preset's latent-dynamics settings and the resting-object prior were chosen
(experiments/RESULTS.md, "The cpu preset").

    python experiments/latent_stage.py --ae AE_DIR --out OUT [--preset cpu] [--data DIR]
        [--model residual|blackbox] [--set PATH=VALUE ...] [--eval-traj 64]

Trains stages 2 and 3 of the config (`contactjax.train.staged.train_staged` with `ae_dir`, so
the autoencoder is the one in AE_DIR, e.g. a main job's `autoencoder/`) into OUT (resumable),
then evaluates OUT with the main job's full evaluation (`main_job.FULL_EVAL`: 1 s rollouts of
held-out windows, probe, hold / DMDc / eDMDc) into OUT/evaluation. The pools must be the ones
the autoencoder was trained on: `--data DIR` (a dataset of the same configuration) or, without
it, simulated from the config's data seed as the main job does. The autoencoder stage's own
settings (StagedConfig.ae_*) must match AE_DIR's, or it is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root

from contactjax.config import resolve  # noqa: E402
from contactjax.eval.evaluate import evaluate_runs  # noqa: E402
from contactjax.main_job import FULL_EVAL  # noqa: E402
from contactjax.train import staged, trainer  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ae", type=Path, required=True, help="a finished autoencoder stage")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--model", choices=("residual", "blackbox"), default="residual")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE")
    p.add_argument("--eval-traj", type=int, default=FULL_EVAL.n_traj)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    cfg = resolve(a.preset, None, [f"model.kind={a.model}", *a.overrides])
    pools = trainer.load_pools(a.data, cfg) if a.data is not None else trainer.make_pools(cfg)
    res = staged.train_staged(cfg, a.out, pools=pools, ae_dir=a.ae, progress=not a.no_progress)
    if res.results[0].status != "finished":
        print(f"{a.out}: {res.results[0].status} ({res.results[0].message})")
        return 0
    ecfg = dataclasses.replace(FULL_EVAL, n_traj=a.eval_traj)
    paths = evaluate_runs([a.out], ecfg, a.out / "evaluation", progress=not a.no_progress)
    print(f"report: {paths['report']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
