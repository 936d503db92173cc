"""experiments/cpu_preset.py: which seeds it runs, with which command, which finished jobs it
leaves alone and evaluates, and its argument errors (the main job itself is tested in
tests/test_main_job.py)."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("cpu_preset", ROOT / "experiments/cpu_preset.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["cpu_preset"] = mod
    spec.loader.exec_module(mod)
    return mod


cp = _load()


def _job(root: Path, seed: int, status: str) -> Path:
    job = root / f"seed_{seed}"
    for kind in ("residual", "blackbox"):
        (job / kind).mkdir(parents=True)
    (job / "summary.json").write_text(json.dumps({"status": status}))
    return job


def test_seed_command_sets_both_seeds_and_the_output():
    cmd = cp.seed_command(2, Path("/o"), ["model.latent_dim=8"], progress=False)
    i = cmd.index("run")
    assert cmd[i:i + 3] == ["run", "--preset", "cpu"]
    sets = [cmd[j + 1] for j, a in enumerate(cmd) if a == "--set"]
    assert sets == ["data.seed=2", "train.seed=2", "model.latent_dim=8"]
    assert cmd[cmd.index("--out") + 1] == "/o/seed_2"
    assert cmd[-1] == "--no-progress"


def test_finished_jobs_are_not_run_again_and_are_the_only_ones_evaluated(tmp_path, monkeypatch):
    _job(tmp_path, 0, "finished")
    _job(tmp_path, 1, "interrupted")
    calls = []
    monkeypatch.setattr(cp.subprocess, "call", lambda cmd, **kw: calls.append(cmd) or 0)
    assert cp.run_seed(0, tmp_path, [], False) == (0, 0, 0.0)
    assert calls == []
    seed, rc, _ = cp.run_seed(1, tmp_path, [], False)
    assert (seed, rc) == (1, 0) and len(calls) == 1 and "train.seed=1" in calls[0]
    assert (tmp_path / "seed_1.log").is_file()
    runs = cp.finished_runs(tmp_path, [0, 1, 2])
    assert runs == [tmp_path / "seed_0" / "residual", tmp_path / "seed_0" / "blackbox"]


def test_a_failed_seed_is_reported_and_nothing_is_evaluated(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cp.subprocess, "call", lambda cmd, **kw: 3)
    assert cp.main(["--out", str(tmp_path), "--seeds", "5"]) == 1
    assert "seeds [5] did not finish" in capsys.readouterr().out
    assert not (tmp_path / "evaluation").exists()


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0,a"], "--seeds: expected comma-separated integers, got '0,a'"),
    (["--seeds", "1,1"], "--seeds: expected distinct integers, got '1,1'"),
    (["--jobs", "0"], "--jobs: expected >= 1, got 0"),
])
def test_bad_arguments_name_the_option(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message):
        cp.main(["--out", str(tmp_path), *argv])
