"""The named presets (`quick`, `cpu`, `paper`) and `resolve`, the Config a command line names."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from contactjax.config.data import DataConfig
from contactjax.config.model import ModelConfig
from contactjax.config.render import RenderConfig
from contactjax.config.train import StagedConfig, TrainConfig
from contactjax.config.tree import Config, with_overrides

# Both presets train the contact classifier on stop-gradient latents (contact_grad="stop"), the
# one departure from the proposal's joint gradient: with it the held-out contact term stops
# over-fitting and every held-out model term is lower (experiments/RESULTS.md). ModelConfig's
# own defaults stay the proposal's.


def _quick() -> Config:
    return Config(
        data=DataConfig(n_traj=32, n_frames=40, K=3, H=8, batch_size=16, shard_traj=16),
        # 32x32 keeps the main job within minutes on a 2-core CPU (64x64 takes about twice as long)
        render=RenderConfig(width=32, height=32, chunk=256),
        model=ModelConfig(contact_grad="stop"),
        train=TrainConfig(steps=300, steps_per_call=25, eval_every=100, checkpoint_every=100),
    )


def _cpu() -> Config:
    # A model that works, trained in under an hour on a 2-core CPU with both kinds (staged
    # training, contactjax/train/staged.py); every size was chosen by a measured run
    # (experiments/RESULTS.md, "The cpu preset").
    return Config(
        data=DataConfig(n_traj=768, n_frames=60, K=3, H=20, stride=2, batch_size=16,
                        shard_traj=64, eval_traj=64),
        render=RenderConfig(width=48, height=48, chunk=512),
        model=ModelConfig(latent_dim=16, recon_every=4, contact_grad="stop",
                          decoder_head="subpixel"),
        train=TrainConfig(schedule="staged", steps=300, lr=3e-4, warmup_steps=20,
                          steps_per_call=25, eval_every=500, checkpoint_every=500,
                          staged=StagedConfig(ae_steps=4000, ae_batch_size=32, ae_lr=2e-3,
                                              dyn_steps=1500, dyn_batch_size=64,
                                              dyn_lr=3e-3)),
    )


def _paper() -> Config:
    # Sized to converge within 30 minutes on one GPU (benchmarks/RESULTS.md has its times).
    # Reconstruction at every 8th window time: the decoder costs ~8x the encoder per time. The
    # held-out set is 256 trajectories and 8 batches: 8 trajectories were too few to judge it.
    return Config(
        data=DataConfig(n_traj=4096, n_frames=100, K=3, H=40, batch_size=256, shard_traj=256,
                        eval_traj=256),
        render=RenderConfig(width=64, height=64, chunk=8192),
        model=ModelConfig(latent_dim=16, enc_channels=(32, 64, 128), dec_channels=(128, 64, 32),
                          mlp_width=128, mlp_depth=2, classifier_width=128, recon_every=8,
                          contact_grad="stop"),
        train=TrainConfig(steps=16000, steps_per_call=100, eval_every=1000,
                          checkpoint_every=1000, eval_batches=8),
    )


PRESETS = {"quick": _quick, "cpu": _cpu, "paper": _paper}


def preset(name: str) -> Config:
    """The named preset: 'quick' (a 2-core CPU, minutes: checks the pipeline), 'cpu' (a 2-core
    CPU, under an hour: a model that works) or 'paper' (one GPU)."""
    if name not in PRESETS:
        raise ValueError(f"preset={name!r} is unknown; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


def resolve(preset_name: str = "quick", path: str | Path | None = None,
            overrides: Sequence[str] = ()) -> Config:
    """The Config a command line names: the file at `path` (else the preset), then `overrides`
    (`with_overrides`' PATH=VALUE assignments).

    Raises:
      ValueError: an unknown preset, a missing or invalid file, or a bad override; the message
        names the option (--preset, --config, --set).
    """
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"--config: no such file {str(path)!r}")
        try:
            cfg = Config.load(path)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--config {str(path)!r}: {e}") from None
    else:
        try:
            cfg = preset(preset_name)
        except ValueError as e:
            raise ValueError(f"--preset: {e}") from None
    if overrides:
        try:
            cfg = with_overrides(cfg, overrides)
        except (ValueError, TypeError, KeyError) as e:
            raise ValueError(f"--set: {e}") from None
    return cfg
