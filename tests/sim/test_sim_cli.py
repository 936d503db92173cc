"""`contactjax generate`: files, manifest, round trip, and one-line errors for bad arguments."""

import json

import jax
import numpy as np
import pytest

from contactjax import cli
from contactjax.config import preset
from contactjax.sim import io
from contactjax.sim.rollout import simulate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, traj):  # traj: compile the shared program first
    out = tmp_path_factory.mktemp("gen") / "quick"
    rc = cli.main(["generate", "--preset", "quick", "--out", str(out), "--no-progress"])
    assert rc == 0
    return out


def test_generate_writes_chunks_and_manifest(dataset):
    cfg = preset("quick")
    m = json.loads((dataset / "manifest.json").read_text())
    assert m["format"] == io.FORMAT
    assert m["n_traj"] == cfg.data.n_traj and m["n_frames"] == cfg.data.n_frames
    assert len(m["chunks"]) == -(-cfg.data.n_traj // cfg.data.shard_traj)
    assert m["config"]["sim"]["timestep"] == cfg.sim.timestep
    assert {"jax", "mujoco", "numpy", "python"} <= set(m["versions"])
    assert m["fields"]["qpos"]["shape"] == [cfg.data.n_frames, 12]
    assert m["fields"]["contact"]["dtype"] == "bool"
    assert 0.25 <= m["contact_fraction"] <= 1.0
    print(f"\nquick dataset: contact in {m['contact_fraction']:.3f} of frames, {m['summary']}")


def test_generate_round_trip_equals_simulate(dataset):
    cfg = preset("quick")
    loaded = io.read_trajectories(dataset)
    assert loaded.qpos.shape[0] == cfg.data.n_traj
    first = simulate(jax.random.fold_in(jax.random.PRNGKey(0), 0), cfg.sim, cfg.data.shard_traj,
                     cfg.data.n_frames, on_failure="ignore")
    k = cfg.data.shard_traj
    for name in ("qpos", "ctrl", "force", "contact", "geom_size", "status"):
        np.testing.assert_array_equal(getattr(loaded, name)[:k], np.asarray(getattr(first, name)))


def test_corrupted_chunk_is_detected(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    with open(copy / "traj_00000.npz", "r+b") as f:
        f.seek(200)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(ValueError, match="checksum"):
        io.read_trajectories(copy)


def _one_line_error(capsys, argv):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE
    assert err.startswith("contactjax: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_arguments_give_one_line_errors(capsys, tmp_path, dataset):
    assert "preset" in _one_line_error(capsys, ["generate", "--preset", "huge", "--out", "x"])
    assert "--out" in _one_line_error(capsys, ["generate"])
    assert "positive" in _one_line_error(capsys, ["generate", "--out", "x", "--n-traj", "0"])
    assert "no such file" in _one_line_error(
        capsys, ["generate", "--out", "x", "--config", str(tmp_path / "none.json")])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"sim": {"timestep": -1.0}}))
    assert "timestep" in _one_line_error(capsys, ["generate", "--out", "x", "--config", str(bad)])
    assert "already holds" in _one_line_error(capsys, ["generate", "--out", str(dataset)])
    assert "invalid choice" in _one_line_error(capsys, ["train"])
    with pytest.raises(ValueError, match="not a contactjax dataset"):
        io.read_manifest(tmp_path)
