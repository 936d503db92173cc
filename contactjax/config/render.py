"""The renderer's config (contactjax/render)."""

from __future__ import annotations

from dataclasses import dataclass

from contactjax.config._fields import check_fields, fail, integer, real, vector

CHANNELS = ("rgb", "depth")


@dataclass(frozen=True)
class RenderConfig:
    """Image size, channels and the renderer's memory bound.

    chunk: frames rasterized per vmapped call (bounds memory for large batches).
    light_dir: direction *towards* the light, world frame (normalised on use).
    """

    width: int = integer(64, ge=8, le=4096)
    height: int = integer(64, ge=8, le=4096)
    channels: tuple[str, ...] = ("rgb", "depth")
    chunk: int = integer(4096, ge=1, le=1 << 24)
    light_dir: tuple[float, float, float] = vector((0.3, -0.4, 1.0), 3)
    ambient: float = real(0.3, ge=0.0, le=1.0)
    sphere_subdivisions: int = integer(2, ge=0, le=5)
    # 8 segments: 64 faces per capsule, silhouette within 8% of the radius (< 0.1 px at 64x64);
    # the rasterizer's cost is linear in the face count.
    capsule_segments: int = integer(8, ge=4, le=128)
    table_half_extent: float = real(0.6, ge=0.05, le=10.0)
    # checkerboard square (m) so motion is visible in RGB
    table_checker: float = real(0.05, ge=1e-3, le=10.0)
    # depth range (m) of the rasterizer; nearer/farther surfaces are clipped
    znear: float = real(0.01, gt=0.0, le=10.0)
    zfar: float = real(50.0, gt=lambda c: c.znear, le=1e4)
    # triangles per reduction block (bounds the [pixels, triangles] block)
    tri_block: int = integer(1024, ge=1, le=1 << 20)

    def __post_init__(self):
        o = "RenderConfig"
        check_fields(self)
        if not (isinstance(self.channels, tuple) and self.channels):
            fail(o, "channels", self.channels, f"a non-empty tuple from {CHANNELS}")
        for ch in self.channels:
            if ch not in CHANNELS:
                fail(o, "channels", self.channels, f"channel names from {CHANNELS}")
        if len(set(self.channels)) != len(self.channels):
            fail(o, "channels", self.channels, "no repeated channel")
        if all(v == 0 for v in self.light_dir):
            fail(o, "light_dir", self.light_dir, "a non-zero vector")

    @property
    def n_channels(self) -> int:
        """Image channels: 3 for rgb, 1 for depth."""
        return sum(3 if c == "rgb" else 1 for c in self.channels)
