"""Sweeps: the spec parser and a sweep (looped over runs or vmapped) equal to separate runs."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from _train_helpers import config, fit_task, make_data, make_task

from contactjax.train.metrics_log import read_metrics
from contactjax.train.sweep import parse_sweep, run_name, sweep_configs


def test_parse_cartesian_product():
    spec = parse_sweep(["seeds=2", "lr=1e-3,3e-4"], base_seed=5)
    assert spec.n_runs == 4
    assert spec.points() == [{"seed": 5, "lr": 1e-3}, {"seed": 5, "lr": 3e-4},
                             {"seed": 6, "lr": 1e-3}, {"seed": 6, "lr": 3e-4}]
    spec = parse_sweep("dynamics=0.1,1 seed=3,4,9")
    assert spec.n_runs == 6 and spec.points()[-1] == {"dynamics": 1.0, "seed": 9}


def test_sweep_configs_set_each_runs_train_config():
    cfgs = sweep_configs(config(), parse_sweep(["lr=0.1,0.2", "dynamics=0.5"]))
    assert [c.train.lr for c in cfgs] == [0.1, 0.2]
    assert all(c.train.loss_weights.dynamics == 0.5 for c in cfgs)
    assert all(c.train.loss_weights.mask_m == 1.0 for c in cfgs)
    with pytest.raises(ValueError, match=r"TrainConfig.lr=-1.0 is invalid"):
        sweep_configs(config(), parse_sweep(["lr=-1"]))


@pytest.mark.parametrize("items, match", [
    ([], "empty"),
    (["lr"], "not of the form name=v1,v2"),
    (["lr="], "not of the form"),
    (["lr=1e-3,,2"], "empty value"),
    (["lr=fast"], "'fast' is not a number"),
    (["lr=inf"], "must be finite"),
    (["seeds=0"], "seeds=0 must be >= 1"),
    (["seeds=2.5"], "is not an integer"),
    (["seed=-1"], "must be >= 0"),
    (["latent_dim=4,8"], "latent_dim cannot vary within one sweep program .*parameter shapes"),
    (["batch_size=8"], "batch_size cannot vary"),
    (["warmup_steps=1,2"], "warmup_steps cannot vary"),
    (["momentum=0.9"], "unknown setting 'momentum'"),
    (["seeds=2", "seed=1"], "seed is given twice"),
    (["lr=1e-3,1e-3"], "repeats a value"),
])
def test_parse_errors_are_one_line(items, match):
    with pytest.raises(ValueError, match=match) as e:
        parse_sweep(items)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("sweep_vmap", [False, True], ids=["loop", "vmap"])
def test_sweep_of_two_learning_rates_equals_two_runs(tmp_path, sweep_vmap):
    task, data = make_task(), make_data(jax.random.PRNGKey(1))
    base = config(steps=30, checkpoint_every=30)
    cfgs = sweep_configs(base, parse_sweep(["lr=0.1,0.02"]))
    dirs = [tmp_path / "sweep" / run_name(i) for i in range(2)]
    swept, res = fit_task(task, cfgs, dirs, data=data, sweep=True, progress=False,
                            sweep_vmap=sweep_vmap)
    assert [r.status for r in res] == ["finished", "finished"]
    swept = jax.device_get(swept)
    for i, c in enumerate(cfgs):
        single, _ = fit_task(task, [c], [tmp_path / f"single{i}"], data=data, progress=False)
        single = jax.device_get(single)
        run_i = jax.tree_util.tree_map(lambda x, i=i: x[i], swept.params)
        for a, b in zip(jax.tree_util.tree_leaves(single.params),
                        jax.tree_util.tree_leaves(run_i), strict=True):
            np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
        s_log = read_metrics(tmp_path / f"single{i}" / "metrics.jsonl")
        w_log = read_metrics(dirs[i] / "metrics.jsonl")
        assert [r["step"] for r in s_log] == [r["step"] for r in w_log]
        np.testing.assert_allclose([r["loss"] for r in s_log], [r["loss"] for r in w_log],
                                   rtol=1e-4)
        assert w_log[0]["lr"] == pytest.approx(s_log[0]["lr"], rel=1e-6)
    # the two runs really differ (different lr): a sweep is not one run copied.
    a, b = (jax.tree_util.tree_map(lambda x, i=i: x[i], swept.params) for i in range(2))
    assert not np.allclose(a["w"], b["w"])
    assert dataclasses.replace(cfgs[1].train, lr=0.1) == cfgs[0].train
