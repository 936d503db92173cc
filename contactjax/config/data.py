"""The training windows' config (contactjax/data)."""

from __future__ import annotations

from dataclasses import dataclass

from contactjax.config._fields import check_fields, fail, integer


@dataclass(frozen=True)
class DataConfig:
    """Training windows: K input frames ending at t, then H future times.

    stride: frames between consecutive window times (and between the K input frames).
    """

    n_traj: int = integer(64, ge=1, le=1 << 24)
    n_frames: int = integer(40, ge=2, le=1 << 20)
    K: int = integer(3, ge=3, le=64)
    H: int = integer(8, ge=1, le=4096)
    stride: int = integer(1, ge=1, le=1000)
    batch_size: int = integer(32, ge=1, le=1 << 20)
    # trajectories per on-disk shard (and per on-device sim+render chunk)
    shard_traj: int = integer(16, ge=1, le=1 << 20)
    # held-out trajectories, simulated from a key independent of training's
    eval_traj: int = integer(8, ge=0, le=1 << 24)
    # the dataset's key: jax.random.key(seed) (on disk and `make_pools`)
    seed: int = integer(0, ge=0, le=2**31 - 1)

    def __post_init__(self):
        check_fields(self)
        need = self.window_frames
        if self.n_frames < need:
            fail("DataConfig", "n_frames", self.n_frames,
                 f">= (K - 1 + H) * stride + 1 = {need} so that one window fits")

    @property
    def window_frames(self) -> int:
        """Frames spanned by one window (K inputs and H future times)."""
        return (self.K - 1 + self.H) * self.stride + 1
