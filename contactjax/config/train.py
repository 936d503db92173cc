"""Training's configs (contactjax/train): the loss weights, staged training, the optimiser."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from contactjax.config._fields import check_fields, choice, instance, integer, real

SCHEDULES = ("joint", "staged")


def _weight(default: float):
    return real(default, ge=0.0, le=1e6)


@dataclass(frozen=True)
class LossWeights:
    """Per-term weights of equation 20 (all 1 in the proposal)."""

    mask_m: float = _weight(1.0)
    mask_e: float = _weight(1.0)
    flow_m: float = _weight(1.0)
    flow_e: float = _weight(1.0)
    contact: float = _weight(1.0)
    dynamics: float = _weight(1.0)
    # Not a term of eq. 20: staged training's resting-object prior (StagedConfig), where an
    # object rests untouched: in the autoencoder stage x_e's change between window times
    # (over x_e's variance), in the latent stage dx_e/dt over one window interval.
    rest: float = _weight(0.0)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class StagedConfig:
    """Staged training (TrainConfig.schedule = "staged", contactjax/train/staged.py).

    1. autoencoder: the encoder, the shared decoder and the contact classifier (on stop-gradient
       latents) on windows of H = 1 (both times decoded): eq. 20 without L^d, ae_steps steps of
       ae_batch_size windows at learning rate ae_lr.
    2. dynamics: the encoder's latents of every frame are cached once; the vector field and the
       classifier are fitted on windows of those latents, dyn_H window intervals long (0:
       DataConfig.H): L^d, L^c and the resting-object prior (LossWeights.rest), no CNN in the
       loop; dyn_steps steps of dyn_batch_size windows at learning rate dyn_lr.
    3. joint: TrainConfig's own training (eq. 20 on DataConfig's windows: steps, lr, batch)
       from the two stages' parameters; TrainConfig.steps = 0 skips it.

    rest_flow_px: an object counts as resting at a frame where the contact label is 0 and its
    largest analytic flow is below this (pixels per frame).
    """

    ae_steps: int = integer(2000, ge=1, le=1 << 30)
    ae_batch_size: int = integer(32, ge=1, le=1 << 20)
    ae_lr: float = real(1e-3, gt=0.0, le=10.0)
    dyn_steps: int = integer(2000, ge=1, le=1 << 30)
    dyn_batch_size: int = integer(128, ge=1, le=1 << 20)
    dyn_H: int = integer(0, ge=0, le=4096)
    dyn_lr: float = real(3e-3, gt=0.0, le=10.0)
    rest_flow_px: float = real(0.05, gt=0.0, le=100.0)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, logging and checkpoint cadence."""

    # a staged run may end with its latent stage (no joint fine-tune)
    steps: int = integer(2000, ge=lambda c: 0 if c.schedule == "staged" else 1, le=1 << 30)
    lr: float = real(1e-3, gt=0.0, le=10.0)
    warmup_steps: int = integer(100, ge=0, le=1 << 30)
    weight_decay: float = real(1e-4, ge=0.0, le=10.0)
    clip_norm: float = real(1.0, gt=0.0, le=1e6)
    # train steps fused into one jitted lax.scan
    steps_per_call: int = integer(50, ge=1, le=1 << 20)
    eval_every: int = integer(500, ge=1, le=1 << 30)
    checkpoint_every: int = integer(500, ge=1, le=1 << 30)
    seed: int = integer(0, ge=0, le=2**31 - 1)
    loss_weights: LossWeights = LossWeights()
    # held-out batches (of batch_size windows) per evaluation
    eval_batches: int = integer(4, ge=1, le=1 << 20)
    # consecutive skipped (non-finite) steps before a run is diverged
    nan_patience: int = integer(20, ge=1, le=1 << 30)
    # "joint": eq. 20 end to end for `steps` steps (the proposal); "staged": StagedConfig's
    # autoencoder, latent-dynamics and joint stages (contactjax/train/staged.py).
    schedule: Literal["joint", "staged"] = choice("joint", SCHEDULES)
    staged: StagedConfig = instance(StagedConfig(), StagedConfig)

    def __post_init__(self):
        check_fields(self)
