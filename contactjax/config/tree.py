"""`Config`, the one frozen tree of every stage's config that a run needs, its JSON files and
its PATH=VALUE overrides."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from contactjax.config.data import DataConfig
from contactjax.config.model import ModelConfig
from contactjax.config.ode import ODEConfig
from contactjax.config.render import RenderConfig
from contactjax.config.serialize import from_dict, to_dict
from contactjax.config.sim import SimConfig
from contactjax.config.train import TrainConfig


@dataclass(frozen=True)
class Config:
    """Everything a run needs, one frozen tree."""

    sim: SimConfig = SimConfig()
    render: RenderConfig = RenderConfig()
    data: DataConfig = DataConfig()
    ode: ODEConfig = ODEConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    def replace(self, **changes: Any) -> Config:
        """A copy with whole stage configs replaced, e.g. `cfg.replace(sim=...)`."""
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(to_dict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Config:
        return from_dict(cls, json.loads(text))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Config:
        return cls.from_json(Path(path).read_text())


def with_overrides(cfg: Config, assignments: Sequence[str]) -> Config:
    """`cfg` with dotted-path fields set, e.g. `["model.rollout_target=stop",
    "train.loss_weights.contact=5", "sim.objects.0.mass_range=[0.2,0.4]"]` (a number indexes
    a tuple).

    Each value is read as JSON when it parses (numbers, lists, true/false), else as a string;
    the result is rebuilt through `from_dict`, so every config check runs on it.

    Raises:
      ValueError: an assignment without "=", or a path that names no field.
    """
    data = to_dict(cfg)
    for item in assignments:
        path, sep, text = item.partition("=")
        if not sep or not path:
            raise ValueError(f"override {item!r}: expected PATH=VALUE, e.g. model.latent_dim=32")
        keys = path.split(".")
        node = data
        for depth, key in enumerate(keys):
            if isinstance(node, list) and key.isdigit() and int(key) < len(node):
                key = keys[depth] = int(key)
            elif not isinstance(node, dict) or key not in node:
                where = ".".join(keys[:depth]) or "Config"
                valid = (sorted(node) if isinstance(node, dict) else
                         list(range(len(node))) if isinstance(node, list) else [])
                raise ValueError(f"override {item!r}: {where} has no field {key!r}; "
                                 f"valid fields are {valid}")
            if depth < len(keys) - 1:
                node = node[key]
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node[keys[-1]] = value
    return from_dict(Config, data)
