"""Data-parallel training and sweeps on a device mesh: same numbers as one device.

The 4-device runs happen in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4
(the flag must be set before JAX starts), on the engine's small regression problem.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from contactjax import parallel

CHILD = Path(__file__).with_name("_multidevice_child.py")


@pytest.fixture(scope="module")
def multidevice():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(CHILD)], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line.removeprefix("RESULT "))


def test_data_parallel_equals_one_device(multidevice):
    # Same parameters up to floating-point reordering of the gradient all-reduce.
    assert multidevice["data4_vs_1"] <= 1e-5 * max(1.0, multidevice["data4_scale"])
    assert multidevice["data4_param_sharding"] == []  # replicated


def test_sweep_over_run_and_data_axes_equals_one_device(multidevice):
    assert multidevice["sweep_mesh"] == {"run": 2, "data": 2}
    assert multidevice["sweep_param_sharding"] == ["run"]  # runs split over devices
    assert multidevice["sweep_run2_data2_vs_1"] <= 1e-5
    assert multidevice["lr_runs_differ"] > 1e-3  # the two runs really are different runs


def test_looped_data_parallel_sweep_equals_a_vmapped_one(multidevice):
    assert multidevice["loop_runs3_data4_vs_vmap_1"] <= 1e-5


def test_mesh_shapes_and_errors():
    mesh = parallel.make_mesh(3)
    assert mesh.axis_names == (parallel.RUN, parallel.DATA)
    assert mesh.devices.size == jax.device_count()
    with pytest.raises(ValueError, match="n_runs=0 is invalid"):
        parallel.make_mesh(0)
    with pytest.raises(ValueError, match="at least one device"):
        parallel.make_mesh(1, [])
    four = parallel.make_mesh(2, [jax.devices()[0]] * 4)
    assert dict(four.shape) == {"run": 2, "data": 2}
    with pytest.raises(ValueError, match="batch_size=3 is invalid for 2 data-parallel devices"):
        parallel.check_batch(four, 3)


def test_looping_runs_spread_over_device_groups_is_refused(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    from _train_helpers import config, fit_task, make_data, make_task

    four = parallel.make_mesh(2, [jax.devices()[0]] * 4)  # run axis 2
    cfgs = [config(steps=2, steps_per_call=1, lr=lr) for lr in (0.1, 0.2)]
    with pytest.raises(ValueError, match="sweep_vmap=False: the mesh spreads the runs over 2"):
        fit_task(make_task(), cfgs, [tmp_path / "a", tmp_path / "b"],
                 data=make_data(jax.random.PRNGKey(0)), sweep=True, progress=False,
                 mesh=four, sweep_vmap=False)


def test_initialize_is_a_no_op_for_one_process_and_checks_its_arguments(monkeypatch):
    for v in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(v, raising=False)
    assert parallel.initialize() is False
    assert parallel.initialize("localhost:1234", 1, 0) is False
    with pytest.raises(ValueError, match="give all three"):
        parallel.initialize("localhost:1234", None, None)
    with pytest.raises(ValueError, match="process_id=2 is invalid"):
        parallel.initialize("localhost:1234", 2, 2)
    with pytest.raises(ValueError, match="num_processes=0 is invalid"):
        parallel.initialize("localhost:1234", 0, 0)
    assert parallel.is_primary()
    k = jax.random.PRNGKey(0)
    assert (parallel.process_key(k) == jax.random.fold_in(k, 0)).all()
