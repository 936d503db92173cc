"""The latent ODE solver's config (contactjax/ode)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from contactjax.config._fields import check_fields, choice, fail, flag, integer, real


@dataclass(frozen=True)
class ODEConfig:
    """The latent ODE solver (contactjax.ode)."""

    method: Literal["dopri5", "bosh3", "rk4"] = choice("dopri5")
    adjoint: Literal["backsolve", "checkpoint", "direct"] = choice("checkpoint")
    rtol: float = real(1e-4, gt=0.0, le=1.0)
    atol: float = real(1e-5, gt=0.0, le=1.0)
    max_steps: int = integer(256, ge=1, le=1 << 20)
    rk4_substeps: int = integer(2, ge=1, le=1 << 10)  # RK4 steps per save interval
    # backsolve's backward pair (contactjax.ode.solve): "bosh3" halves its cost on dense ts
    backsolve_method: Literal["dopri5", "bosh3"] = choice("dopri5")
    # "fixed": steps_per_interval steps of the method's pair per control interval in one scan,
    # the error estimate only checked (contactjax.ode.fixed); fixed_fallback redoes a solve
    # whose estimate exceeded the tolerance adaptively.
    stepping: Literal["adaptive", "fixed"] = choice("adaptive")
    steps_per_interval: int = integer(1, ge=1, le=1 << 10)
    fixed_fallback: bool = flag(True)

    def __post_init__(self):
        o = "ODEConfig"
        check_fields(self)
        if self.stepping == "fixed" and self.method == "rk4":
            fail(o, "method", self.method, "'dopri5' or 'bosh3' with stepping='fixed' (rk4 "
                 "always steps fixed: rk4_substeps)")
        if self.stepping == "fixed" and self.adjoint == "backsolve":
            fail(o, "adjoint", self.adjoint, "'checkpoint' or 'direct' with stepping='fixed'")
