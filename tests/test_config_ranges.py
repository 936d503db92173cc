"""Every config field's declared range is enforced: a value just outside it (and a value of the
wrong type) raises the one ValueError that names the class, the field, the value and what
would be valid; and every field either declares its valid values or is in UNDECLARED."""

from __future__ import annotations

import dataclasses
import math

import pytest

import contactjax.config as C
from contactjax.config._fields import Check

# Config classes and the valid instance each probe starts from.
BASES = {
    "PartConfig": lambda: C.PartConfig("box", (1.0, 1.0, 1.0)),
    **{name: getattr(C, name) for name in (
        "DecompositionConfig", "ObjectConfig", "CameraConfig", "ControlConfig", "SimConfig",
        "RenderConfig", "DataConfig", "ODEConfig", "ModelConfig", "LossWeights", "StagedConfig",
        "TrainConfig", "OODConfig", "EvalConfig", "TaskConfig", "CostConfig", "PlannerConfig",
        "DepthNoiseConfig", "PerceptionConfig", "Config")},
}
# Fields whose valid values no single declaration states: checked by explicit code in their
# class (tests/test_config.py and the stages' tests check those messages), or free.
UNDECLARED = {
    "PartConfig": {"mesh_file"},  # required exactly when kind="mesh"
    "ObjectConfig": {"mesh_file", "parts"},  # the mesh / compound rules
    "SimConfig": {"objects", "camera", "control"},  # 1 to 4 ObjectConfig; nested configs
    "RenderConfig": {"channels"},  # distinct names from CHANNELS
    "TrainConfig": {"loss_weights"},
    "EvalConfig": {"baselines"},  # distinct names from BASELINE_KINDS
    "Config": {"sim", "render", "data", "ode", "model", "train"},
}


def _outside(lo: float, hi: float, lo_open: bool, hi_open: bool) -> list[float]:
    """The numbers just outside [lo, hi] (the bound itself on an open side)."""
    out = []
    if math.isfinite(lo):
        out.append(lo if lo_open else lo - max(abs(lo), 1.0) * 1e-9)
    if math.isfinite(hi):
        out.append(hi if hi_open else hi + max(abs(hi), 1.0) * 1e-9)
    return out


def bad_values(check: Check, value, base) -> list:
    """Values of one field that its Check must refuse, given the field's valid `value`."""
    lo, hi = check.bounds(base)
    if check.kind == "real":
        bad = [*_outside(lo, hi, check.lo_open, check.hi_open), math.nan, math.inf, "1", True]
        if isinstance(value, tuple):
            return [(b, *value[1:]) for b in bad] if value else []
        return bad
    if check.kind == "int":
        return [v for v in (lo - 1, hi + 1) if math.isfinite(v)] + [1.5, True, "1"]
    if check.kind == "choice":
        return ["__bad__", 1] + ([] if check.optional else [None])
    if check.kind == "flag":
        return [1, 0, "true", None]
    if check.kind == "pair":
        lo_v, hi_v = value
        bad = [(b, hi_v) for b in _outside(lo, -math.inf, check.lo_open, False)]
        bad += [(lo_v, b) for b in _outside(math.inf, hi, False, check.hi_open)]
        bad += [(lo_v,), [lo_v, hi_v], (math.nan, hi_v), 1.0]
        return bad + ([(hi_v, lo_v)] if lo_v < hi_v else [])
    if check.kind == "vector":
        bad = [value[:-1], (*value, 0.0), list(value), (math.nan, *value[1:])]
        return bad + [(b, *value[1:]) for b in _outside(lo, hi, False, False)]
    if check.kind == "instance":
        return ["x", 1] + ([] if check.optional else [None])
    if check.kind == "sizes":
        return [(), (0,), (16, -1), (1.5,), list(value)]
    raise AssertionError(check.kind)


def probes() -> list[tuple[str, str, object]]:
    """(class, field, bad value) for every declared field of every config class."""
    out = []
    for cls_name, make in BASES.items():
        base = make()
        for f in dataclasses.fields(base):
            check = f.metadata.get("check")
            if check is not None:
                out += [(cls_name, f.name, v) for v in bad_values(check, getattr(base, f.name),
                                                                  base)]
    return out


def test_every_config_class_is_probed():
    classes = {n for n in dir(C) if isinstance(getattr(C, n), type)
               and dataclasses.is_dataclass(getattr(C, n))}
    assert classes == set(BASES)


@pytest.mark.parametrize("cls_name", sorted(BASES))
def test_every_field_declares_its_values_or_is_listed(cls_name):
    fields = dataclasses.fields(BASES[cls_name]())
    declared = {f.name for f in fields if "check" in f.metadata}
    assert declared | UNDECLARED.get(cls_name, set()) == {f.name for f in fields}
    assert not declared & UNDECLARED.get(cls_name, set())


@pytest.mark.parametrize("cls_name, name, value", probes(), ids=repr)
def test_a_value_outside_the_declared_range_is_refused(cls_name, name, value):
    base = BASES[cls_name]()
    with pytest.raises(ValueError) as e:
        dataclasses.replace(base, **{name: value})
    assert str(e.value).startswith(f"{cls_name}.{name}={value!r} is invalid; expected ")


def test_the_probes_cover_both_sides_and_the_dynamic_bounds():
    found = {(c, n, v if isinstance(v, str | int | float) else None) for c, n, v in probes()}
    assert ("RenderConfig", "zfar", 0.01) in found  # zfar > znear
    assert ("PlannerConfig", "execute", 9) in found  # execute <= horizon
    assert ("TrainConfig", "steps", 0) in found  # >= 1 unless staged
    assert ("PlannerConfig", "momentum", 1.0) in found  # [0, 1)
    assert ("ModelConfig", "keypoint_downsample", 257) in found
    staged = dataclasses.replace(C.TrainConfig(), schedule="staged", steps=0)
    assert staged.steps == 0


def test_a_bound_given_by_another_field_follows_it():
    with pytest.raises(ValueError, match=r"PlannerConfig.elites=5 is invalid; expected a value "
                                         r"in \[1, 4\]"):
        C.PlannerConfig(samples=4, elites=5)
    assert C.PlannerConfig(samples=4, elites=4).elites == 4
    with pytest.raises(ValueError, match=r"ModelConfig.keypoint_downsample=4 .* \[0, 3\]"):
        C.ModelConfig(encoder="keypoints", keypoint_downsample=4)


def test_a_choice_without_options_takes_the_fields_literal():
    with pytest.raises(ValueError, match=r"ODEConfig.method='euler' is invalid; expected one "
                                         r"of \['bosh3', 'dopri5', 'rk4'\]"):
        C.ODEConfig(method="euler")
