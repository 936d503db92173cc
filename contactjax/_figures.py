"""Report plumbing shared by every stage that draws: matplotlib set up once, PNGs and GIFs
written atomically (a reader never sees a partial file).

    plt = pyplot()                       # matplotlib's pyplot on the Agg backend (no display)
    fig, ax = plt.subplots()
    ...
    save_png(fig, out / "plot.png", dpi=110)            # writes and closes the figure
    write_gif(out / "clip.gif", frames, frame_ms=100)   # frames [T, H, W, 3] uint8

matplotlib and imageio are imported on first use: importing them costs seconds, and only the
reports need them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from contactjax._files import atomic_open


def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend (reports run without a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: str | Path, dpi: float | None = None) -> Path:
    """Writes a matplotlib figure to `path` as a PNG (atomically, parent directories made)
    and closes it; dpi None keeps the figure's own."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path) as f:
        fig.savefig(f, format="png", **({} if dpi is None else {"dpi": dpi}))
    pyplot().close(fig)
    return path


def write_gif(path: str | Path, frames: np.ndarray, *, frame_ms: float,
              scale: int = 1) -> Path:
    """Writes frames as a looping GIF (atomically, parent directories made).

    Args:
      path: the file to write.
      frames: [T, H, W, 3] uint8.
      frame_ms: how long each frame shows, in milliseconds.
      scale: each pixel drawn scale x scale (nearest neighbour), for legibility.

    Raises:
      ValueError: frames not [T, H, W, 3] uint8, frame_ms <= 0 or scale < 1.
    """
    import imageio.v3 as iio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames: expected [T, H, W, 3] uint8, got {list(frames.shape)} "
                         f"{frames.dtype}")
    if not frame_ms > 0:
        raise ValueError(f"frame_ms: expected > 0, got {frame_ms}")
    if not isinstance(scale, int) or scale < 1:
        raise ValueError(f"scale: expected an int >= 1, got {scale!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    big = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    with atomic_open(path) as f:
        iio.imwrite(f, big, extension=".gif", duration=frame_ms, loop=0)
    return path


__all__ = ["pyplot", "save_png", "write_gif"]
