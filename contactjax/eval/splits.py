"""The evaluation's held-out splits: which trajectories, how long, which objects.

Each simulated split is a Config: the run's own, with trajectories long enough for windows of
`EvalConfig.horizon_s` (`split_configs`); the out-of-distribution split also replaces the
objects' size, mass and friction ranges (`OODConfig`) and nothing else. Their keys are
`fold_in(key(DataConfig.seed), SPLIT_KEYS[split])`, indices the trainer never uses. The main job
evaluates the training run's own held-out pool instead, as the split `HELD_OUT`.
"""

from __future__ import annotations

import dataclasses
import math

from contactjax.config import Config, EvalConfig, ObjectConfig, OODConfig, SimConfig

SPLIT_KEYS = {"in_distribution": 2, "ood": 3}  # fold_in indices; the trainer uses 0 and 1
HELD_OUT = "held_out"  # the main job's split: the training run's own held-out pool


def eval_horizon(config: Config, horizon_s: float) -> int:
    """Window intervals H covering `horizon_s` seconds at the run's stride and frame interval."""
    interval = config.data.stride * config.sim.frame_dt
    return max(1, math.ceil(horizon_s / interval - 1e-9))


def ood_sim_config(sim: SimConfig, ood: OODConfig) -> SimConfig:
    """The SimConfig with every object's ranges replaced by the OOD ones (None: unchanged)."""
    def change(obj: ObjectConfig) -> ObjectConfig:
        kw = {}
        if ood.size_range is not None and not obj.fixed_size:
            kw["size_range"] = ood.size_range
        if ood.mass_range is not None:
            kw["mass_range"] = ood.mass_range
        if ood.friction_range is not None:
            kw["friction_range"] = ood.friction_range
        return dataclasses.replace(obj, **kw)

    return dataclasses.replace(sim, objects=tuple(change(o) for o in sim.objects))


def split_configs(config: Config, ecfg: EvalConfig) -> dict[str, Config]:
    """The Config of each simulated split: long enough trajectories for the horizon."""
    h = eval_horizon(config, ecfg.horizon_s)
    d = config.data
    # Window starts span the training windows' start range (frames (K-1)S .. T-1-HS of the
    # training length T): the scripted pushes accelerate hardest right after frame 0, so windows
    # that all start there would measure an easier or harder phase than training sampled.
    train_hi = max(d.n_frames - 1 - d.H * d.stride, (d.K - 1) * d.stride)
    n_frames = max(train_hi + h * d.stride + 1,
                   (d.K - 1 + h) * d.stride + 1 + (ecfg.starts_per_traj - 1) * d.stride)
    # held-out keys need not match any training chunking: simulate no more than n_traj
    data = dataclasses.replace(d, H=h, n_frames=max(n_frames, d.K * d.stride + 1),
                               batch_size=ecfg.batch_size,
                               shard_traj=min(d.shard_traj, ecfg.n_traj))
    out = {"in_distribution": config.replace(data=data)}
    if ecfg.ood is not None:
        out["ood"] = config.replace(data=data, sim=ood_sim_config(config.sim, ecfg.ood))
    return out


def describe_ood(ood: OODConfig | None) -> str:
    """The OOD split's ranges in words (the report's header)."""
    if ood is None:
        return "none"
    return (f"object size {ood.size_range} m, mass {ood.mass_range} kg, friction "
            f"{ood.friction_range} (None = training range)")


__all__ = ["HELD_OUT", "SPLIT_KEYS", "describe_ood", "eval_horizon", "ood_sim_config",
           "split_configs"]
