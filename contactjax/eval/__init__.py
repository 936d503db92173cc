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
  evaluate   the pipeline: held-out and out-of-distribution splits, every model variant.
  report     aggregation over seeds, targets, markdown, PNG plots, GIF videos, JSON.
  commands   `contactjax evaluate RUN_DIR...` (add_evaluate_arguments, evaluate_command).
"""

from contactjax.eval.evaluate import evaluate_run, evaluate_runs, load_run
from contactjax.eval.report import aggregate, check_targets, write_report
from contactjax.eval.results import Row, RunEvaluation, Variant
from contactjax.eval.stats import t_interval

__all__ = ["Row", "RunEvaluation", "Variant", "aggregate", "check_targets", "evaluate_run",
           "evaluate_runs", "load_run", "t_interval", "write_report"]
