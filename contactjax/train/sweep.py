"""Sweeps: N training runs (seeds x hyper-parameters) as one jitted program.

A sweep is the cartesian product of the values given for each swept setting, e.g.
`seeds=5 lr=1e-3,3e-4` is 10 runs. All runs share one compiled program: their parameters,
optimizer states and hyper-parameters carry a leading [R] axis. On a mesh whose run axis is 1
(one device, or data parallelism only) one compiled single-run program is called for each run
in turn (`engine.loop_runs`); when the mesh spreads runs over device groups the call is vmapped
over the run axis (`engine.vmap_runs`). Each run
writes its own `run_dir/run_000/` (config.json with its own TrainConfig, checkpoint,
metrics.jsonl), so `contactjax.load(run_dir / "run_000")` works on it as on a single run.

What can vary under vmap (traced values, `SWEEPABLE`):
  seed / seeds         the run key: parameter init and the order of sampled windows
  lr, weight_decay, clip_norm (the optimizer's traced hyper-parameters, held in its state)
  the loss weights of equation 20: mask_m, mask_e, flow_m, flow_e, contact, dynamics
What cannot (`NOT_SWEEPABLE`): anything that changes array shapes or the compiled program —
  the model kind (residual / blackbox), latent_dim, encoder/decoder channels, MLP widths and
  depths, K, H, stride, batch_size, the image size and channels, the ODE method, tolerances'
  step budget, steps, steps_per_call and warmup_steps (the schedule's shape is static).
  Run one sweep per value of those instead.

Cost: vmapping over convolution weights turns each conv into a grouped convolution, several
times slower than the runs one after another (benchmarks/RESULTS.md), which is why runs are
looped where they can be. `benchmarks/bench_train.py --sweep-runs R --sweep-batching both`
measures both ways.

Equality with separate runs: a swept run computes the same mathematics as the single run with
the same settings; XLA may order the batched reductions differently, so results agree to float32
round-off, not bitwise (tests/train checks this).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Any

from contactjax.config import Config, LossWeights, TrainConfig

LOSS_TERMS = tuple(f.name for f in dataclasses.fields(LossWeights))
_TRAIN_FLOATS = ("lr", "weight_decay", "clip_norm")
SWEEPABLE = ("seed", "seeds", *_TRAIN_FLOATS, *LOSS_TERMS)
NOT_SWEEPABLE = {
    "kind": "the model kind changes the program", "model": "the model kind changes the program",
    "latent_dim": "it changes parameter shapes", "enc_channels": "it changes parameter shapes",
    "dec_channels": "it changes parameter shapes", "mlp_width": "it changes parameter shapes",
    "mlp_depth": "it changes parameter shapes",
    "classifier_width": "it changes parameter shapes",
    "blackbox_width": "it changes parameter shapes", "K": "it changes batch shapes",
    "H": "it changes batch shapes", "stride": "it changes batch shapes",
    "batch_size": "it changes batch shapes", "width": "it changes image shapes",
    "height": "it changes image shapes", "channels": "it changes image shapes",
    "method": "it changes the ODE program", "max_steps": "it changes the ODE program",
    "steps": "all runs share one loop", "steps_per_call": "all runs share one loop",
    "warmup_steps": "the schedule's shape is static in nn.optim",
}


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep: the swept names in order and the value tuple of each.

    axes: ((name, (v0, v1, ...)), ...) in the order given; `seeds=N` becomes ("seed", (s, ...)).
    """

    axes: tuple[tuple[str, tuple[Any, ...]], ...]

    @property
    def n_runs(self) -> int:
        return math.prod(len(v) for _, v in self.axes)

    def points(self) -> list[dict[str, Any]]:
        """The cartesian product, one {name: value} per run, last axis fastest."""
        names = [n for n, _ in self.axes]
        return [dict(zip(names, combo, strict=True))
                for combo in itertools.product(*(v for _, v in self.axes))]


def _parse_float(name: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"sweep: {name}={text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"sweep: {name}={text!r} must be finite")
    return v


def _parse_int(name: str, text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise ValueError(f"sweep: {name}={text!r} is not an integer") from None
    if v < lo:
        raise ValueError(f"sweep: {name}={v} must be >= {lo}")
    return v


def parse_sweep(items: Sequence[str] | str, base_seed: int = 0) -> SweepSpec:
    """Parses `["seeds=5", "lr=1e-3,3e-4"]` (or the same, space-separated, as one string).

    Args:
      items: tokens `name=v1,v2,...`; `seeds=N` means seeds base_seed .. base_seed + N - 1;
        `seed=a,b` gives seeds explicitly. Names from `SWEEPABLE`.
      base_seed: the first seed of `seeds=N` (TrainConfig.seed).

    Returns:
      the SweepSpec (its product is the list of runs).

    Raises:
      ValueError: a one-line message for a malformed token, an unknown or shape-changing name, a
        repeated name, an empty or non-numeric value list.
    """
    if isinstance(items, str):
        items = items.split()
    if not items:
        raise ValueError("sweep: empty; expected tokens like seeds=5 lr=1e-3,3e-4")
    axes: list[tuple[str, tuple[Any, ...]]] = []
    seen: set[str] = set()
    for tok in items:
        name, sep, rhs = tok.partition("=")
        name = name.strip()
        if not sep or not name or not rhs.strip():
            raise ValueError(f"sweep: {tok!r} is not of the form name=v1,v2,...")
        if name in NOT_SWEEPABLE:
            raise ValueError(f"sweep: {name} cannot vary within one sweep program "
                             f"({NOT_SWEEPABLE[name]}); run a separate sweep per value")
        if name not in SWEEPABLE:
            raise ValueError(f"sweep: unknown setting {name!r}; sweepable: {', '.join(SWEEPABLE)}")
        key = "seed" if name in ("seed", "seeds") else name
        if key in seen:
            raise ValueError(f"sweep: {key} is given twice")
        seen.add(key)
        if name == "seeds":
            n = _parse_int(name, rhs.strip(), 1)
            values: tuple[Any, ...] = tuple(range(base_seed, base_seed + n))
        else:
            parts = [p.strip() for p in rhs.split(",")]
            if any(not p for p in parts):
                raise ValueError(f"sweep: {tok!r} has an empty value")
            if name == "seed":
                values = tuple(_parse_int(name, p, 0) for p in parts)
            else:
                values = tuple(_parse_float(name, p) for p in parts)
            if len(set(values)) != len(values):
                raise ValueError(f"sweep: {name} repeats a value in {rhs!r}")
        axes.append((key, values))
    return SweepSpec(tuple(axes))


def apply_point(train: TrainConfig, point: dict[str, Any]) -> TrainConfig:
    """The TrainConfig of one sweep run (validated: a bad value raises ValueError here)."""
    weights = {k: v for k, v in point.items() if k in LOSS_TERMS}
    plain = {k: v for k, v in point.items() if k not in LOSS_TERMS}
    lw = dataclasses.replace(train.loss_weights, **weights) if weights else train.loss_weights
    return dataclasses.replace(train, loss_weights=lw, **plain)


def sweep_configs(config: Config, spec: SweepSpec) -> list[Config]:
    """One full Config per run of the sweep, in the order of `spec.points()`."""
    return [config.replace(train=apply_point(config.train, p)) for p in spec.points()]


def run_name(i: int) -> str:
    """The sub-directory of run i of a sweep."""
    return f"run_{i:03d}"


__all__ = ["LOSS_TERMS", "NOT_SWEEPABLE", "SWEEPABLE", "SweepSpec", "apply_point",
           "parse_sweep", "run_name", "sweep_configs"]
