"""The recording format, `contactjax label` (recordings and simulated datasets), resume, and
one-line errors naming the bad file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from contactjax.cli import main
from contactjax.config import Config, DepthNoiseConfig, PerceptionConfig
from contactjax.data import generate_dataset
from contactjax.data.shards import (
    CONTACT_UNKNOWN,
    TRUTH_ABSENT,
    TRUTH_SIMULATOR,
    DiskDataset,
    ManifestMismatchError,
    contact_agreement,
    load_manifest,
)
from contactjax.perception.pointcloud import render_prescan_depth
from contactjax.perception.recording import (
    RecordingError,
    dataset_to_recording,
    open_recording,
    write_recording,
)
from contactjax.perception.relabel import label_recording, relabel_dataset
from tests.perception.conftest import DT


def _episode(made, reverse=False):
    sl = slice(None, None, -1) if reverse else slice(None)
    fr = made.frames
    return {"rgb": np.asarray(fr.rgb)[sl], "depth": np.asarray(fr.depth_m)[sl],
            "joints": made.joints[sl], "ctrl": np.zeros((len(made.joints), 5), np.float32),
            "ft": np.concatenate([made.force, np.zeros_like(made.force)], -1)[sl]}


@pytest.fixture(scope="module")
def recording(made, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "rec"
    prescan = np.asarray(render_prescan_depth(made.rscene, made.scene.model))[None]
    return write_recording(path, made.rscene.camera, DT,
                           [_episode(made), _episode(made, reverse=True)], prescan)


@pytest.fixture(scope="module")
def labelled(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "ds"
    assert main(["label", str(recording), "--out", str(out), "--no-progress"]) == 0
    return out


def test_label_writes_shards_that_train_reads(made, recording, labelled):
    config = Config.load(labelled / "config.json")
    assert config.render.width == 64 and config.data.n_traj == 1 and config.data.eval_traj == 1
    train = DiskDataset(labelled, config, "train")
    rec = train.read(0)
    truth = np.asarray(made.frames.mask_e)
    mine = rec["mask_e"][0].astype(bool)
    assert (mine & truth).sum() / (mine | truth).sum() > 0.97
    np.testing.assert_array_equal(rec["rgb"][0], np.asarray(made.frames.rgb))
    assert np.isnan(rec["xpos"]).all()  # the object's pose is unknown on real data
    np.testing.assert_allclose(rec["qpos"][0][:, list(made.scene.pusher_qpos_adr)],
                               made.joints[:, :4], rtol=1e-6)
    b = next(train.batches(seed=0, epochs=1))
    assert b.frames.shape == (1, config.data.K + config.data.H, 64, 64, 4)
    assert np.isfinite(b.flow_e).all() and b.mask_e.sum() > 0
    m = load_manifest(labelled)
    assert m["complete"] and m["labels"]["kind"] == "recording"
    assert DiskDataset(labelled, config, "eval").read(0)["mask_e"].any()


def test_label_resumes_and_refuses_other_settings(recording, labelled, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in labelled.glob("*.npz")}
    assert main(["label", str(recording), "--out", str(labelled), "--no-progress"]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in labelled.glob("*.npz")}
    assert before == after  # complete shards are kept, not rewritten
    (labelled / "eval_00000.npz").write_bytes(b"truncated")
    assert main(["label", str(recording), "--out", str(labelled), "--no-progress"]) == 0
    assert DiskDataset(labelled, Config.load(labelled / "config.json"), "eval").read(0)
    capsys.readouterr()
    assert main(["label", str(recording), "--out", str(labelled), "--perception",
                 "icp_method=point_to_point", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactjax label: error:") and "other settings" in err
    assert "\n" not in err


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage, match", [
    (lambda r: (r / "recording.json").unlink(), r"recording.json: missing"),
    (lambda r: (r / "recording.json").write_text("{"), r"recording.json: not valid JSON"),
    (lambda r: (r / "ep000" / "depth.npy").unlink(), r"ep000/depth.npy: missing"),
    (lambda r: np.save(r / "ep000" / "joints.npy", np.zeros((5, 4))),
     r"ep000/joints.npy: expected shape \[\?, 5\], got \[5, 4\]"),
    (lambda r: np.save(r / "ep000" / "ft.npy", np.full((5, 6), np.nan)),
     r"ep000/ft.npy: has non-finite values"),
    (lambda r: np.save(r / "prescan" / "depth.npy", np.zeros((1, 8, 8))),
     r"prescan/depth.npy: expected shape \[\?, 64, 64\]"),
    (lambda r: (r / "recording.json").write_text(json.dumps(
        {**json.loads((r / "recording.json").read_text()), "camera": {
            k: v for k, v in json.loads((r / "recording.json").read_text())["camera"].items()
            if k != "fx"}})),
     r"recording.json: 'camera' misses the field 'fx'$"),
    (lambda r: np.save(r / "ep000" / "rgb.npy", np.load(r / "ep000" / "rgb.npy")[:4]),
     r"ep000/rgb.npy: 4 frames, but .*ep000/depth.npy has 5"),
    (lambda r: np.save(r / "ep001" / "ft.npy", np.zeros((6, 6))),
     r"ep001/ft.npy: 6 frames, but .*ep001/depth.npy has 5"),
])
def test_bad_recordings_give_one_line_errors_naming_the_file(recording, tmp_path, damage, match,
                                                             capsys):
    rec = _copy(recording, tmp_path / "bad")
    damage(rec)
    with pytest.raises(RecordingError, match=match):
        r = open_recording(rec)
        r.prescan_depths()
        r.frames_per_episode()
    assert main(["label", str(rec), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactjax label: error:") and "\n" not in err
    assert "joints.npy" not in err or "joints.npy" in match  # the file at fault, no other
    # the whole recording is checked before anything is written (issue 32: config.json and a
    # partial manifest were left in --out)
    assert not (tmp_path / "out").exists()


def test_label_arguments_errors(recording, tmp_path, capsys):
    assert main(["label", "--out", str(tmp_path / "o")]) == 2
    assert "either RECORDING or --from-dataset" in capsys.readouterr().err
    assert main(["label", str(recording), "--out", str(tmp_path / "o"), "--noise",
                 "kinect"]) == 2
    assert "--noise applies to --from-dataset only" in capsys.readouterr().err
    assert main(["label", str(recording), "--out", str(tmp_path / "o"), "--perception",
                 "nope=1"]) == 2
    assert "expected FIELD=VALUE with FIELD one of" in capsys.readouterr().err
    assert main(["label", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "no such recording directory" in capsys.readouterr().err
    with pytest.raises(ValueError, match="eval_episodes=5"):
        label_recording(recording, tmp_path / "o2", PerceptionConfig(), eval_episodes=5)


def _record(made):
    fr = made.frames
    t = len(made.joints)
    nb = made.scene.model.nbody
    one = lambda a: np.asarray(a)[None]  # noqa: E731
    return {"rgb": one(fr.rgb), "depth": one(fr.depth_m), "mask_m": one(fr.mask_m),
            "mask_e": one(fr.mask_e), "flow_m": one(fr.flow_m_px_per_s) * DT,
            "flow_e": one(fr.flow_e_px_per_s) * DT, "contact": np.zeros((1, t), bool),
            "contact_true": np.zeros((1, t), bool), "visible": np.ones((1, t), bool),
            "ft": np.concatenate([made.force, np.zeros_like(made.force)], -1)[None],
            "ctrl": np.zeros((1, t, 5)), "time": one(np.arange(t) * DT), "qpos": one(made.qpos),
            "qvel": one(made.qvel), "xpos": np.zeros((1, t, nb, 3)),
            "xquat": np.zeros((1, t, nb, 4)), "status": np.zeros(1, np.int32)}


def test_from_dataset_relabels_from_depth_and_keeps_the_identity(made, tmp_path, capsys):
    src = tmp_path / "sim"
    generate_dataset(made.config, src, progress=False, make_record=lambda k, c, n: _record(made))
    out = tmp_path / "relabelled"
    assert main(["label", "--from-dataset", str(src), "--out", str(out), "--no-progress"]) == 0
    ds = DiskDataset(out, made.config, "train")  # the source's config reads it unchanged
    rec, truth = ds.read(0), DiskDataset(src, made.config, "train").read(0)
    me, mt = rec["mask_e"].astype(bool), truth["mask_e"].astype(bool)
    assert (me & mt).sum() / (me | mt).sum() > 0.97
    assert not np.array_equal(rec["flow_e"], truth["flow_e"])  # recomputed, not copied
    np.testing.assert_array_equal(rec["rgb"], truth["rgb"])
    # the contact label is perceived from the F/T readings; the simulator's truth is kept
    # beside it, and agreement with it is reported since there is truth
    m = load_manifest(out)
    assert m["contact_truth"] == TRUTH_SIMULATOR
    np.testing.assert_array_equal(rec["contact_true"], truth["contact_true"])
    assert m["train_counts"]["contact_agreement"] == 1.0
    assert "contact label = geometric contact: 100.0% of frames" in capsys.readouterr().out
    # the analytic labels are not read: damaging them changes nothing
    src2 = tmp_path / "sim_damaged"

    def damaged(k, c, n):
        r = _record(made)
        return {**r, "mask_m": 0 * r["mask_m"], "mask_e": 0 * r["mask_e"],
                "flow_m": r["flow_m"] + 7.0, "flow_e": r["flow_e"] - 7.0}

    with pytest.warns(UserWarning, match="visible in only 0.0%"):  # its masks are empty
        generate_dataset(made.config, src2, progress=False, make_record=damaged)
    relabel_dataset(src2, tmp_path / "relabelled2", PerceptionConfig(), DepthNoiseConfig())
    rec2 = DiskDataset(tmp_path / "relabelled2", made.config, "train").read(0)
    for k in ("mask_m", "mask_e", "flow_m", "flow_e"):
        np.testing.assert_array_equal(rec2[k], rec[k])
    with pytest.raises(ValueError, match="must differ from the source"):
        relabel_dataset(src, src, PerceptionConfig(), DepthNoiseConfig())
    with pytest.raises(ManifestMismatchError, match="other settings"):
        relabel_dataset(src, out, PerceptionConfig(max_iters=3), DepthNoiseConfig())
    assert main(["label", "--from-dataset", str(tmp_path / "nothing"), "--out",
                 str(tmp_path / "x")]) == 2
    assert "no dataset manifest here" in capsys.readouterr().err


def test_another_recording_into_finished_labels_is_refused(recording, labelled, tmp_path,
                                                           capsys):
    # issue 32: labelling a different recording into a finished directory kept the old shards,
    # rewrote labels.source and reported success
    other = _copy(recording, tmp_path / "fixed")
    joints = np.load(other / "ep000" / "joints.npy")
    np.save(other / "ep000" / "joints.npy", joints + np.float32(0.002))  # a fixed episode
    before = {p.name: p.read_bytes() for p in labelled.glob("*.npz")}
    manifest = load_manifest(labelled)
    assert main(["label", str(other), "--out", str(labelled), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds the labels of another recording" in err and "\n" not in err
    assert {p.name: p.read_bytes() for p in labelled.glob("*.npz")} == before
    assert load_manifest(labelled) == manifest  # not even labels.source was rewritten
    # the same files elsewhere are the same recording: resumed, nothing redone
    moved = _copy(recording, tmp_path / "moved")
    assert main(["label", str(moved), "--out", str(labelled), "--no-progress"]) == 0
    assert {p.name: p.read_bytes() for p in labelled.glob("*.npz")} == before
    assert load_manifest(labelled)["labels"]["source_sha256"] == manifest["labels"][
        "source_sha256"]


def test_a_recordings_labels_carry_no_contact_truth(labelled, capsys):
    # issue 32: contact_true repeated the perceived label, so it agreed with itself
    m = load_manifest(labelled)
    assert m["contact_truth"] == TRUTH_ABSENT and m["labels"]["kind"] == "recording"
    assert m["train_counts"]["contact_agreement"] is None
    rec = DiskDataset(labelled, Config.load(labelled / "config.json"), "train").read(0)
    assert (rec["contact_true"] == CONTACT_UNKNOWN).all()
    assert set(np.unique(rec["contact"]).tolist()) <= {0, 1}
    assert contact_agreement(rec["contact"], rec["contact_true"]) is None
    assert rec["ft"].shape == (1, 5, 6)
    # the camera is in the manifest, in the recording's format
    assert m["camera"]["width"] == 64 and len(m["camera"]["rot"]) == 3


def test_a_simulated_dataset_round_trips_through_a_recording(made, tmp_path, capsys):
    # issue 32: a simulated dataset written as a recording (public function), labelled, gives
    # the analytic masks back
    src = tmp_path / "sim"
    generate_dataset(made.config, src, progress=False, make_record=lambda k, c, n: _record(made))
    m = load_manifest(src)
    assert m["contact_truth"] == TRUTH_SIMULATOR and m["camera"]["width"] == 64
    rec_dir = dataset_to_recording(src, tmp_path / "rec")
    rec = open_recording(rec_dir)
    assert rec.episodes == ("ep000",) and rec.camera.width == 64
    out = tmp_path / "labelled"
    assert main(["label", str(rec_dir), "--out", str(out), "--no-progress"]) == 0
    assert "contact label = geometric contact: n/a" in capsys.readouterr().out
    got = DiskDataset(out, Config.load(out / "config.json"), "train").read(0)
    truth = np.asarray(made.frames.mask_e)
    mine = got["mask_e"][0].astype(bool)
    assert (mine & truth).sum() / (mine | truth).sum() >= 0.97
    # the F/T readings the shards carry give the contact label without a simulator: the made
    # trajectory is free motion, so a wrong frame or sign (|F| ~ 2 m g ~ 1 N) would flag it
    np.testing.assert_array_equal(got["ft"][0], _record(made)["ft"][0].astype(np.float32))
    assert not got["contact"].any()


def test_pusher_joints_put_the_pusher_where_mujoco_does(made):
    import mujoco

    from contactjax.perception.manipulator import joint_addresses, pusher_joints

    m = made.scene.model
    d = mujoco.MjData(m)
    adr, _ = joint_addresses(made.scene)
    pos, yaw, finger = np.array([0.05, -0.03, 0.12]), 0.4, 0.3
    d.qpos[adr] = np.asarray(pusher_joints(pos, yaw, finger))
    mujoco.mj_forward(m, d)
    pusher = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pusher")
    np.testing.assert_allclose(d.xpos[pusher], pos, atol=1e-9)
    # the finger's tip swings towards the pusher's -x for a positive angle
    tip = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")]
    x_axis = d.xmat[pusher].reshape(3, 3)[:, 0]
    assert np.dot(tip - d.xpos[made.scene.finger_body], x_axis) < 0
    assert np.asarray(pusher_joints(np.array([0.0, 0.0, 0.17]), 0.0, 0.0)) == pytest.approx(0.0)
