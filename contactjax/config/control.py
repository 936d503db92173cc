"""Closed-loop control's configs (contactjax/control): tasks, planner costs, planners."""

from __future__ import annotations

from dataclasses import dataclass

from contactjax.config._fields import check_fields, choice, fail, integer, real

TASKS = ("reach", "push", "push_pose")
PLANNERS = ("cem", "mppi", "grad", "cem_grad")


@dataclass(frozen=True)
class TaskConfig:
    """A closed-loop control task (contactjax.control) and its seeded evaluation set.

    Goals are made reachable by construction: from each start, `goal_frames` frames of the
    dataset's scripted approach-and-push of object 0 (push, push_pose) or of its smooth random
    controls (reach) are simulated, and the final state is the goal. A start whose goal moved
    the object (push tasks) or the pusher (reach) less than `min_goal_dist_m` is replaced by the
    next of `candidates` draws, so goals are not trivially met at the start.

    Success (checked after every frame; the episode ends there or at `time_limit_frames`):
      push: object 0's centre within pos_tol_m of the goal (in the table plane);
      push_pose: that, and its yaw within yaw_tol_deg modulo its symmetry (box: 90 deg when
        square in xy, else 180; capsule: 180; sphere: any yaw; mesh: 360);
      reach: the pusher within pos_tol_m, its yaw within yaw_tol_deg and the finger angle
        within finger_tol_deg of the goal.
    coverage > 0 (push_pose only) replaces push_pose's rule by Push-T's: the object's footprint
    covers at least this share of the goal footprint's area (Push-T: 0.95; the object must be
    made of upright boxes, e.g. the T and L presets; control/tasks.py, `coverage`).
    """

    name: str = choice("push", TASKS)
    episodes: int = integer(100, ge=1, le=1 << 20)
    seed: int = integer(0, ge=0, le=2**31 - 1)
    goal_frames: int = integer(40, ge=1, le=1 << 16)
    time_limit_frames: int = integer(120, ge=1, le=1 << 20)
    pos_tol_m: float = real(0.02, gt=0.0, le=1.0)
    yaw_tol_deg: float = real(15.0, gt=0.0, le=180.0)
    finger_tol_deg: float = real(15.0, gt=0.0, le=180.0)
    min_goal_dist_m: float = real(0.04, ge=0.0, le=1.0)
    candidates: int = integer(4, ge=1, le=64)
    coverage: float = real(0.0, ge=0.0, le=1.0)

    def __post_init__(self):
        check_fields(self)
        if self.coverage > 0 and self.name != "push_pose":
            fail("TaskConfig", "coverage", self.coverage,
                 "0 unless name='push_pose' (Push-T's rule)")


def _cost_weight(default: float):
    return real(default, ge=0.0, le=1e6)


@dataclass(frozen=True)
class CostConfig:
    """Weights of a planner's cost (contactjax.control).

    Latent cost (a learned model): sum over the planned times of
    (w_m |x_m - g_m|^2 + w_e |x_e - g_e|^2) / latent_dim toward the goal latent g, the last
    time weighted by terminal_weight; plus mask_weight times the mean squared difference of the
    decoded masks at the last time (w_m, w_e weighting the manipulator and object masks).
    Oracle cost (the true state): the same sum with the pusher's and the object's pose errors,
    scaled by the task's tolerances, in place of the latent distances.
    Both add action_weight * mean(u^2).
    """

    w_m: float = _cost_weight(0.2)
    w_e: float = _cost_weight(1.0)
    terminal_weight: float = _cost_weight(4.0)
    action_weight: float = _cost_weight(1e-3)
    mask_weight: float = _cost_weight(0.0)

    def __post_init__(self):
        check_fields(self)
        if self.w_m == 0 and self.w_e == 0:
            fail("CostConfig", "w_e", self.w_e, "w_m > 0 or w_e > 0")


@dataclass(frozen=True)
class PlannerConfig:
    """A receding-horizon planner (contactjax.control.planners).

    horizon planned actions, each held action_repeat frames (SimConfig.frame_dt each); after
    planning, the first `execute` actions run and the plan, shifted, warm-starts the next one.
    cem / mppi: `iterations` rounds of `samples` sequences from N(mean, std^2) clipped to
    [-1, 1] (the warm start is one of them), refit to the `elites` lowest costs; mppi weights
    the elites by exp(-(cost - min) / (temperature * gap)), gap = their mean cost - min.
    grad: `grad_iterations` Adam steps (lr grad_lr, cosine-decayed) on z with u = tanh(z),
    through the model's rollout gradient.
    cem_grad: cem, then grad from its plan.
    ode: a latent model's solver while planning ("model": its own; "rk4": one RK4 step per
    action, a fixed cost).
    """

    kind: str = choice("cem", PLANNERS)
    horizon: int = integer(8, ge=1, le=4096)
    action_repeat: int = integer(3, ge=1, le=1000)
    execute: int = integer(1, ge=1, le=lambda c: c.horizon)
    samples: int = integer(256, ge=2, le=1 << 20)
    elites: int = integer(32, ge=1, le=lambda c: c.samples)
    iterations: int = integer(6, ge=1, le=1 << 12)
    init_std: float = real(0.5, gt=0.0, le=10.0)
    min_std: float = real(0.05, ge=0.0, le=lambda c: c.init_std)
    momentum: float = real(0.1, ge=0.0, lt=1.0)
    temperature: float = real(0.5, gt=0.0, le=1e6)
    grad_iterations: int = integer(20, ge=1, le=1 << 16)
    grad_lr: float = real(0.1, gt=0.0, le=10.0)
    # a latent model's solver while planning: "model" (its own ODEConfig) or "rk4" (one
    # fixed RK4 step per planned action: no adaptive loop, a fixed cost per iteration)
    ode: str = choice("model", ("model", "rk4"))

    def __post_init__(self):
        check_fields(self)

    @property
    def frames_per_replan(self) -> int:
        """Frames simulated between two replanning steps."""
        return self.execute * self.action_repeat
