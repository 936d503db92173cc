"""Frozen, hashable, validated configuration for every stage of the data path.

Each stage has its dataclasses in the module of its name (`sim`, `render`, `data`, `ode`,
`model`, `train`, `eval`, `control`, `perception`); `Config` (`tree`) bundles the run's; `presets`
holds the named presets and `resolve`; `serialize` the JSON round trip. Every field declares
its valid values once, in its metadata (`_fields`), and is checked on construction: a bad
value raises `ValueError` naming the field, the value and the valid range. Configs are
hashable, so they can be static arguments of `jax.jit`; they round-trip through JSON.

Presets: `quick` (a 2-core CPU, minutes), `cpu` (a 2-core CPU, under an hour, staged training)
and `paper` (one GPU).
"""

from contactjax.config.control import PLANNERS, TASKS, CostConfig, PlannerConfig, TaskConfig
from contactjax.config.data import DataConfig
from contactjax.config.eval import BASELINE_KINDS, EvalConfig, OODConfig
from contactjax.config.model import ModelConfig
from contactjax.config.ode import ODEConfig
from contactjax.config.perception import (
    CONTACT_ACCELERATIONS,
    DEPTH_NOISE_PRESETS,
    ICP_ASSOCIATIONS,
    ICP_METHODS,
    DepthNoiseConfig,
    PerceptionConfig,
    depth_noise_preset,
    perception_preset,
)
from contactjax.config.presets import PRESETS, preset, resolve
from contactjax.config.render import CHANNELS, RenderConfig
from contactjax.config.serialize import from_dict, to_dict
from contactjax.config.sim import (
    MAX_PARTS,
    PART_KINDS,
    SHAPES,
    SUPPORTED_OBJECTS,
    CameraConfig,
    ControlConfig,
    DecompositionConfig,
    ObjectConfig,
    PartConfig,
    SimConfig,
)
from contactjax.config.train import SCHEDULES, LossWeights, StagedConfig, TrainConfig
from contactjax.config.tree import Config, with_overrides

__all__ = [
    "BASELINE_KINDS", "CHANNELS", "CONTACT_ACCELERATIONS", "CameraConfig", "Config",
    "ControlConfig", "CostConfig", "DEPTH_NOISE_PRESETS", "DataConfig", "DecompositionConfig",
    "DepthNoiseConfig", "EvalConfig", "ICP_ASSOCIATIONS", "ICP_METHODS", "LossWeights",
    "MAX_PARTS", "ModelConfig", "ODEConfig", "OODConfig", "ObjectConfig", "PART_KINDS",
    "PLANNERS", "PRESETS", "PartConfig", "PerceptionConfig", "PlannerConfig", "RenderConfig",
    "SCHEDULES", "SHAPES", "SUPPORTED_OBJECTS", "SimConfig", "StagedConfig", "TASKS",
    "TaskConfig", "TrainConfig", "depth_noise_preset", "from_dict", "perception_preset",
    "preset", "resolve", "to_dict", "with_overrides",
]
