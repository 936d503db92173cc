"""Config overrides by dotted path."""

import pytest

from contactjax.config import Config, preset, with_overrides


def test_overrides_set_nested_fields_with_typed_values():
    base = preset("quick")
    cfg = with_overrides(base, ["model.rollout_target=stop", "train.loss_weights.contact=5",
                                "model.enc_channels=[8,16]", "train.lr=3e-4"])
    assert cfg.model.rollout_target == "stop"
    assert cfg.train.loss_weights.contact == 5.0 and isinstance(cfg.train.loss_weights.contact,
                                                                 float)
    assert cfg.model.enc_channels == (8, 16)
    assert cfg.train.lr == 3e-4
    # everything not named is unchanged
    assert cfg.data == base.data and cfg.train.loss_weights.mask_m == base.train.loss_weights.mask_m
    assert with_overrides(base, []) == base
    obj = with_overrides(base, ["sim.objects.0.mass_range=[0.2,0.4]"]).sim.objects[0]
    assert obj.mass_range == (0.2, 0.4) and obj.kind == base.sim.objects[0].kind


@pytest.mark.parametrize("item, match", [
    ("model.rollout_target", "PATH=VALUE"),
    ("model.nope=1", "model has no field 'nope'"),
    ("nope.x=1", "Config has no field 'nope'"),
    ("model.latent_dim.x=1", "no field 'x'"),
    ("model.rollout_target=sideways", "rollout_target"),
    ("sim.objects.7.mass_range=[0.1,0.2]", "no field '7'"),
])
def test_overrides_reject_bad_paths_and_values(item, match):
    with pytest.raises(ValueError, match=match):
        with_overrides(preset("quick"), [item])


def test_old_config_files_with_removed_fields_load_only_with_the_value_that_means_now():
    import json

    data = json.loads(Config().to_json())
    data["model"]["hard_gate"] = False  # written before the field was removed
    assert Config.from_json(json.dumps(data)) == Config()
    data["model"]["hard_gate"] = True
    with pytest.raises(ValueError, match="ModelConfig.hard_gate=True is no longer a field"):
        Config.from_json(json.dumps(data))


def test_resolve_names_the_option_it_rejects(tmp_path):
    from contactjax.config import resolve

    assert resolve("paper") == preset("paper")
    with pytest.raises(ValueError, match="--preset: preset='huge' is unknown"):
        resolve("huge")
    with pytest.raises(ValueError, match="--config: no such file"):
        resolve("quick", tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="--config"):
        resolve("quick", bad)
    assert resolve("quick", overrides=["data.K=4"]).data.K == 4
    with pytest.raises(ValueError, match="--set: "):
        resolve("quick", overrides=["data.K=two"])


def test_ode_stepping_fields_and_their_checks():
    cfg = with_overrides(preset("quick"), ["ode.stepping=fixed", "ode.steps_per_interval=2"])
    assert (cfg.ode.stepping, cfg.ode.steps_per_interval, cfg.ode.fixed_fallback) == (
        "fixed", 2, True)
    assert preset("paper").ode.stepping == "adaptive"  # the default is unchanged
    for items, match in ((["ode.stepping=sometimes"], "stepping"),
                         (["ode.steps_per_interval=0"], "steps_per_interval"),
                         (["ode.fixed_fallback=1"], "fixed_fallback"),
                         (["ode.stepping=fixed", "ode.method=rk4"], "rk4 always steps fixed"),
                         (["ode.stepping=fixed", "ode.adjoint=backsolve"],
                          "'checkpoint' or 'direct' with stepping='fixed'")):
        with pytest.raises(ValueError, match=match):
            with_overrides(preset("quick"), items)


# ---------------------------------------------------------------------------- object shapes


def _t():
    from contactjax.config import ObjectConfig

    return ObjectConfig(kind="compound", shape="T")


def test_compound_objects_round_trip_and_hash():
    from contactjax.config import (
        SHAPES,
        Config,
        DecompositionConfig,
        ObjectConfig,
        PartConfig,
        SimConfig,
    )

    parts = (PartConfig("box", (1, 0.5, 0.25), pos=(0, 1, 0)),
             PartConfig("capsule", (0.2, 0.5), quat=(0.7, 0.7, 0, 0)),
             PartConfig("sphere", (0.3,), pos=(-1, 0, 0.1)))
    custom = ObjectConfig(kind="compound", parts=parts, size_range=(0.02, 0.03))
    mesh = ObjectConfig(kind="mesh", mesh_file="mug.stl", size_range=(0.05, 0.05),
                        decomposition=DecompositionConfig(method="hull", max_parts=4))
    cfg = preset("quick").replace(sim=SimConfig(objects=(_t(), custom, mesh)))
    back = Config.from_json(cfg.to_json())
    assert back == cfg and hash(back) == hash(cfg)
    assert back.sim.objects[1].parts[1].quat == (0.7, 0.7, 0.0, 0.0)
    assert _t().layout == SHAPES["T"] and custom.layout == parts and mesh.layout == ()
    # --set reaches every new field, parts as JSON objects
    over = with_overrides(preset("quick"), [
        "sim.objects.0.kind=compound", "sim.objects.0.shape=L",
        "sim.objects.0.size_range=[0.04,0.04]"])
    assert over.sim.objects[0].layout == SHAPES["L"]
    over = with_overrides(preset("quick"), [
        "sim.objects.0.kind=compound",
        'sim.objects.0.parts=[{"kind": "box", "size": [1, 1, 1]}, '
        '{"kind": "sphere", "size": [0.5], "pos": [1, 0, 0]}]'])
    assert over.sim.objects[0].parts[1] == PartConfig("sphere", (0.5,), pos=(1.0, 0.0, 0.0))
    over = with_overrides(preset("quick"), ["sim.objects.0.decomposition.max_parts=3"])
    assert over.sim.objects[0].decomposition.max_parts == 3


@pytest.mark.parametrize("make, match", [
    (lambda C: C.PartConfig("cylinder", (1, 1)), "MJX cannot collide a cylinder"),
    (lambda C: C.PartConfig("cone", (1,)), "kind='cone'"),
    (lambda C: C.PartConfig("box", (1, 1)), r"size=\(1, 1\).*3 numbers"),
    (lambda C: C.PartConfig("sphere", (0.0,)), "size"),
    (lambda C: C.PartConfig("sphere", (1,), quat=(0, 0, 0, 0)), "non-zero quaternion"),
    (lambda C: C.PartConfig("sphere", (1,), pos=(0, 0)), "pos"),
    (lambda C: C.PartConfig("mesh"), "mesh_file"),
    (lambda C: C.PartConfig("box", (1, 1, 1), mesh_file="x.stl"), "mesh_file"),
    (lambda C: C.ObjectConfig(kind="compound"), "exactly one of shape"),
    (lambda C: C.ObjectConfig(kind="compound", shape="T",
                              parts=(C.PartConfig("sphere", (1,)),)), "exactly one of shape"),
    (lambda C: C.ObjectConfig(kind="compound", shape="Z"), "shape='Z'"),
    (lambda C: C.ObjectConfig(shape="T"), "unset unless kind='compound'"),
    (lambda C: C.ObjectConfig(parts=(C.PartConfig("sphere", (1,)),)),
     "unset unless kind='compound'"),
    (lambda C: C.ObjectConfig(kind="compound", parts=({"kind": "box"},)), "tuple of PartConfig"),
    (lambda C: C.ObjectConfig(kind="compound", parts=(C.PartConfig("sphere", (1,)),) * 17),
     "at most 16 parts"),
    (lambda C: C.ObjectConfig(kind="compound", parts=(C.PartConfig("mesh", mesh_file="a.stl"),),
                              size_range=(0.03, 0.05)), "low == high for a compound with mesh"),
    (lambda C: C.ObjectConfig(decomposition="coacd"), "a DecompositionConfig"),
    (lambda C: C.DecompositionConfig(method="vhacd"), "method"),
    (lambda C: C.DecompositionConfig(max_parts=0), "max_parts"),
    (lambda C: C.DecompositionConfig(max_parts=17), "max_parts"),
    (lambda C: C.DecompositionConfig(threshold=0.0), "threshold"),
    (lambda C: C.DecompositionConfig(max_part_vertices=3), "max_part_vertices"),
    (lambda C: C.DecompositionConfig(preprocess="maybe"), "preprocess"),
    (lambda C: C.DecompositionConfig(seed=-1), "seed"),
])
def test_shape_configs_reject_bad_values(make, match):
    import contactjax.config as C

    with pytest.raises(ValueError, match=match):
        make(C)
