"""The main job end to end on a tiny synthetic problem: report, interruption, resume, reuse."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from _train_helpers import tiny_model_config, tiny_pools

from contactjax.train import checkpoint as ckpt
from contactjax.train import main_job
from contactjax.train.engine import StopFlag


class StopAfter(StopFlag):
    """A stop request that arrives after the training loops have asked `calls` times."""

    def __init__(self, calls: int) -> None:
        super().__init__()
        self.left = calls

    def __bool__(self) -> bool:
        self.left -= 1
        if self.left < 0 and self.signum is None:
            self.request()
        return super().__bool__()


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_model_config(steps=4, steps_per_call=2, eval_every=2, checkpoint_every=2)
    return cfg, tuple(jax.device_put(p) for p in tiny_pools(cfg))


def params_of(run_dir):
    state, _ = ckpt.load_checkpoint(run_dir)
    return jax.tree_util.tree_leaves(state)


def segments_seconds(run_dir):
    """Sum over the run's processes of compile time + the last train record's loop time."""
    total, last_wall = 0.0, 0.0
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("event") == "compiled":  # a process starts
            total += last_wall + r["compile_s"]
            last_wall = 0.0
        elif r["kind"] == "train":
            last_wall = r["wall_s"]
    return total + last_wall


@pytest.fixture(scope="module")
def uninterrupted(setup, tmp_path_factory):
    cfg, pools = setup
    out = tmp_path_factory.mktemp("main_job")
    return out, main_job.run(cfg, out, progress=False, pools=pools)


def test_the_job_writes_its_report(uninterrupted):
    out, summary = uninterrupted
    assert summary["status"] == "finished"
    assert (out / "report.md").is_file() and (out / "report.png").stat().st_size > 0
    on_disk = json.loads((out / "summary.json").read_text())
    assert set(on_disk["models"]) == set(main_job.MODEL_KINDS)
    for kind in main_job.MODEL_KINDS:
        ev = on_disk["models"][kind]["evaluation"]
        assert len(ev["relative_rollout_error"]) == on_disk["config"]["data"]["H"] + 1
        assert ev["relative_rollout_error"][0] == pytest.approx(0.0, abs=1e-6)  # x̂(t_0) = x(t_0)
        assert ckpt.checkpoint_path(out / kind).is_file()
    text = (out / "report.md").read_text()
    assert all(kind in text for kind in main_job.MODEL_KINDS)


def test_an_interrupted_job_resumes_to_the_same_models(setup, uninterrupted, tmp_path):
    cfg, pools = setup
    ref_out, ref = uninterrupted
    # Stops after the residual model's first call: its checkpoint is written, nothing else runs.
    first = main_job.run(cfg, tmp_path, progress=False, pools=pools, stop=StopAfter(1))
    assert first["status"] == "interrupted" and first["message"].startswith("residual:")
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "interrupted"
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "blackbox").exists()
    again = main_job.run(cfg, tmp_path, progress=False, pools=pools)
    assert again["status"] == "finished"
    for kind in main_job.MODEL_KINDS:  # the CPU resumes exactly
        for a, b in zip(params_of(tmp_path / kind), params_of(ref_out / kind), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(again["models"][kind]["evaluation"]["rollout_error"],
                                   ref["models"][kind]["evaluation"]["rollout_error"],
                                   rtol=1e-6)
    # The report's training time spans both processes of the interrupted model.
    assert again["models"]["residual"]["segments"] == 2
    assert again["models"]["blackbox"]["segments"] == 1
    for kind in main_job.MODEL_KINDS:
        assert again["models"][kind]["train_wall_s"] == pytest.approx(
            segments_seconds(tmp_path / kind))
    report = (tmp_path / "report.md").read_text().splitlines()
    assert f"| residual | 2 | {again['models']['residual']['train_wall_s']:.1f} |" in report

def test_a_finished_run_in_the_output_is_not_trained_again(setup, uninterrupted, tmp_path):
    cfg, pools = setup
    ref_out, _ = uninterrupted
    seeded = tmp_path / "residual"
    seeded.mkdir()
    for name in (ckpt.CHECKPOINT_FILE, ckpt.CONFIG_FILE, "metrics.jsonl"):
        (seeded / name).write_bytes((ref_out / "residual" / name).read_bytes())
    before = (seeded / ckpt.CHECKPOINT_FILE).read_bytes()
    summary = main_job.run(cfg, tmp_path, progress=False, pools=pools)
    assert summary["status"] == "finished"
    assert (seeded / ckpt.CHECKPOINT_FILE).read_bytes() == before
    trains = [json.loads(ln) for ln in (seeded / "metrics.jsonl").read_text().splitlines()]
    ref_trains = (ref_out / "residual" / "metrics.jsonl").read_text().splitlines()
    assert len(trains) >= len(ref_trains)
    assert not [r for r in trains[len(ref_trains):] if r.get("kind") == "train"]
    # Its report keeps the seeded run's training time, not this process's few seconds.
    assert summary["models"]["residual"]["segments"] == 1
    assert summary["models"]["residual"]["train_wall_s"] == pytest.approx(
        segments_seconds(ref_out / "residual"))


def test_combine_spread_pools_groups_into_the_whole_sets_latent_scale():
    from contactjax.eval.metrics import latent_scale

    rng = np.random.default_rng(3)
    x = (5.0 + rng.normal(size=(6, 7, 4)) * rng.uniform(0.1, 2.0, size=(6, 1, 1))).astype(
        np.float32)  # 6 groups of 7 latents, offset far from 0 and unequal spreads
    means = x.mean(axis=1)
    m2 = np.square(x - means[:, None]).sum(axis=(1, 2))
    pooled = main_job.combine_spread(means, m2, count=7)
    whole = float(latent_scale(np.asarray(x, np.float64).reshape(-1, 4)))
    assert pooled == pytest.approx(whole, rel=1e-5)
    assert main_job.combine_spread(means[:1], m2[:1], 7) == pytest.approx(
        float(latent_scale(x[0])), rel=1e-5)
