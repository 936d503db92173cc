"""Typed evaluation results: which rollout a row measures, per run and aggregated over seeds.

A `Variant` names a rollout in one run's latent space by fields, never by a parsed label:
the learned vector field with the soft gate ĉ or the hard gate 1{ĉ > 0.5}, or a classical
baseline fitted in that latent space. A `Row` holds one variant's metrics on one split, per
horizon and as scalars; a `RunEvaluation` all rows of one run; `AggregateRow` the mean and
Student's t 95 % interval over the runs (seeds) that share a (split, variant).

Every type converts to and from plain JSON (`to_json` / `from_json`), with `label` written
beside the fields for people reading the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

GATES = ("soft", "hard")
BASELINE_LABELS = {"hold": "hold", "dmdc": "DMDc", "edmdc": "eDMDc", "sindyc": "SINDYc"}


@dataclass(frozen=True, order=True)
class Variant:
    """One rollout in a run's latent space.

    Fields:
      model: the run's model kind ("residual" | "blackbox"): whose encoder made the latents.
      gate: "soft" or "hard" for the learned vector field; None for a baseline.
      baseline: None for the learned vector field, else a `BASELINE_LABELS` key.
    """

    model: str
    gate: str | None = "soft"
    baseline: str | None = None

    def __post_init__(self):
        if self.baseline is None and self.gate not in GATES:
            raise ValueError(f"Variant.gate={self.gate!r} is invalid; expected one of {GATES} "
                             f"for the learned vector field")
        if self.baseline is not None:
            if self.baseline not in BASELINE_LABELS:
                raise ValueError(f"Variant.baseline={self.baseline!r} is invalid; expected one "
                                 f"of {sorted(BASELINE_LABELS)} or None")
            if self.gate is not None:
                raise ValueError(f"Variant.gate={self.gate!r}: a baseline has no gate (None)")

    @property
    def learned(self) -> bool:
        """Whether this is the model's own vector field (not a baseline)."""
        return self.baseline is None

    @property
    def label(self) -> str:
        """The name people read: "residual", "residual (hard gate)", "DMDc @ residual"."""
        if self.baseline is not None:
            return f"{BASELINE_LABELS[self.baseline]} @ {self.model}"
        return self.model if self.gate == "soft" else f"{self.model} (hard gate)"


def _variant_json(v: Variant) -> dict[str, Any]:
    return {"model": v.model, "gate": v.gate, "baseline": v.baseline, "label": v.label}


def _variant_from(d: Mapping[str, Any]) -> Variant:
    return Variant(model=d["model"], gate=d["gate"], baseline=d["baseline"])


@dataclass
class Row:
    """One variant's metrics on one split of one run.

    Fields:
      split: the held-out split ("in_distribution", "ood", or the main job's "held_out").
      variant: which rollout.
      per_horizon: {metric: [H+1] floats (NaN where undefined)}.
      scalars: {metric: float}.
    """

    split: str
    variant: Variant
    per_horizon: dict[str, list[float]]
    scalars: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"split": self.split, **_variant_json(self.variant),
                "per_horizon": self.per_horizon, "scalars": self.scalars}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Row:
        return cls(split=d["split"], variant=_variant_from(d), per_horizon=dict(d["per_horizon"]),
                   scalars=dict(d["scalars"]))


@dataclass
class RunEvaluation:
    """Every row of one evaluated run.

    Fields:
      run: the run's name in reports; kind: its model kind; seed: its training seed; step: the
      evaluated checkpoint's step; checkpoint: "latest" or "best"; path: the run directory;
      horizons_s: [H+1] seconds after t_0 of the window times; rows: the measurements;
      video: numpy arrays of the first held-out window's decoded rollout (not written to JSON:
      {"rgb": [H+1, Hh, Wh, 3], "gt": {...}, "pred": {...}}), or None.
    """

    run: str
    kind: str
    seed: int
    step: int
    checkpoint: str
    path: str
    horizons_s: list[float]
    rows: list[Row]
    video: dict[str, Any] | None = None

    def row(self, split: str, variant: Variant) -> Row | None:
        """The row of (split, variant), or None."""
        return next((r for r in self.rows if r.split == split and r.variant == variant), None)

    def to_json(self) -> dict[str, Any]:
        return {"run": self.run, "kind": self.kind, "seed": self.seed, "step": self.step,
                "checkpoint": self.checkpoint, "path": self.path, "horizons_s": self.horizons_s,
                "rows": [r.to_json() for r in self.rows]}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RunEvaluation:
        return cls(run=d["run"], kind=d["kind"], seed=int(d["seed"]), step=int(d["step"]),
                   checkpoint=d["checkpoint"], path=d["path"],
                   horizons_s=[float(t) for t in d["horizons_s"]],
                   rows=[Row.from_json(r) for r in d["rows"]])


@dataclass
class AggregateRow:
    """One (split, variant) over the runs (seeds) that have it.

    Fields:
      split, variant: as in `Row`; runs: the runs' names (n_seeds of them).
      per_horizon: {metric: {"mean", "lo", "hi": [H+1], "n": runs with the metric}}.
      scalars: {metric: {"mean", "lo", "hi", "n", "values"}}.
      Intervals are Student's t 95 %, NaN with one seed.
    """

    split: str
    variant: Variant
    runs: list[str]
    per_horizon: dict[str, dict[str, Any]]
    scalars: dict[str, dict[str, Any]]

    @property
    def n_seeds(self) -> int:
        return len(self.runs)

    def to_json(self) -> dict[str, Any]:
        return {"split": self.split, **_variant_json(self.variant), "n_seeds": self.n_seeds,
                "runs": self.runs, "per_horizon": self.per_horizon, "scalars": self.scalars}


@dataclass
class Aggregate:
    """All aggregated rows, in first-seen order, and the common horizons."""

    horizons_s: list[float]
    rows: list[AggregateRow]

    @property
    def splits(self) -> list[str]:
        return list(dict.fromkeys(r.split for r in self.rows))

    def split_rows(self, split: str) -> list[AggregateRow]:
        return [r for r in self.rows if r.split == split]

    def row(self, split: str, variant: Variant) -> AggregateRow | None:
        return next((r for r in self.rows if r.split == split and r.variant == variant), None)

    def to_json(self) -> dict[str, Any]:
        return {"horizons_s": self.horizons_s, "rows": [r.to_json() for r in self.rows]}


def check_horizons(runs: Sequence[RunEvaluation]) -> list[float]:
    """The runs' common horizons.

    Raises:
      ValueError: with no runs, or runs evaluated at different horizons.
    """
    if not runs:
        raise ValueError("runs: expected at least one evaluated run, got none")
    h0 = [float(t) for t in runs[0].horizons_s]
    for r in runs[1:]:
        h = [float(t) for t in r.horizons_s]
        if len(h) != len(h0) or not np.allclose(h, h0):
            raise ValueError(f"runs: run {r.run!r} was evaluated at other horizons "
                             f"({len(h)} times up to {h[-1]:.3g} s) than {runs[0].run!r} "
                             f"({len(h0)} times up to {h0[-1]:.3g} s); evaluate all runs alike")
    return h0


def replace_rows(ev: RunEvaluation, rows: list[Row]) -> RunEvaluation:
    """`ev` with other rows."""
    return dataclasses.replace(ev, rows=rows)


__all__ = ["BASELINE_LABELS", "GATES", "Aggregate", "AggregateRow", "Row", "RunEvaluation",
           "Variant", "check_horizons"]
