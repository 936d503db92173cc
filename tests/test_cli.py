"""`contactjax` command line: generate writes a verified dataset; bad arguments give one line."""

import json
from pathlib import Path

import numpy as np
import pytest

from contactjax import cli
from contactjax.config import Config, DataConfig, RenderConfig
from contactjax.data import shards

# The same tiny configuration as tests/data/test_data_real.py: one compiled sim + render program.
CFG = Config(data=DataConfig(n_traj=2, n_frames=12, K=3, H=2, stride=2, batch_size=4,
                             shard_traj=2, eval_traj=1),
             render=RenderConfig(width=16, height=16, chunk=64))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    cfg_file = tmp / "tiny.json"
    CFG.save(cfg_file)
    out = tmp / "data"
    rc = cli.main(["generate", "--config", str(cfg_file), "--out", str(out), "--preview",
                   "--no-progress"])
    assert rc == 0
    return cfg_file, out


def test_generate_writes_a_verified_dataset_with_previews(generated, capsys):
    cfg_file, out = generated
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"]
    assert Config.from_json(json.dumps(manifest["config"])) == CFG
    assert (out / "preview.png").stat().st_size > 0 and (out / "preview.gif").stat().st_size > 0
    rec = shards.open_dataset(out, CFG).read(0)
    assert rec["rgb"].shape == (2, 12, 16, 16, 3)
    # The written controls are the simulated ones: always inside the actuator range.
    assert np.abs(rec["ctrl"]).max() <= 1.0
    # Running again resumes: nothing is regenerated and the files are unchanged.
    before = {p.name: p.read_bytes() for p in out.glob("*.npz")}
    assert cli.main(["generate", "--config", str(cfg_file), "--out", str(out),
                     "--no-progress"]) == 0
    assert {p.name: p.read_bytes() for p in out.glob("*.npz")} == before
    assert "wrote 2 training + 1 held-out" in capsys.readouterr().out


def _one_line_error(capsys, argv):
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_USAGE
    assert err.startswith("contactjax: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_arguments_give_one_line_errors(capsys, tmp_path, generated):
    _, out = generated
    assert "preset" in _one_line_error(capsys, ["generate", "--preset", "huge", "--out", "x"])
    assert "--out" in _one_line_error(capsys, ["generate"])
    assert "positive" in _one_line_error(capsys, ["generate", "--out", "x", "--n-traj", "0"])
    assert "no such file" in _one_line_error(
        capsys, ["generate", "--out", "x", "--config", str(tmp_path / "none.json")])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"sim": {"timestep": -1.0}}))
    assert "timestep" in _one_line_error(capsys, ["generate", "--out", "x", "--config", str(bad)])
    # A directory holding another configuration's dataset is refused, not mixed.
    assert "n_frames" in _one_line_error(
        capsys, ["generate", "--preset", "quick", "--out", str(out)])
    assert "invalid choice" in _one_line_error(capsys, ["frobnicate"])


def test_multi_host_arguments_are_checked_before_anything_runs(capsys, monkeypatch):
    for v in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(v, raising=False)
    assert "give all three" in _one_line_error(
        capsys, ["train", "--preset", "quick", "--coordinator", "localhost:1234"])
    assert "process_id=3 is invalid" in _one_line_error(
        capsys, ["run", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "3"])


def test_python_dash_m_runs_the_same_cli():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "contactjax", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "evaluate" in out.stdout and "generate" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "contactjax", "train", "--preset", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "nope" in bad.stderr


def test_compile_cache_dir_keeps_a_configured_cache_and_can_be_turned_off():
    from contactjax.cli import compile_cache_dir

    default = str(Path.home() / ".cache" / "contactjax" / "jax")
    assert compile_cache_dir({}, None) == default
    assert compile_cache_dir({"CONTACTJAX_COMPILE_CACHE": "/x/cache"}, "") == "/x/cache"
    assert compile_cache_dir({"CONTACTJAX_COMPILE_CACHE": "/x/cache"}, "/jax/own") is None
    for off in ("off", "OFF", "0", "none"):
        assert compile_cache_dir({"CONTACTJAX_COMPILE_CACHE": off}, None) is None


# ---------------------------------------------------------------------------- usage vs bugs


@pytest.mark.parametrize("bug", [ValueError("a bug deep inside"), TypeError("a bug deep inside"),
                                 PermissionError("a bug deep inside")])
def test_an_error_inside_a_command_keeps_its_traceback(monkeypatch, tmp_path, bug):
    # issue 32: every ValueError, TypeError and OSError used to print as a usage error (exit 2)
    def generate_dataset(*args, **kwargs):
        raise bug

    monkeypatch.setattr(cli, "generate_dataset", generate_dataset)
    with pytest.raises(type(bug), match="a bug deep inside"):
        cli.main(["generate", "--preset", "quick", "--out", str(tmp_path / "d")])


def test_a_bug_exits_with_status_1_and_a_traceback(tmp_path):
    import subprocess
    import sys

    code = ("import sys; import contactjax.cli as c\n"
            "def boom(*a, **k): raise ValueError('a bug deep inside')\n"
            "c.generate_dataset = boom\n"
            f"sys.exit(c.main(['generate', '--preset', 'quick', '--out', {str(tmp_path)!r}]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1
    assert "Traceback" in out.stderr and "ValueError: a bug deep inside" in out.stderr
    assert "usage" not in out.stderr and "contactjax: error" not in out.stderr


def test_a_corrupt_checkpoint_is_the_users_input_and_named(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    CFG.save(run / "config.json")
    (run / "checkpoint.ckpt").write_bytes(b"not a checkpoint")
    err = _one_line_error(capsys, ["evaluate", str(run), "--out", str(tmp_path / "ev"),
                                   "--no-progress"])
    assert str(run / "checkpoint.ckpt") in err
    assert str(tmp_path / "gone") in _one_line_error(
        capsys, ["evaluate", str(tmp_path / "gone"), "--no-progress"])


def test_a_run_directory_of_another_config_is_refused_before_training(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    CFG.save(run / "config.json")
    (run / "checkpoint.ckpt").write_bytes(b"x")
    err = _one_line_error(capsys, ["train", "--preset", "quick", "--out", str(run)])
    assert "holds a run with a different configuration" in err
    err = _one_line_error(capsys, ["train", "--config", str(run / "config.json"), "--out",
                                   str(run), "--no-resume"])
    assert "already holds a checkpoint" in err
    err = _one_line_error(capsys, ["train", "--preset", "quick", "--set", "data.eval_traj=0"])
    assert "eval_traj=0" in err


# ---------------------------------------------------------------------------- MJX's warp notice


def test_no_command_prints_mjx_s_warp_notice():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "contactjax", "label", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "--from-dataset" in out.stdout
    assert "Failed to import" not in out.stdout + out.stderr


def test_import_quietly_drops_only_the_warp_absent_notice(tmp_path, monkeypatch, capsys):
    from contactjax._mjx_import import import_quietly

    (tmp_path / "fake_mjx_a.py").write_text(
        "print(\"Failed to import warp: No module named 'warp'\")\n"
        "print(\"Failed to import mujoco_warp: No module named 'warp'\")\n"
        "print('Failed to import warp: libcuda.so.1: cannot open shared object file')\n")
    (tmp_path / "fake_mjx_b.py").write_text("print('before the error')\nimport not_a_module\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import_quietly("fake_mjx_a")
    assert capsys.readouterr().out == ("Failed to import warp: libcuda.so.1: cannot open "
                                       "shared object file\n")
    with pytest.raises(ModuleNotFoundError, match="not_a_module"):
        import_quietly("fake_mjx_b")
    assert capsys.readouterr().out == "before the error\n"
