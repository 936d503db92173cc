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


# ---------------------------------------------------------------------------- the cpu models

CPU_MODELS = ("cpu-residual", "cpu-blackbox")


def _card(name):
    import json

    return json.loads((api.SHIPPED_DIR / name / "card.json").read_text())


def test_the_cpu_models_are_shipped_with_their_cards():
    assert set(CPU_MODELS) <= set(cj.shipped_models())
    for name in CPU_MODELS:
        d = api.SHIPPED_DIR / name
        assert sum(f.stat().st_size for f in d.iterdir()) <= 10 * 2**20
        card = _card(name)
        for field in ("command", "commit", "seeds", "wall_s", "held_out", "check"):
            assert card[field], (name, field)
        assert card["kind"] == name.split("-")[1]
        assert (d / "README.md").read_text().startswith(f"# {name}")


@pytest.mark.parametrize("name", CPU_MODELS)
def test_a_shipped_model_reproduces_its_cards_check(name):
    """The card's numbers were computed by experiments/ship_model.py on the machine that
    trained the model; here the same evaluation runs on this one. Both are float32 programs
    (simulation, rendering, the model), so another CPU's rounding may move them a little:
    1% covers that and is orders of magnitude below what another model's parameters or a
    broken pipeline change."""
    from contactjax.eval.card import card_check
    from contactjax.eval.runs import load_run

    card = _card(name)
    got = card_check(load_run(api.run_directory(name), name))
    for when in ("t0", "last"):
        for metric, want in card["check"][when].items():
            assert got[when][metric] == pytest.approx(want, rel=1e-2), (when, metric)
