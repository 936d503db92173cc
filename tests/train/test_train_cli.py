"""`contactjax train` / `contactjax run` argument handling: one-line errors, config overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from contactjax import cli
from contactjax.config import preset


def _one_line_error(capsys, argv):
    """stderr of a command that must fail with the usage status."""
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("argv, match", [
    (["train", "--steps", "0"], "expected a positive integer, got 0"),
    (["train", "--steps", "ten"], "expected a positive integer, got 'ten'"),
    (["train", "--model", "mlp"], "invalid choice: 'mlp'"),
    (["train", "--preset", "huge"], "invalid choice: 'huge'"),
    (["train", "--seed", "-3"], "expected a seed in [0, 2^31), got -3"),
    (["train", "--sweep", "lr=fast"], "lr='fast' is not a number"),
    (["train", "--sweep", "latent_dim=4,8"], "latent_dim cannot vary within one sweep program"),
    (["train", "--sweep", "seeds"], "not of the form name=v1,v2"),
    (["train", "--sweep"], "expected at least one argument"),
    (["run", "--steps", "-1"], "expected a positive integer"),
    (["run", "--model", "residual"], "unrecognized arguments: --model"),
    (["train", "--sweep", "seeds=2", "--processes", "0"], "expected a positive integer, got 0"),
])
def test_bad_arguments_give_one_line_errors(capsys, argv, match):
    assert match in _one_line_error(capsys, argv)


@pytest.mark.parametrize("argv, match", [
    (["train", "--stream"], "--stream needs --data DIR"),
    (["train", "--data", "/nonexistent/dataset"], "--data: no such directory"),
    (["train", "--sweep", "seeds=2", "seed=1,2"], "seed is given twice"),
    (["train", "--config", "/nonexistent.json"], "--config: no such file"),
    (["train", "--processes", "2"], "--processes needs --sweep"),
    (["generate", "--config", "/nonexistent.json", "--out", "x"], "--config: no such file"),
])
def test_bad_combinations_fail_before_training(capsys, argv, match):
    assert match in _one_line_error(capsys, argv)


def test_run_with_a_bad_config_file_fails_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"train": {"steps": -5}}')
    assert "TrainConfig.steps=-5 is invalid" in _one_line_error(
        capsys, ["run", "--config", str(bad)])


def test_overrides_apply_to_the_preset(tmp_path):
    args = cli.build_parser().parse_args(["train", "--preset", "quick", "--steps", "7",
                                          "--model", "blackbox", "--seed", "3", "--sweep",
                                          "seeds=2", "lr=1e-3,3e-4"])
    cfg, name = cli.command_config(args)
    q = preset("quick")
    assert cfg.train.steps == 7 and cfg.train.seed == 3 and cfg.model.kind == "blackbox"
    assert cfg.data == q.data and cfg.train.lr == q.train.lr and name == "quick"
    assert args.sweep == ["seeds=2", "lr=1e-3,3e-4"] and args.out is None
    path = tmp_path / "c.json"
    q.save(path)
    args = cli.build_parser().parse_args(["run", "--config", str(path), "--out", "x"])
    assert cli.command_config(args) == (q, "c") and args.out == Path("x")


@pytest.mark.parametrize("cmd", ["generate", "train", "run"])
def test_every_config_command_takes_set_after_the_preset(cmd):
    extra = ["--out", "x"] if cmd == "generate" else []
    args = cli.build_parser().parse_args([cmd, "--preset", "quick", "--set",
                                          "model.contact_grad=full", "--set",
                                          "train.loss_weights.contact=0.5", "--set",
                                          "data.n_traj=48", *extra])
    cfg, _ = cli.command_config(args)
    q = preset("quick")
    assert cfg.model.contact_grad == "full" and cfg.train.loss_weights.contact == 0.5
    assert cfg.data.n_traj == 48 and cfg.data.K == q.data.K
    assert cfg.model.latent_dim == q.model.latent_dim


def test_generate_options_apply_after_set():
    args = cli.build_parser().parse_args(["generate", "--set", "data.n_traj=48", "--n-traj",
                                          "5", "--chunk", "5", "--out", "x"])
    cfg, _ = cli.command_config(args)
    assert cfg.data.n_traj == 5 and cfg.data.shard_traj == 5


@pytest.mark.parametrize("cmd", ["generate", "train", "run"])
@pytest.mark.parametrize("setting, match", [
    ("model.contact_gradient=stop", "model has no field 'contact_gradient'"),
    ("model.contact_grad=maybe", "contact_grad='maybe' is invalid"),
    ("train.steps", "expected PATH=VALUE"),
])
def test_bad_set_fails_in_one_line(capsys, cmd, setting, match):
    extra = ["--out", "x"] if cmd == "generate" else []
    err = _one_line_error(capsys, [cmd, "--set", setting, *extra])
    assert "--set" in err and match in err, err
