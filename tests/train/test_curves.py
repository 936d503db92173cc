"""Time-to-convergence from metrics.jsonl (contactjax.train.curves)."""

import dataclasses
import json

import numpy as np
import pytest

from contactjax.train import curves as cv


def _brute_first_within(values, tol):
    best = min(values)
    for k in range(len(values)):
        if all(v <= best + tol * abs(best) for v in values[k:]):
            return k
    return None


@pytest.mark.parametrize("tau", [300.0, 1500.0])
def test_converged_at_matches_a_brute_force_scan(tau):
    steps = np.arange(1, 17) * 1000
    rng = np.random.default_rng(0)
    vals = 0.1 + np.exp(-steps / tau) + 1e-4 * rng.standard_normal(steps.size)
    c = cv.converged_at(steps, vals, 0.02)
    k = _brute_first_within(list(vals), 0.02)
    assert c["step"] == steps[k] and c["best"] == pytest.approx(vals.min())
    assert c["final"] == pytest.approx(vals[-1]) and c["still_improving"] is False


def test_a_curve_still_falling_is_flagged():
    steps = np.arange(1, 9) * 100
    c = cv.converged_at(steps, 1.0 - 0.1 * np.arange(8), 0.02)
    assert c["step"] == 800 and c["still_improving"] is True


def test_a_curve_that_rose_after_its_best_has_not_converged(tmp_path):
    """Final value 30% above the best (tol 2%): no evaluation from which all later ones are
    within tol, so no step, and the run's row says rose, not converged."""
    steps = np.arange(1, 8) * 1000
    vals = [0.0042, 0.0037, 0.0030, 0.0034, 0.0034, 0.0036, 0.0039]
    c = cv.converged_at(steps, vals, 0.02)
    assert c["step"] is None and c["rose"] is True and c["still_improving"] is False
    assert _brute_first_within(vals, 0.02) is None
    recs = _records() + [{"kind": "eval", "step": int(s), "dynamics": v, "mask_m": 0.1,
                          "mask_e": 0.1, "flow_m": 0.1, "flow_e": 0.1}
                         for s, v in zip(steps, vals, strict=True)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    rows = {r["term"]: r for r in cv.run_convergence(tmp_path, tol=0.02)}
    assert rows["dynamics"]["converged"] is False and rows["dynamics"]["rose"] is True
    assert rows["mask_m"]["converged"] is True and rows["mask_m"]["rose"] is False
    assert rows["all"]["converged"] is False and rows["all"]["rose"] is True


def test_converged_at_edge_cases_and_errors():
    assert cv.converged_at([1, 2, 3], [1.0, np.nan, 0.5], 0.02)["step"] is None
    assert cv.converged_at([1], [1.0], 0.02)["step"] is None
    with pytest.raises(ValueError, match="tol"):
        cv.converged_at([1, 2], [1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="equal 1-d lengths"):
        cv.converged_at([1, 2], [1.0], 0.1)


def _records():
    """Two process segments: compile 10 s, steps 100 and 200 at 4 s and 8 s; then a resume from
    200 that compiles in 5 s and logs step 300 at 3 s."""
    recs = [{"kind": "event", "step": 0, "event": "compiled", "compile_s": 10.0},
            {"kind": "train", "step": 100, "wall_s": 4.0},
            {"kind": "train", "step": 200, "wall_s": 8.0},
            {"kind": "event", "step": 200, "event": "compiled", "compile_s": 5.0},
            {"kind": "train", "step": 300, "wall_s": 3.0}]
    return recs


def test_wall_clock_stitches_resumed_segments():
    steps, secs = cv.wall_clock(_records())
    np.testing.assert_array_equal(steps, [100, 200, 300])
    np.testing.assert_allclose(secs, [14.0, 18.0, 18.0 + 5.0 + 3.0])


def test_run_convergence_reads_a_metrics_file(tmp_path):
    recs = _records()
    for step, dyn in ((100, 1.0), (150, 0.5), (200, 0.3), (250, 0.3), (300, 0.3)):
        recs.append({"kind": "eval", "step": step, "dynamics": dyn, "mask_m": 0.1,
                     "mask_e": 0.1, "flow_m": 0.1, "flow_e": 0.1, "contact": 0.4, "loss": 1.0})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    rows = {r["term"]: r for r in cv.run_convergence(tmp_path, tol=0.02)}
    assert rows["dynamics"]["converged"] is True and rows["dynamics"]["step"] == 200
    assert rows["dynamics"]["minutes"] == pytest.approx(18.0 / 60.0)
    assert rows["mask_m"]["step"] == 100
    # "all": the last of the model terms' steps; the total and contact do not count
    assert rows["all"]["converged"] is True and rows["all"]["step"] == 200
    assert rows["all"]["total_minutes"] == pytest.approx(26.0 / 60.0)
    # at step 150 the clock is interpolated between the train records at 100 and 200
    late = [dict(r) for r in recs]
    for r in late:
        if r.get("kind") == "eval" and r["step"] >= 150:
            r["dynamics"] = 0.5 if r["step"] == 150 else 0.49
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in late))
    row = {r["term"]: r for r in cv.run_convergence(tmp_path, tol=0.05)}["dynamics"]
    assert row["step"] == 150 and row["minutes"] == pytest.approx(16.0 / 60.0)


def test_run_convergence_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="metrics.jsonl"):
        cv.run_convergence(tmp_path)
    (tmp_path / "metrics.jsonl").write_text(json.dumps(_records()[1]) + "\n")
    with pytest.raises(ValueError, match="no eval records"):
        cv.run_convergence(tmp_path)


def test_wall_clock_counts_data_time_of_each_segment():
    recs = _records()
    recs.insert(0, {"kind": "event", "step": 0, "event": "data", "data_s": 30.0})
    recs.insert(4, {"kind": "event", "step": 200, "event": "data", "data_s": 2.0})
    steps, secs = cv.wall_clock(recs)
    np.testing.assert_array_equal(steps, [100, 200, 300])
    np.testing.assert_allclose(secs, [30.0 + 10.0 + 4.0, 48.0, 48.0 + 2.0 + 5.0 + 3.0])


def test_run_convergence_judges_only_evaluations_after_a_heldout_change(tmp_path):
    """Evaluations before a "heldout_changed" event measured other trajectories: a curve
    that is flat after the change converged at its first evaluation there, whatever came
    before (here lower values that would otherwise be the best)."""
    recs = _records()
    pre = [(100, 0.1), (150, 0.1)]
    post = [(200, 0.3), (250, 0.3), (300, 0.3), (350, 0.3)]
    for step, dyn in pre:
        recs.insert(2, {"kind": "eval", "step": step, "dynamics": dyn})
    recs.append({"kind": "event", "step": 150, "event": "heldout_changed",
                 "changes": {"data.eval_traj": [8, 256]}})
    recs += [{"kind": "eval", "step": s, "dynamics": v} for s, v in post]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    row = {r["term"]: r for r in cv.run_convergence(tmp_path, tol=0.02)}["dynamics"]
    assert row["evals"] == len(post) and row["best"] == pytest.approx(0.3)
    assert row["converged"] is True and row["step"] == 200 and row["heldout_since"] == 150
    # without the event all six evaluations count, 0.1 is the best and the curve rose
    plain = [r for r in recs if r.get("event") != "heldout_changed"]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in plain))
    row = {r["term"]: r for r in cv.run_convergence(tmp_path, tol=0.02)}["dynamics"]
    assert row["evals"] == 6 and row["heldout_since"] is None
    assert row["rose"] is True and row["converged"] is False and row["step"] is None


def test_model_sum_weights_the_five_model_terms_with_the_runs_loss_weights(tmp_path):
    """model_sum = sum_k w_k term_k over dynamics and the four reconstruction terms (the
    contact term and the total left out), weights from config.json, 1 without it."""
    from contactjax.config import Config, LossWeights

    rng = np.random.default_rng(3)
    names = ("dynamics", "mask_m", "mask_e", "flow_m", "flow_e")
    vals = rng.uniform(0.1, 1.0, size=(6, 5))
    recs = _records() + [{"kind": "eval", "step": 100 * (i + 1), "contact": 9.0, "loss": 9.0,
                          **dict(zip(names, v, strict=True))} for i, v in enumerate(vals)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    row = {r["term"]: r for r in cv.run_convergence(tmp_path)}["model_sum"]
    assert row["final"] == pytest.approx(vals[-1].sum())
    assert row["best"] == pytest.approx(vals.sum(axis=1).min())
    w = np.array([2.0, 0.5, 1.0, 3.0, 0.0])
    cfg = Config()
    cfg.replace(train=dataclasses.replace(
        cfg.train, loss_weights=LossWeights(**dict(zip(names, w, strict=True))))).save(
        tmp_path / "config.json")
    rows = cv.run_convergence(tmp_path)
    assert [r["term"] for r in rows][-2:] == ["model_sum", "all"]
    assert rows[-2]["final"] == pytest.approx(float(vals[-1] @ w))
