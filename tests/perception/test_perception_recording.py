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
from contactjax.data.shards import DiskDataset, ManifestMismatchError, load_manifest
from contactjax.perception.pointcloud import render_prescan_depth
from contactjax.perception.recording import (
    RecordingError,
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
     r"ep000/joints.npy: expected shape \[5, 5\], got \[5, 4\]"),
    (lambda r: np.save(r / "ep000" / "ft.npy", np.full((5, 6), np.nan)),
     r"ep000/ft.npy: has non-finite values"),
    (lambda r: np.save(r / "prescan" / "depth.npy", np.zeros((1, 8, 8))),
     r"prescan/depth.npy: expected shape \[\?, 64, 64\]"),
    (lambda r: (r / "recording.json").write_text(json.dumps(
        {**json.loads((r / "recording.json").read_text()), "camera": {"fx": 1}})),
     r"recording.json: 'camera' needs the fields"),
])
def test_bad_recordings_give_one_line_errors_naming_the_file(recording, tmp_path, damage, match,
                                                             capsys):
    rec = _copy(recording, tmp_path / "bad")
    damage(rec)
    with pytest.raises(RecordingError, match=match):
        r = open_recording(rec)
        r.prescan_depths()
        r.episode(0)
    assert main(["label", str(rec), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactjax label: error:") and "\n" not in err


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
