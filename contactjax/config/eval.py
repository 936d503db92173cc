"""The evaluation's configs (contactjax/eval): what is measured, and the OOD split."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from contactjax.config._fields import (
    check_fields,
    choice,
    fail,
    flag,
    instance,
    integer,
    pair,
    real,
)

# The classical latent-space baselines of contactjax.eval.baselines.
BASELINE_KINDS = ("hold", "dmdc", "edmdc", "sindyc")


@dataclass(frozen=True)
class OODConfig:
    """Object ranges of the out-of-distribution split; None keeps the training range.

    The defaults lie outside `ObjectConfig`'s defaults (size 0.03-0.05 m, mass 0.1-0.3 kg,
    friction 0.4-0.8): larger, heavier, grippier and slipperier objects.
    """

    size_range: tuple[float, float] | None = pair((0.05, 0.065), gt=0.005, le=0.5,
                                                  optional=True)
    mass_range: tuple[float, float] | None = pair((0.35, 0.6), gt=0.0, le=100.0, optional=True)
    friction_range: tuple[float, float] | None = pair((0.15, 0.3), gt=0.0, le=5.0,
                                                      optional=True)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class EvalConfig:
    """What `contactjax.eval` measures.

    horizon_s: longest rollout horizon (simulated seconds) of the simulated held-out splits;
      their windows have H = ceil(horizon_s / (stride * frame_dt)) intervals.
    n_traj: held-out trajectories per split; starts_per_traj: windows per trajectory (evenly
      spaced over the training windows' start range). batch_size: windows per jitted call.
    fit_traj: training-distribution trajectories for the probe and the baselines (rounded up
      to whole sim chunks of DataConfig.shard_traj); fit_starts: windows per fit trajectory.
    baselines: which of BASELINE_KINDS to fit in each model's latent space ("hold":
      persistence x(t) = x(t_0)); edmd_dictionary: eDMDc's "poly" (degree-2 monomials) or
      "rbf" (64 Gaussians at k-means centres); sindy_select: pick SINDYc's degree and threshold
      on held-out training windows instead of fitting its defaults.
    probe: fit the linear pose probe (object / pusher pose from the latents).
    hard_gate: also roll the residual model out with the hard gate 1{c_hat > 0.5}.
    ood: the OOD split's ranges (None: no OOD split).
    max_steps_per_interval: the ODE step budget of a rollout is at least this many steps per
      frame interval (the trained config's budget is sized for its training horizon).
    video: write one GIF per model kind of the first held-out window.
    """

    horizon_s: float = real(2.0, gt=0.0, le=600.0)
    n_traj: int = integer(32, ge=1, le=1 << 20)
    starts_per_traj: int = integer(1, ge=1, le=1 << 16)
    batch_size: int = integer(16, ge=1, le=1 << 20)
    fit_traj: int = integer(32, ge=1, le=1 << 20)
    fit_starts: int = integer(4, ge=1, le=1 << 16)
    baselines: tuple[str, ...] = BASELINE_KINDS
    edmd_dictionary: Literal["poly", "rbf"] = choice("poly")
    sindy_select: bool = flag(True)
    probe: bool = flag(True)
    hard_gate: bool = flag(True)
    ood: OODConfig | None = instance(OODConfig(), OODConfig, optional=True)
    max_steps_per_interval: int = integer(16, ge=1, le=1 << 16)
    video: bool = flag(True)

    def __post_init__(self):
        check_fields(self)
        if not (isinstance(self.baselines, tuple) and set(self.baselines) <= set(BASELINE_KINDS)
                and len(set(self.baselines)) == len(self.baselines)):
            fail("EvalConfig", "baselines", self.baselines,
                 f"a tuple of distinct names from {BASELINE_KINDS}")

    @property
    def needs_fit(self) -> bool:
        """Whether anything is fitted on training windows (the probe or a baseline)."""
        return self.probe or bool(self.baselines)
