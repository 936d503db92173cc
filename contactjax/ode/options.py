"""The options of a solve, grouped as diffrax groups them: method, step controller, adjoint.

Each is a small frozen dataclass (hashable, so usable as a static argument under jit) that
checks its own fields on the host when it is made; the checks that involve two of them (bosh3
has no dense output, fixed stepping needs an embedded pair and a discrete adjoint) are made by
`solve` / `solve_controls`. `config_kwargs` builds all three from a contactjax.config.ODEConfig.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from contactjax.ode.controller import PIController

METHODS = ("dopri5", "bosh3", "rk4")
ADJOINTS = ("checkpoint", "backsolve", "direct")
STEPPINGS = ("adaptive", "fixed")
BACKSOLVE_METHODS = ("dopri5", "bosh3")  # the embedded pairs


def _check_choice(name: str, v: Any, choices: tuple) -> None:
    if v not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {v!r}")


def _check_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
        raise ValueError(f"{name} must be an int >= 1, got {v!r}")


def check_number(name: str, v: Any) -> float:
    """v as a float, or a TypeError / ValueError unless it is a static finite real > 0."""
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a Python or NumPy real number (static), got "
                        f"{type(v).__name__}: {v!r}")
    v = float(v)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    return v


@dataclass(frozen=True)
class Method:
    """The integration method.

    name: "dopri5" (adaptive Dormand–Prince 5(4), dense output), "bosh3" (adaptive
      Bogacki–Shampine 3(2), landing solves only: no dense output) or "rk4" (classic fixed-step
      Runge–Kutta, no error control); rk4_substeps: RK4 steps per save interval (name="rk4").
    """

    name: Literal["dopri5", "bosh3", "rk4"] = "dopri5"
    rk4_substeps: int = 2

    def __post_init__(self):
        _check_choice("method", self.name, METHODS)
        _check_int("rk4_substeps", self.rk4_substeps)


@dataclass(frozen=True)
class StepController:
    """How steps are sized: the tolerance, the step budget, adaptive or fixed stepping.

    rtol, atol: the mixed tolerance sc = atol + rtol * max(|y0|, |y1|), static floats > 0;
    max_steps: bound on attempted steps (accepted + rejected), also the checkpoint buffer size;
    pi: the PI controller's constants; stepping: "adaptive", or "fixed": `steps_per_interval`
    equal steps of the method's pair per save interval, the error estimate only checked (status
    TOLERANCE_EXCEEDED above 1); fallback: with stepping="fixed", redo a TOLERANCE_EXCEEDED
    solve adaptively (lax.cond).
    """

    rtol: float = 1e-5
    atol: float = 1e-6
    max_steps: int = 1024
    pi: PIController = PIController()  # noqa: B008 - an immutable NamedTuple
    stepping: Literal["adaptive", "fixed"] = "adaptive"
    steps_per_interval: int = 1
    fallback: bool = False

    def __post_init__(self):
        check_number("rtol", self.rtol)
        check_number("atol", self.atol)
        _check_int("max_steps", self.max_steps)
        if not isinstance(self.pi, PIController):
            raise TypeError(f"pi must be a PIController, got {type(self.pi).__name__}: "
                            f"{self.pi!r}")
        _check_choice("stepping", self.stepping, STEPPINGS)
        _check_int("steps_per_interval", self.steps_per_interval)
        if not isinstance(self.fallback, bool):
            raise TypeError(f"fallback must be a bool, got {type(self.fallback).__name__}: "
                            f"{self.fallback!r}")


@dataclass(frozen=True)
class Adjoint:
    """The gradient mode (contactjax.ode.adjoint explains each).

    kind: "checkpoint" | "backsolve" | "direct"; backsolve_method: the embedded pair of
      backsolve's backward solve (kind="backsolve" only; same rtol/atol): "dopri5" or "bosh3"
      (half the sequential evaluations per step; with dense save times as many steps).
    """

    kind: Literal["checkpoint", "backsolve", "direct"] = "checkpoint"
    backsolve_method: Literal["dopri5", "bosh3"] = "dopri5"

    def __post_init__(self):
        _check_choice("adjoint", self.kind, ADJOINTS)
        _check_choice("backsolve_method", self.backsolve_method, BACKSOLVE_METHODS)


def config_kwargs(cfg: Any) -> dict[str, Method | StepController | Adjoint]:
    """The method, controller and adjoint keywords of solve/solve_controls from an ODEConfig."""
    return dict(
        method=Method(cfg.method, rk4_substeps=cfg.rk4_substeps),
        controller=StepController(rtol=cfg.rtol, atol=cfg.atol, max_steps=cfg.max_steps,
                                  stepping=cfg.stepping, steps_per_interval=cfg.steps_per_interval,
                                  fallback=cfg.fixed_fallback),
        adjoint=Adjoint(cfg.adjoint, backsolve_method=cfg.backsolve_method))
