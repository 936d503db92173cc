"""Loading a model by its shipped name, and experiments/ship_model.py, on a tiny model."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import contactjax as cj
from contactjax.model import api

ROOT = Path(__file__).resolve().parents[1]


def _ship_module():
    spec = importlib.util.spec_from_file_location("ship_model", ROOT / "experiments/ship_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ship = _ship_module().ship


@pytest.fixture
def tiny_run(tmp_path):
    config = cj.preset("quick")
    model = cj.init_model(jax.random.PRNGKey(3), config)
    cj.save(model, tmp_path / "run", config)
    return tmp_path / "run", model


def test_a_shipped_name_loads_the_model_written_there(tiny_run, tmp_path, monkeypatch):
    run, model = tiny_run
    root = tmp_path / "shipped"
    out = ship(run, "tiny", which="latest", root=root)
    assert sorted(f.name for f in out.iterdir()) == [api.CHECKPOINT_FILE, api.CONFIG_FILE]
    monkeypatch.setattr(api, "SHIPPED_DIR", root)
    assert cj.shipped_models() == ("tiny",)
    got = cj.load("tiny")
    assert got.spec == model.spec
    jax.tree.map(np.testing.assert_array_equal, got.params, model.params)


def test_an_unknown_name_lists_the_shipped_models(tmp_path, monkeypatch):
    monkeypatch.setattr(api, "SHIPPED_DIR", tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="neither a run directory nor a shipped model "
                                                r"\(shipped: none in this install\)"):
        cj.load("paper-residual")


def test_ship_model_refuses_a_path_as_name_and_a_size_over_the_limit(tiny_run, tmp_path):
    run, _ = tiny_run
    script = [sys.executable, str(ROOT / "experiments" / "ship_model.py"), str(run)]
    bad = subprocess.run(script + ["../x", "--checkpoint", "latest"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "bare directory name" in bad.stderr
    with pytest.raises(ValueError, match="exceeds --max-mb"):
        ship(run, "big", which="latest", max_mb=1e-6, root=tmp_path / "s")
