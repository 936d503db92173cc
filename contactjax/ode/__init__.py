"""contactjax.ode: Dormand–Prince 5(4), Bogacki–Shampine 3(2) (adaptive or fixed), RK4, adjoints.

See contactjax/ode/README.md for the measured accuracy, speed and memory of each mode.
"""

from contactjax.ode.controller import PIController
from contactjax.ode.integrate import (
    INVALID_TS,
    MAX_STEPS_REACHED,
    NONFINITE,
    STATUS_MESSAGES,
    STEP_SIZE_UNDERFLOW,
    SUCCESS,
    TOLERANCE_EXCEEDED,
    Adjoint,
    Method,
    ODESolveError,
    Solution,
    Stats,
    StepController,
    config_kwargs,
    odeint,
    odeint_controls,
    solve,
    solve_controls,
)

__all__ = [
    "INVALID_TS", "MAX_STEPS_REACHED", "NONFINITE", "STATUS_MESSAGES", "STEP_SIZE_UNDERFLOW",
    "SUCCESS", "TOLERANCE_EXCEEDED", "Adjoint", "Method", "ODESolveError", "PIController",
    "Solution", "Stats", "StepController", "config_kwargs", "odeint", "odeint_controls", "solve",
    "solve_controls",
]
