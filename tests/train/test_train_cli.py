"""`contactjax train` / `contactjax run` argument handling: one-line errors, config overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from contactjax.config import preset
from contactjax.train.commands import build_parser, load_config, run_command, train_command


def _parse_error(capsys, argv):
    """(exit code, stderr) of parsing argv, which must exit."""
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    return e.value.code, capsys.readouterr().err.strip()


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
])
def test_bad_arguments_give_one_line_errors(capsys, argv, match):
    code, err = _parse_error(capsys, argv)
    assert code == 2
    assert len(err.splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("argv, match", [
    (["train", "--stream"], "--stream needs --data DIR"),
    (["train", "--data", "/nonexistent/dataset"], "--data: no such directory"),
    (["train", "--sweep", "seeds=2", "seed=1,2"], "seed is given twice"),
    (["train", "--config", "/nonexistent.json"], "--config: no such file"),
])
def test_bad_combinations_fail_before_training(capsys, argv, match):
    args = build_parser().parse_args(argv)
    assert train_command(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_run_with_a_bad_config_file_fails_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"train": {"steps": -5}}')
    args = build_parser().parse_args(["run", "--config", str(bad)])
    assert run_command(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "TrainConfig.steps=-5 is invalid" in err, err


def test_overrides_apply_to_the_preset(tmp_path):
    args = build_parser().parse_args(["train", "--preset", "quick", "--steps", "7", "--model",
                                      "blackbox", "--seed", "3", "--sweep", "seeds=2",
                                      "lr=1e-3,3e-4"])
    cfg = load_config(args)
    q = preset("quick")
    assert cfg.train.steps == 7 and cfg.train.seed == 3 and cfg.model.kind == "blackbox"
    assert cfg.data == q.data and cfg.train.lr == q.train.lr
    assert args.sweep == ["seeds=2", "lr=1e-3,3e-4"] and args.out is None
    path = tmp_path / "c.json"
    q.save(path)
    args = build_parser().parse_args(["run", "--config", str(path), "--out", "x"])
    assert load_config(args) == q and args.out == Path("x")


def test_set_overrides_a_config_field_after_the_preset():
    args = build_parser().parse_args(["train", "--preset", "quick", "--set",
                                      "model.contact_grad=stop", "--set",
                                      "train.loss_weights.contact=0.5", "--steps", "9"])
    cfg = load_config(args)
    q = preset("quick")
    assert cfg.model.contact_grad == "stop" and cfg.train.loss_weights.contact == 0.5
    assert cfg.train.steps == 9 and cfg.data == q.data
    assert cfg.model.latent_dim == q.model.latent_dim


@pytest.mark.parametrize("cmd", ["train", "run"])
@pytest.mark.parametrize("setting, match", [
    ("model.contact_gradient=stop", "model has no field 'contact_gradient'"),
    ("model.contact_grad=maybe", "contact_grad='maybe' is invalid"),
    ("train.steps", "expected PATH=VALUE"),
])
def test_bad_set_fails_in_one_line(capsys, cmd, setting, match):
    args = build_parser().parse_args([cmd, "--set", setting])
    assert (train_command(args) if cmd == "train" else run_command(args)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--set" in err and match in err, err
