"""A sweep as concurrent `contactjax train` processes: the same runs as the in-process sweep."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from contactjax.config import Config, DataConfig, ModelConfig, RenderConfig, TrainConfig
from contactjax.train import checkpoint as ckpt
from contactjax.train.concurrent import LOG_FILE, Launch, _last_step, train_processes
from contactjax.train.sweep import parse_sweep, sweep_configs
from contactjax.train.trainer import train_sweep

# Real data (one tiny sim + render program, shared with the CLI tests) and a tiny model.
CFG = Config(data=DataConfig(n_traj=2, n_frames=12, K=3, H=2, stride=2, batch_size=4,
                             shard_traj=2, eval_traj=1),
             render=RenderConfig(width=16, height=16, chunk=64),
             model=ModelConfig(latent_dim=2, enc_channels=(4,), dec_channels=(4,), mlp_width=8,
                               mlp_depth=1, classifier_width=8),
             train=TrainConfig(steps=4, warmup_steps=1, steps_per_call=2, eval_every=2,
                               checkpoint_every=2, eval_batches=1))


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    root = tmp_path_factory.mktemp("concurrent")
    configs = sweep_configs(CFG, parse_sweep("seeds=2"))
    swept = train_sweep(configs, root / "sweep", progress=False)
    results = train_processes(configs, root / "procs", Launch(processes=2), progress=False)
    return root, configs, swept, results


def test_each_process_trains_the_run_the_sweep_program_trains(both):
    root, configs, swept, results = both
    assert [r.status for r in results] == ["finished", "finished"]
    assert [r.step for r in results] == [4, 4]
    for i, r in enumerate(results):
        assert r.run_dir == root / "procs" / f"run_{i:03d}"
        assert ckpt.read_config(r.run_dir) == configs[i]
        state, _ = ckpt.load_checkpoint(r.run_dir)
        # the same run: a child is another process, whose XLA code may round differently
        # in the last bits (issue 32), and 4 Adam steps keep such differences at float32
        # rounding; a different run (another seed, data or step count) is off by far more
        for a, b in zip(jax.tree_util.tree_leaves(state["params"]),
                        jax.tree_util.tree_leaves(swept.params[i]), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
        assert _last_step(r.run_dir) == 4
        assert (r.run_dir / LOG_FILE).exists()


def test_a_finished_sweep_started_again_trains_nothing(both):
    root, configs, _, results = both
    before = [(r.run_dir / ckpt.CHECKPOINT_FILE).read_bytes() for r in results]
    again = train_processes(configs, root / "procs", Launch(processes=1), progress=False)
    assert [r.status for r in again] == ["finished", "finished"]
    assert [(r.run_dir / ckpt.CHECKPOINT_FILE).read_bytes() for r in again] == before


def test_a_child_that_fails_is_reported_with_its_log(tmp_path):
    (tmp_path / "run_000").mkdir()
    (tmp_path / "run_000" / ckpt.CHECKPOINT_FILE).write_bytes(b"x")  # --no-resume refuses it
    with pytest.raises(RuntimeError, match=r"exited with status 2: .*already holds a checkpoint"):
        train_processes([CFG], tmp_path, Launch(processes=1, resume=False), progress=False)


def test_launch_and_last_step_errors_and_edges(tmp_path):
    with pytest.raises(ValueError, match="processes=0 is invalid"):
        Launch(processes=0)
    with pytest.raises(ValueError, match="memory_fraction=1.5 is invalid"):
        Launch(processes=2, memory_fraction=1.5)
    assert Launch(processes=3).fraction == pytest.approx(0.3)
    assert Launch(processes=1).fraction == 0.75
    with pytest.raises(ValueError, match="at least one run"):
        train_processes([], tmp_path, Launch(processes=1))
    assert _last_step(tmp_path) == 0
    lines = [{"kind": "event", "step": 0}, {"kind": "train", "step": 20, "loss": 1.0},
             {"kind": "eval", "step": 20}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert _last_step(tmp_path) == 20
