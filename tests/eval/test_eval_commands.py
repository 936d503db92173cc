"""`contactjax evaluate` argument parsing."""

import argparse

import pytest

from contactjax.eval.commands import add_evaluate_arguments, eval_config_from_args


class _Raise(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(message)


def _parse(argv):
    return add_evaluate_arguments(_Raise(prog="evaluate")).parse_args(argv)


def test_defaults_and_options():
    e = eval_config_from_args(_parse(["runs/a"]))
    assert e.horizon_s == 2.0 and e.ood is not None
    assert e.baselines == ("hold", "dmdc", "edmdc", "sindyc")
    args = _parse(["runs/a", "runs/b", "--horizon", "1.5", "--n-traj", "8", "--baselines",
                   "dmdc", "--ood-friction", "0.1,0.2", "--no-hard-gate", "--no-video"])
    e = eval_config_from_args(args)
    assert [str(p) for p in args.run_dirs] == ["runs/a", "runs/b"]
    assert (e.horizon_s, e.n_traj, e.baselines, e.hard_gate, e.video) == (1.5, 8, ("dmdc",),
                                                                         False, False)
    assert e.ood.friction_range == (0.1, 0.2)
    e = eval_config_from_args(_parse(["r", "--no-ood", "--baselines", "none",
                                      "--edmd-dictionary", "rbf"]))
    assert e.ood is None and e.baselines == () and e.edmd_dictionary == "rbf"
    assert not _parse(["r"]).fresh and _parse(["r", "--fresh"]).fresh
    assert _parse(["r"]).checkpoint == "latest"
    assert _parse(["r", "--checkpoint", "best"]).checkpoint == "best"


def test_errors():
    with pytest.raises(ValueError, match="unknown baseline"):
        _parse(["r", "--baselines", "dmdc,gp"])
    with pytest.raises(ValueError, match="LO,HI"):
        _parse(["r", "--ood-mass", "0.3"])
    with pytest.raises(ValueError, match="positive"):
        _parse(["r", "--horizon", "-1"])
    with pytest.raises(ValueError, match="invalid choice: 'last'"):
        _parse(["r", "--checkpoint", "last"])
    with pytest.raises(ValueError, match="friction_range"):
        eval_config_from_args(_parse(["r", "--ood-friction", "0.5,0.1"]))
