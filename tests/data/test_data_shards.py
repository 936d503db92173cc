"""Shards and manifest: exact round trip, resume, corruption, mismatch, reader; device == disk."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import jax
import numpy as np
import pytest
from _data_fakes import Counting, make_fake, tiny_config

from contactjax.config import Config, RenderConfig, SimConfig
from contactjax.data import generate, shards, windows
from contactjax.data.device import split_keys


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A fake dataset: 5 train trajectories in shards of 2 (train_00001 has a flagged one)."""
    cfg = tiny_config(n_traj=5, shard_traj=2, eval_traj=1)
    out = tmp_path_factory.mktemp("ds")
    calls = Counting(make_fake(bad=(1,)))
    with pytest.warns(UserWarning, match=r"2 of 5 train trajectories are flagged"):
        manifest = generate.generate_dataset(cfg, out, progress=False, make_record=calls)
    return cfg, out, manifest, calls


def test_manifest_records_every_shard_with_its_checksum(dataset):
    cfg, out, manifest, calls = dataset
    assert calls.calls == 3 + 1  # three train shards, one eval shard
    assert set(manifest["shards"]) == {"train_00000.npz", "train_00001.npz", "train_00002.npz",
                                       "eval_00000.npz"}
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["complete"] and on_disk["shards"] == manifest["shards"]
    for name, e in manifest["shards"].items():
        payload = (out / name).read_bytes()
        assert e["sha256"] == hashlib.sha256(payload).hexdigest() and e["bytes"] == len(payload)
    # the label's agreement with the geometric contact, over the kept trajectories' frames
    recs = [shards.read_shard(out / e["file"], e) for e in manifest["shards"].values()
            if e["split"] == "train"]
    ok = np.concatenate([r["status"] for r in recs]) == 0
    same = np.concatenate([r["contact"] == r["contact_true"] for r in recs])[ok]
    assert 0.2 < same.mean() < 0.8  # the fakes draw the two independently
    assert manifest["train_counts"] == {"n_traj": 5, "n_ok": 3, "n_excluded": 2,
                                        "visible_fraction": pytest.approx(1.0),
                                        "contact_agreement": pytest.approx(same.mean())}
    assert manifest["contact_truth"] == shards.TRUTH_SIMULATOR
    assert manifest["fields"]["rgb"] == {"dtype": "uint8", "shape": [None, 12, 8, 8, 3]}
    assert manifest["fields"]["flow_e"]["dtype"] == "float16"
    assert manifest["config"]["data"]["n_traj"] == 5
    assert "jax" in manifest["packages"] and "mujoco" in manifest["packages"]
    assert not list(out.glob(".*tmp*"))  # no temporary file left behind


def test_shards_round_trip_exactly(dataset):
    cfg, out, manifest, _ = dataset
    train_key = split_keys(jax.random.key(cfg.data.seed))[0]
    want = make_fake(bad=(1,))(jax.random.fold_in(train_key, 2), cfg, 2)
    got = shards.read_shard(out / "train_00002.npz", manifest["shards"]["train_00002.npz"])
    assert set(got) == set(shards.RECORD_DTYPES)
    for k, v in got.items():
        w = np.asarray(want[k])[:1]  # the last shard holds trajectory 4 only
        assert v.dtype == np.dtype(shards.RECORD_DTYPES[k]) and v.shape == w.shape, k
        np.testing.assert_array_equal(v, w, err_msg=k)
    # Deterministic bytes: re-encoding the same data gives the file (and its checksum) again.
    assert shards.encode_shard(got) == (out / "train_00002.npz").read_bytes()


def test_device_and_disk_give_identical_batches(dataset):
    cfg, out, _, _ = dataset
    ds = shards.open_dataset(out, cfg)
    pool = jax.device_put(ds.to_pool())
    traj, t0 = windows.sample_indices(pool, jax.random.key(5),
                                      dataclasses.replace(cfg.data, batch_size=16))
    dev = windows.gather_windows(pool, traj, t0, cfg)
    disk = ds.windows(np.asarray(traj), np.asarray(t0))
    for f in windows.Batch._fields:
        a, b = np.asarray(getattr(dev, f)), np.asarray(getattr(disk, f))
        assert a.dtype == b.dtype == np.float32, f
        np.testing.assert_array_equal(a, b, err_msg=f)


def test_reader_epoch_visits_each_valid_window_once(dataset):
    cfg, out, _, _ = dataset
    ds = shards.open_dataset(out, cfg)
    ok = ds.to_pool().ok
    assert ok.tolist() == [True, False, True, False, True]
    traj, t0 = windows.all_windows(ok, cfg.data.n_frames, cfg.data)
    every = ds.windows(traj, t0)
    # u (random controls over the window) identifies a window uniquely.
    ids = {every.u[i].tobytes(): (int(traj[i]), int(t0[i])) for i in range(traj.size)}
    assert len(ids) == traj.size
    seen = []
    for b in ds.batches(seed=1, epochs=1, shards_in_memory=2, drop_last=False):
        assert b.frames.shape[1:] == every.frames.shape[1:] and b.frames.dtype == np.float32
        for i in range(b.u.shape[0]):
            j = ids[b.u[i].tobytes()]
            seen.append(j)
            k = traj.tolist().index(j[0]) + (j[1] - t0.min())
            np.testing.assert_array_equal(b.frames[i], every.frames[k])
            np.testing.assert_array_equal(b.flow_e[i], every.flow_e[k])
    assert sorted(seen) == sorted(ids.values())  # each once, flagged trajectories never
    order2 = [ids[b.u[i].tobytes()] for b in ds.batches(seed=2, drop_last=False)
              for i in range(b.u.shape[0])]
    assert order2 != seen  # shuffled differently with another seed
    batches = list(ds.batches(seed=1, epochs=2))  # drop_last: full batches only
    assert all(b.u.shape[0] == cfg.data.batch_size for b in batches)
    dev = next(iter(ds.batches(seed=1, to_device=True)))
    assert isinstance(dev.frames, jax.Array)
    np.testing.assert_array_equal(np.asarray(dev.frames), batches[0].frames)
    ev = shards.open_dataset(out, cfg, "eval")
    assert ev.n_traj == 1 and next(iter(ev.batches(drop_last=False))).u.shape[1] == 4


def _copy(src, dst):
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_corrupted_and_truncated_shards_raise_naming_the_file(dataset, tmp_path):
    cfg, out, _, _ = dataset
    d = _copy(out, tmp_path / "c")
    p = d / "train_00001.npz"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p.write_bytes(bytes(raw))
    ds = shards.open_dataset(d, cfg)
    with pytest.raises(shards.CorruptShardError,
                       match=r"train_00001\.npz: sha256 .* \(corrupted\)"):
        list(ds.batches(epochs=1))
    q = d / "train_00002.npz"
    q.write_bytes(q.read_bytes()[:-100])
    with pytest.raises(shards.CorruptShardError,
                       match=r"train_00002\.npz: \d+ bytes .* \(truncated"):
        ds.read(2)
    (d / "train_00000.npz").unlink()
    with pytest.raises(shards.CorruptShardError, match=r"train_00000\.npz: cannot be read"):
        ds.to_pool()


def test_resume_skips_complete_shards_and_redoes_incomplete_ones(dataset, tmp_path):
    cfg, out, manifest, _ = dataset
    d = _copy(out, tmp_path / "r")
    calls = Counting(make_fake(bad=(1,)))
    with pytest.warns(UserWarning, match="flagged"):
        m2 = generate.generate_dataset(cfg, d, progress=False, make_record=calls)
    assert calls.calls == 0 and m2["shards"] == manifest["shards"]
    # Interrupted run: shard 1 renamed into place but not recorded; shard 2 half-written.
    m = json.loads((d / "manifest.json").read_text())
    del m["shards"]["train_00001.npz"], m["shards"]["train_00002.npz"]
    m["complete"] = False
    (d / "manifest.json").write_text(json.dumps(m))
    (d / "train_00002.npz").write_bytes((d / "train_00002.npz").read_bytes()[:50])
    (d / ".train_00002.npz.tmp-123").write_bytes(b"partial")
    with pytest.raises(ValueError, match=r"incomplete: shards \[1, 2\]"):
        shards.open_dataset(d, cfg)
    calls = Counting(make_fake(bad=(1,)))
    with pytest.warns(UserWarning, match="flagged"):
        m3 = generate.generate_dataset(cfg, d, progress=False, make_record=calls)
    assert calls.calls == 2 and m3["shards"] == manifest["shards"]  # identical bytes again
    # A corrupted recorded shard is redone too (one call), resume=False redoes all (four).
    p = d / "eval_00000.npz"
    raw = bytearray(p.read_bytes())
    raw[100] ^= 0x01
    p.write_bytes(bytes(raw))
    calls = Counting(make_fake(bad=(1,)))
    with pytest.warns(UserWarning, match="flagged"):
        generate.generate_dataset(cfg, d, progress=False, make_record=calls)
    assert calls.calls == 1
    calls = Counting(make_fake(bad=(1,)))
    with pytest.warns(UserWarning, match="flagged"):
        generate.generate_dataset(cfg, d, progress=False, resume=False, make_record=calls)
    assert calls.calls == 4


def test_manifest_mismatch_raises(dataset, tmp_path):
    cfg, out, _, _ = dataset
    other = cfg.replace(sim=SimConfig(frame_skip=4))
    with pytest.raises(shards.ManifestMismatchError, match=r"sim\.frame_skip: 5 vs 4"):
        shards.open_dataset(out, other)
    more = cfg.replace(data=dataclasses.replace(cfg.data, n_traj=6))
    with pytest.raises(shards.ManifestMismatchError, match=r"data\.n_traj: 5 vs 6"):
        generate.generate_dataset(more, out, progress=False, make_record=make_fake())
    # Window sizes, batch size and channels do not change the data: the dataset serves them.
    reuse = Config(sim=cfg.sim, render=RenderConfig(width=8, height=8, channels=("depth",)),
                   data=dataclasses.replace(cfg.data, K=4, H=1, stride=1, batch_size=3))
    b = next(iter(shards.open_dataset(out, reuse).batches()))
    assert b.frames.shape == (3, 5, 8, 8, 1)
    with pytest.raises(FileNotFoundError, match="no dataset manifest"):
        shards.open_dataset(tmp_path, cfg)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(shards.ManifestMismatchError, match="not valid JSON"):
        shards.open_dataset(tmp_path, cfg)
    with pytest.raises(ValueError, match=r"split='test' is unknown"):
        shards.open_dataset(out, cfg, "test")
    with pytest.raises(ValueError, match=r"record: missing fields \['xquat'\]"):
        shards.encode_shard({k: np.zeros(1) for k in shards.RECORD_DTYPES if k != "xquat"})


def test_visibility_and_all_flagged_reported(tmp_path):
    cfg = tiny_config(n_traj=2, eval_traj=0)
    with pytest.warns(UserWarning, match=r"visible in only 0\.0% of the training frames"):
        generate.generate_dataset(cfg, tmp_path / "v", progress=False,
                                  make_record=make_fake(visible=False))
    with pytest.raises(ValueError, match="all 2 training trajectories are flagged"), \
            pytest.warns(UserWarning, match="flagged"):
        generate.generate_dataset(cfg, tmp_path / "f", progress=False,
                                  make_record=make_fake(bad=(0, 1)))
