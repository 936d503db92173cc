"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=4: trains the same problems on a
1-device mesh and on 4-device meshes and prints the largest parameter differences as JSON."""

import json
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from _train_helpers import config, fit_task, make_data, make_task  # noqa: E402

from contactjax import parallel  # noqa: E402


def train(configs, mesh, tmp, sweep_vmap=None):
    task = make_task()
    data = make_data(jax.random.PRNGKey(0))
    dirs = [Path(tmp) / f"r{i}" for i in range(len(configs))]
    state, res = fit_task(task, configs, dirs, data=data, sweep=len(configs) > 1,
                            progress=False, mesh=mesh, sweep_vmap=sweep_vmap)
    assert all(r.status == "finished" for r in res), res
    return jax.tree_util.tree_map(np.asarray, jax.device_get(state.params)), state


def maxdiff(a, b):
    return max(float(np.max(np.abs(x - y))) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


def main():
    devs = jax.devices()
    assert len(devs) == 4, devs
    out = {}
    cfg = [config(steps=20, steps_per_call=5)]
    with tempfile.TemporaryDirectory() as tmp:
        one, _ = train(cfg, parallel.make_mesh(1, devs[:1]), tmp + "/a")
        four, st = train(cfg, parallel.make_mesh(1, devs), tmp + "/b")
        out["data4_vs_1"] = maxdiff(one, four)
        out["data4_scale"] = max(float(np.max(np.abs(x))) for x in jax.tree_util.tree_leaves(one))
        out["data4_param_sharding"] = list(st.params["w"].sharding.spec)
        sweep = [config(steps=20, steps_per_call=5, lr=lr) for lr in (0.1, 0.03)]
        s1, _ = train(sweep, parallel.make_mesh(2, devs[:1]), tmp + "/c")
        s4, st = train(sweep, parallel.make_mesh(2, devs), tmp + "/d")
        out["sweep_run2_data2_vs_1"] = maxdiff(s1, s4)
        out["sweep_mesh"] = dict(parallel.make_mesh(2, devs).shape)
        out["sweep_param_sharding"] = list(st.params["w"].sharding.spec)
        # 3 runs looped one after another, each data-parallel over a 1 x 4 mesh, vs vmapped
        # on one device
        sweep3 = [config(steps=20, steps_per_call=5, lr=lr) for lr in (0.1, 0.03, 0.05)]
        v1, _ = train(sweep3, parallel.make_mesh(3, devs[:1]), tmp + "/e", sweep_vmap=True)
        l4, _ = train(sweep3, parallel.make_mesh(1, devs), tmp + "/f", sweep_vmap=False)
        out["loop_runs3_data4_vs_vmap_1"] = maxdiff(v1, l4)
        out["lr_runs_differ"] = maxdiff(jax.tree_util.tree_map(lambda x: x[0], s1),
                                        jax.tree_util.tree_map(lambda x: x[1], s1))
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main()
