"""A quick-sized dataset of a T, from the command line: `generate --preset quick --set ...`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from contactjax import cli
from contactjax.config import Config, from_dict, preset, with_overrides
from contactjax.data import shards
from contactjax.sim.scene import build_scene

T_SET = ["--set", "sim.objects.0.kind=compound", "--set", "sim.objects.0.shape=T"]


@pytest.fixture(scope="module")
def t_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("t_data")
    argv = ["generate", "--preset", "quick", *T_SET, "--n-traj", "16", "--out", str(out),
            "--no-progress"]
    assert cli.main(argv) == 0
    # the manifest's config reads back (JSON) as the command line's
    cfg = from_dict(Config, json.loads((out / "manifest.json").read_text())["config"])
    want = with_overrides(preset("quick"), ["sim.objects.0.kind=compound",
                                            "sim.objects.0.shape=T"])
    assert cfg.sim == want.sim and cfg.data.n_traj == 16
    return out, cfg


def test_quick_t_dataset_generates(t_dataset, capsys):
    out, cfg = t_dataset
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"]
    assert manifest["config"]["sim"]["objects"][0]["shape"] == "T"
    rec = shards.open_dataset(out, cfg).read(0)
    n, t = 16, cfg.data.n_frames
    assert rec["rgb"].shape == (n, t, 32, 32, 3)
    # the T is one object: its qpos is one free joint, its mask the pixels of both parts
    scene = build_scene(cfg.sim)
    assert scene.object_kinds == ("compound",) and len(scene.object_compound[0].geoms) == 2
    visible = float(rec["visible"].mean())
    contact = float(rec["contact_true"].mean())
    print(f"\nT quick dataset: object visible in {visible:.3f} of frames, finger-object contact "
          f"in {contact:.3f}, F/T label agreement "
          f"{float((rec['contact'] == rec['contact_true']).mean()):.3f}; flagged "
          f"{int((rec['status'] != 0).sum())} of {n}")
    assert visible > 0.9 and 0.1 < contact < 0.9
    assert np.all(rec["flow_e"][rec["mask_e"] == 0] == 0)
    assert np.abs(rec["flow_e"]).max() > 0.1


def test_generate_rejects_a_bad_shape(tmp_path, capsys):
    argv = ["generate", "--preset", "quick", "--set", "sim.objects.0.kind=compound",
            "--set", "sim.objects.0.shape=Z", "--out", str(tmp_path)]
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("contactjax: error: --set:") and "shape='Z'" in err
    assert "\n" not in err.strip()


def test_identity_written_before_the_shape_fields_still_matches(tmp_path):
    """A manifest whose objects predate `shape`, `parts` and `decomposition` describes the same
    single-geom objects: it matches today's config, and not a T's."""
    cfg = preset("quick")
    old = shards.dataset_identity(cfg)
    for obj in old["sim"]["objects"]:
        for k in ("shape", "parts", "decomposition"):
            del obj[k]
    manifest = {"format": shards.FORMAT, "format_version": shards.FORMAT_VERSION,
                "identity": old}
    shards.check_identity(manifest, cfg, tmp_path)
    t_cfg = with_overrides(cfg, ["sim.objects.0.kind=compound", "sim.objects.0.shape=T"])
    with pytest.raises(shards.ManifestMismatchError, match="sim.objects"):
        shards.check_identity(manifest, t_cfg, tmp_path)
    broken = {**manifest, "identity": {**old, "sim": {"objects": "nonsense"}}}
    with pytest.raises(shards.ManifestMismatchError, match=r"differences.*sim\."):
        shards.check_identity(broken, cfg, tmp_path)


def test_the_shards_ft_readings_give_the_contact_label_without_the_simulator(t_dataset):
    # issue 32: simulated shards carry the F/T sensor, so a dataset can become a recording
    # without simulating again; the label made from the stored readings and joints alone
    # (perception/contact.py) must match the simulator's geometric contact
    import jax

    from contactjax.perception.contact import contact_from_ft, free_acceleration
    from contactjax.perception.manipulator import forward_kinematics, joint_addresses, make_rig
    from contactjax.render.labels import make_render_scene

    out, cfg = t_dataset
    rec = shards.open_dataset(out, cfg).read(0)
    ok = rec["status"] == 0
    scene = build_scene(cfg.sim)
    rig = make_rig(scene, make_render_scene(scene.model, scene.geoms, scene.camera_name,
                                            cfg.render))
    adr, dof = joint_addresses(scene)
    q, v, u = rec["qpos"][ok][..., adr], rec["qvel"][ok][..., dof], rec["ctrl"][ok]
    def frame(q, v, u):
        return free_acceleration(rig, q, v, u), forward_kinematics(rig, q, v).site_xmat

    acc, site_xmat = jax.jit(jax.vmap(jax.vmap(frame)))(q, v, u)
    assert rec["ft"].shape == (16, cfg.data.n_frames, 6)
    c = np.asarray(contact_from_ft(rec["ft"][ok][..., :3], site_xmat, acc,
                                   float(scene.model.body_mass[scene.finger_body]),
                                   cfg.sim.contact_threshold))
    truth = rec["contact_true"][ok].astype(bool)
    assert 0.1 < truth.mean() < 0.9 and np.mean(c == truth) >= 0.95, np.mean(c == truth)
