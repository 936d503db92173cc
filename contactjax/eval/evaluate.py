"""Evaluating trained models on held-out windows: `contactjax evaluate` and the main job's
brief evaluation share this one path.

For every run (a run directory of `contactjax train`, or parameters in memory):

1. **Fit data** (only when `EvalConfig.needs_fit`): the first `EvalConfig.fit_traj`
   trajectories of the run's own training pool (same keys as the trainer's on-device pool:
   chunk c of `fold_in(key(DataConfig.seed), 0)`), cut into training-length windows and
   encoded. On these latents the linear pose probe (`probes`) and the classical baselines
   (`baselines`: hold, DMDc, eDMDc, SINDYc) are fitted, in this run's latent space.
2. **Held-out splits**: `split_windows` simulates them from keys the trainer never uses
   (`fold_in(key, 2)` in distribution, `fold_in(key, 3)` out of distribution), long enough for
   windows of `horizon_s` seconds; the OOD split changes the objects' size, mass and friction
   ranges (`OODConfig`) and nothing else. The main job instead passes the training run's own
   held-out pool (`pool_windows`).
3. For each window: encode x(t_i) at every window time (the targets of eq. 19), roll out from
   x(t_0) alone under the recorded controls (the model's latent ODE with the soft gate, and
   with the hard gate 1{ĉ > 0.5}; and every baseline), decode, classify, probe, and accumulate
   per-horizon sums (`metrics`). A rollout that becomes non-finite (the ODE solver failed, or a
   baseline diverged) is excluded from the means of its variant and counted in
   `diverged_fraction`.

Windows are gathered from a compact on-device `Pool` one batch at a time, so the evaluation's
memory does not grow with the number of windows. The result of one run is a
`results.RunEvaluation`; `evaluate_runs` writes the report (`report.write_report`).

This module is the pipeline; each step has its own module: `splits` (which held-out splits,
their Configs and keys), `simulate` (records of simulated trajectories, probe targets),
`windows` (WindowSet, the fit and split windows, DataCache), `runs` (LoadedRun, loading run
directories), `fit` (the probe and baselines in a run's latent space), `sums` (the jitted
per-batch metric sums and their accumulation), `video` (the first window's GIF) and `store`
(per-run results kept for resuming).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from contactjax.config import EvalConfig
from contactjax.eval import baselines as bl
from contactjax.eval import probes as pr
from contactjax.eval import report as rp
from contactjax.eval.fit import LatentFit, fit_in_latent_space
from contactjax.eval.results import BASELINE_LABELS, Row, RunEvaluation, Variant
from contactjax.eval.runs import LoadedRun, expand_run_dirs, load_run, unique_names
from contactjax.eval.splits import describe_ood
from contactjax.eval.store import load_run_result, save_run_result
from contactjax.eval.sums import (
    Sums,
    encode_times,
    encoded_sums,
    eval_spec,
    finish_encoded,
    finish_rollout,
    model_rollout,
    rollout_sums,
)
from contactjax.eval.video import video_payload
from contactjax.eval.windows import DataCache, WindowSet, fit_windows, split_windows


def _variants(run: LoadedRun, ecfg: EvalConfig, fit: LatentFit) -> list[Variant]:
    out = [Variant(run.kind, "soft")]
    if run.kind == "residual" and ecfg.hard_gate:
        out.append(Variant(run.kind, "hard"))
    return out + [Variant(run.kind, None, k) for k in fit.baselines]


def _evaluate_split(run: LoadedRun, ecfg: EvalConfig, fit: LatentFit, split: str,
                    ws: WindowSet, tick: Callable[[int], Any] | None,
                    video: dict[str, Any] | None) -> list[Row]:
    """Every variant's row on one split; fills `video` (when not None and empty) with the
    payload of the split's first window."""
    spec, s = run.spec, ws.data.stride
    n_sym = pr.yaw_symmetry(run.config.sim.objects[0].kind)
    # only the rollout needs the longer step budget; everything else keeps the run's spec (and
    # so shares its compiled programs)
    ode_spec = eval_spec(spec, ws.data.H * s, ecfg.max_steps_per_interval)
    variants = _variants(run, ecfg, fit)
    sums = {v: Sums() for v in variants}
    enc, status_bad = Sums(), 0
    for b, t, valid in ws.batches(ecfg.batch_size):
        x_true = encode_times(run.params, spec, b.frames)
        enc.add(encoded_sums(run.params, spec, b, t, x_true, fit.probe, valid, n_sym))
        for v in variants:
            if v.learned:
                x_hat, status = model_rollout(run.params, ode_spec, x_true[:, 0], b.u, b.dt, s,
                                              v.gate == "hard")
                status_bad += int(np.asarray(status) != 0)
                if video is not None and not video and v.gate == "soft":
                    video.update(video_payload(run, b, x_hat))
            else:
                x_hat = bl.jit_rollout_baseline(fit.baselines[v.baseline], x_true[:, 0], b.u)
            sums[v].add(rollout_sums(run.params, spec, b, t, x_true, x_hat, fit.probe, valid,
                                     n_sym))
        if tick is not None:
            tick(1)
    scale = enc.spread()
    encoded = finish_encoded(enc.total, scale)
    rows = []
    for v in variants:
        ph, sc = finish_rollout(sums[v].total, scale)
        if v.learned:
            sc.update(encoded, ode_failed_batches=float(status_bad))
        sc.update(fit.notes.get(v.baseline, {}))
        rows.append(Row(split=split, variant=v, per_horizon=ph, scalars=sc))
    return rows


def evaluate_run(run: LoadedRun, ecfg: EvalConfig, split_ws: dict[str, WindowSet],
                 fit_ws: WindowSet | None = None,
                 tick: Callable[[int], Any] | None = None) -> RunEvaluation:
    """Every metric of one run on every split.

    Args:
      run: the trained model.
      ecfg: what to measure.
      split_ws: {split: held-out windows} (`split_windows`, or `pool_windows`); all of one
        window geometry.
      fit_ws: training-distribution windows (`fit_windows`) for the probe and the baselines;
        needed when `ecfg.needs_fit`.
      tick: called with 1 after every evaluated batch (a progress bar's update).

    Returns:
      the RunEvaluation (with the video payload of the first window of the first split when
      `ecfg.video`).

    Raises:
      ValueError: no split, splits of different window geometries, or missing fit windows.
    """
    if not split_ws:
        raise ValueError("split_ws: expected at least one split of held-out windows")
    geometry = {(ws.data.H, ws.data.stride) for ws in split_ws.values()}
    if len(geometry) != 1:
        raise ValueError(f"split_ws: the splits' windows differ in (H, stride): {geometry}")
    fit = fit_in_latent_space(run, fit_ws, ecfg)
    ws0 = next(iter(split_ws.values()))
    interval = ws0.data.stride * run.config.sim.frame_dt
    video: dict[str, Any] | None = {} if ecfg.video else None
    rows = [r for split, ws in split_ws.items()
            for r in _evaluate_split(run, ecfg, fit, split, ws, tick, video)]
    return RunEvaluation(run=run.name, kind=run.kind, seed=run.seed, step=run.step,
                         checkpoint=run.checkpoint, path=str(run.path),
                         horizons_s=(np.arange(ws0.data.H + 1) * interval).tolist(), rows=rows,
                         video=video or None)


def evaluate_runs(run_dirs: Sequence[str | Path], ecfg: EvalConfig, out_dir: str | Path, *,
                  progress: bool = True, meta: dict[str, Any] | None = None,
                  resume: bool = True, checkpoint: str = "latest") -> dict[str, Any]:
    """Evaluates runs and writes report.md, results.json, plots/ and videos/ into out_dir.

    Each run's result is stored in out_dir/per_run/ as soon as it is computed; with `resume`,
    a run whose stored result matches its directory, step and `ecfg` is not evaluated again, so
    an interrupted evaluation continues where it stopped.

    Args:
      run_dirs: run directories, or sweep directories whose run_*/ children are runs.
      ecfg: what to measure.
      out_dir: the report directory.
      progress: show a tqdm progress bar (one tick per evaluated batch).
      meta: extra facts for the report header.
      resume: reuse stored per-run results (False: evaluate every run again).
      checkpoint: evaluate each run's "latest" or "best" (lowest held-out loss) checkpoint.

    Returns:
      the `report.write_report` paths plus "runs": the RunEvaluations.

    Raises:
      FileNotFoundError: a path that is not a run; ValueError: runs of incompatible horizons.
    """
    dirs = expand_run_dirs(run_dirs)
    names = unique_names(dirs)
    runs = [load_run(d, n, checkpoint) for d, n in zip(dirs, names, strict=True)]
    n_split = 1 + (ecfg.ood is not None)
    per_run = n_split * math.ceil(ecfg.n_traj * ecfg.starts_per_traj / ecfg.batch_size)
    bar = tqdm(total=len(runs) * per_run, desc="evaluate", unit="batch", disable=not progress)
    cache = DataCache(progress=lambda msg: bar.set_postfix_str(msg, refresh=True))
    out = Path(out_dir)
    results = []
    for r in runs:
        bar.set_postfix_str(f"{r.name} ({r.kind})", refresh=True)
        res = load_run_result(out, r, ecfg) if resume else None
        if res is None:
            fit = fit_windows(r, ecfg, cache) if ecfg.needs_fit else None
            res = evaluate_run(r, ecfg, split_windows(r, ecfg, cache), fit, tick=bar.update)
            save_run_result(out, r, ecfg, res)
        else:
            bar.update(per_run)
        results.append(res)
    bar.close()
    info = {"runs": ", ".join(f"{r.name} ({r.kind}, seed {r.seed}, {r.checkpoint} "
                              f"checkpoint: step {r.step})" for r in runs),
            "horizon": f"{results[0].horizons_s[-1]:.3g} s in "
                       f"{len(results[0].horizons_s) - 1} window intervals",
            "held-out windows per split": ecfg.n_traj * ecfg.starts_per_traj,
            "baselines": (", ".join(BASELINE_LABELS[b] for b in ecfg.baselines) or "none") +
                         (f" (eDMDc dictionary: {ecfg.edmd_dictionary})"
                          if "edmdc" in ecfg.baselines else ""),
            "OOD split": describe_ood(ecfg.ood),
            "device": f"{jax.devices()[0].device_kind} ({jax.default_backend()})"}
    info.update(meta or {})
    paths = rp.write_report(out, results, meta=info)
    paths["runs"] = results
    return paths


__all__ = ["evaluate_run", "evaluate_runs"]
