"""contactjax.eval: how well a trained latent model predicts, and in which units.

    from contactjax.config import EvalConfig
    from contactjax.eval import evaluate_runs
    evaluate_runs(["runs/residual", "runs/blackbox"], EvalConfig(horizon_s=2.0), "report/")

Modules:
  metrics    pure jnp metrics per window and horizon: latent rollout error (eq. 19), mask
             cross-entropy / IoU, masked flow MSE / end-point error, contact confusion counts,
             the pooled latent spread.
  probes     ridge probes from latents to the simulator's object and pusher pose (cm, degrees).
  baselines  DMDc, eDMDc (polynomial / RBF dictionary) and SINDYc fitted in a latent space.
  stats      Student's t intervals over seeds.
  results    typed results: Variant (model, gate, baseline), Row, RunEvaluation, Aggregate.
  evaluate   the pipeline: every run, split and model variant (evaluate_run, evaluate_runs).
  splits     the held-out splits: in distribution, out of distribution (OODConfig), keys.
  simulate   simulated records of held-out and fit trajectories, the probe's pose targets.
  windows    WindowSet: windows of an on-device pool, gathered a batch at a time; DataCache.
  runs       LoadedRun: a trained model, its config and where it came from; load_run.
  fit        the probe and the baselines fitted in a run's latent space.
  sums       jitted per-batch metric sums and their accumulation into per-horizon means.
  store      per-run results stored as computed, so an interrupted evaluation resumes.
  report     aggregation over seeds, targets, markdown, PNG plots, JSON.
  video      the first held-out window's truth and decoded rollout as a GIF.
  commands   `contactjax evaluate RUN_DIR...` (add_evaluate_arguments, evaluate_command).
"""

from contactjax.eval.evaluate import evaluate_run, evaluate_runs
from contactjax.eval.report import aggregate, check_targets, write_report
from contactjax.eval.results import Row, RunEvaluation, Variant
from contactjax.eval.runs import load_run
from contactjax.eval.stats import t_interval

__all__ = ["Row", "RunEvaluation", "Variant", "aggregate", "check_targets", "evaluate_run",
           "evaluate_runs", "load_run", "t_interval", "write_report"]
