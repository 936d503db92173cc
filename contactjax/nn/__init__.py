"""contactjax.nn: layers as (init, apply) pairs, the Adam/AdamW optimizer, checkpoint files.

`layers`: Dense, Conv2D, ConvTranspose2D, Upsample2D, DepthToSpace, GroupNorm, LayerNorm,
activations, Flatten, Reshape, CoordChannels, SpatialSoftmax, SpatialBroadcast, `serial`, the
`MLP` / `CNN` builders, initializers and `param_count`.
`optim`: `adamw` / `adam` (init, update) over pytrees, schedules, clipping, decay masks.
`serialize`: atomic, checksummed `save` / `load` of pytrees with JSON metadata.
"""

from contactjax.nn import layers, optim, serialize
from contactjax.nn.layers import (
    CNN,
    MLP,
    Activation,
    Conv2D,
    ConvTranspose2D,
    CoordChannels,
    Dense,
    DepthToSpace,
    Flatten,
    GroupNorm,
    Layer,
    LayerNorm,
    Reshape,
    SpatialBroadcast,
    SpatialSoftmax,
    Upsample2D,
    param_count,
    serial,
)
from contactjax.nn.optim import (
    AdamHParams,
    AdamState,
    Optimizer,
    UpdateInfo,
    adam,
    adamw,
    constant,
    default_decay_mask,
    exponential,
    warmup_cosine,
)
from contactjax.nn.serialize import CheckpointError, load, load_metadata, save

__all__ = [
    "CNN", "MLP", "Activation", "AdamHParams", "AdamState", "CheckpointError", "Conv2D",
    "ConvTranspose2D", "CoordChannels", "Dense", "DepthToSpace", "Flatten", "GroupNorm",
    "Layer", "LayerNorm", "Optimizer", "Reshape", "SpatialBroadcast", "SpatialSoftmax",
    "UpdateInfo", "Upsample2D",
    "adam", "adamw", "constant", "default_decay_mask", "exponential", "layers", "load",
    "load_metadata", "optim", "param_count", "save", "serial", "serialize", "warmup_cosine",
]
