"""experiments/control_sweep.py's settings: variants parsed into the PlannerConfig and CostConfig
fields they name, over the defaults and not over the learned-model defaults (so that a sweep's
rows keep their meaning), and its argument errors. (The episodes are closed_loop's, tested in
tests/control.)"""

import importlib.util
import sys
from pathlib import Path

import pytest

from contactjax.config import CostConfig, PlannerConfig, TaskConfig

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("control_sweep",
                                                  ROOT / "experiments/control_sweep.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["control_sweep"] = mod
    spec.loader.exec_module(mod)
    return mod


sweep = _load()


def test_variants_name_planner_and_cost_fields():
    v = sweep.parse_variants("base:; a:horizon=4,w_m=0.05 ;b:ode=model,init_std=1.0")
    assert v == [("base", {}), ("a", {"horizon": 4, "w_m": 0.05}),
                 ("b", {"ode": "model", "init_std": 1.0})]
    assert all(name for name, _ in sweep.parse_variants(sweep.VARIANTS))


def test_a_variant_is_over_the_defaults_not_the_learned_model_defaults():
    task = TaskConfig(name="push")
    ctrl = sweep.controller(task, {**sweep.parse_fields(sweep.BASE), "w_m": 0.05})
    assert ctrl.kind == "latent"
    assert ctrl.planner == PlannerConfig(ode="rk4", samples=128, elites=16, iterations=4)
    assert ctrl.cost == CostConfig(w_m=0.05)
    reach = sweep.controller(TaskConfig(name="reach"), {})
    assert reach.cost == CostConfig(w_m=1.0, w_e=0.0)


@pytest.mark.parametrize("text, match", [
    ("nope=1", "expected FIELD=VALUE with a PlannerConfig or CostConfig field, got 'nope'"),
    ("horizon", "got 'horizon'"),
])
def test_bad_fields_name_the_item(text, match):
    with pytest.raises(ValueError, match=match):
        sweep.parse_fields(text)
