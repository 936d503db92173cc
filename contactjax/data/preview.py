"""Pictures of a dataset for a person: a PNG grid and a GIF of RGB, depth, masks and flow.

Flow is colour-coded on the HSV wheel (hue = direction of (du, dv), value = magnitude relative
to the displayed maximum, full saturation), the usual optical-flow visualisation (Baker et al.,
"A Database and Evaluation Methodology for Optical Flow", IJCV 2011, uses the same idea).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from contactjax._figures import pyplot, save_png, write_gif
from contactjax.config import Config

PANELS = ("rgb", "depth", "mask_m", "mask_e", "flow_m", "flow_e")


def flow_to_rgb(flow: np.ndarray, max_mag: float | None = None) -> np.ndarray:
    """HSV-wheel colours of a flow field.

    Args:
      flow: [..., 2] (du, dv).
      max_mag: the magnitude shown at full value (default: the field's largest magnitude).
    Returns:
      [..., 3] uint8; hue = angle of (du, dv) (0 = +u, red), value = |flow| / max_mag.
    """
    from matplotlib.colors import hsv_to_rgb

    flow = np.asarray(flow, np.float64)
    mag = np.hypot(flow[..., 0], flow[..., 1])
    top = float(mag.max()) if max_mag is None else float(max_mag)
    hue = (np.arctan2(flow[..., 1], flow[..., 0]) / (2 * np.pi)) % 1.0
    val = np.clip(mag / top, 0.0, 1.0) if top > 0 else np.zeros_like(mag)
    hsv = np.stack([hue, np.ones_like(hue), val], axis=-1)
    return np.round(hsv_to_rgb(hsv) * 255).astype(np.uint8)


def _depth_to_rgb(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    from matplotlib import colormaps

    d = np.asarray(depth, np.float64)
    x = np.clip((d - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    rgb = colormaps["viridis"](x)[..., :3]
    rgb[d <= 0] = 0.0  # no surface
    return np.round(rgb * 255).astype(np.uint8)


def panels(rec: Mapping[str, np.ndarray], n: int, frames: list[int]
           ) -> tuple[list[list[np.ndarray]], dict[str, float]]:
    """uint8 RGB images [frame][panel] of trajectory n, and the scales used."""
    depth = rec["depth"][n].astype(np.float32)
    seen = depth[depth > 0]
    lo, hi = (float(seen.min()), float(seen.max())) if seen.size else (0.0, 1.0)
    flows = np.concatenate([rec["flow_m"][n], rec["flow_e"][n]]).astype(np.float32)
    mags = np.hypot(flows[..., 0], flows[..., 1])
    top = float(np.percentile(mags[mags > 0], 99)) if (mags > 0).any() else 1.0
    out = []
    for t in frames:
        row = [np.asarray(rec["rgb"][n, t], np.uint8), _depth_to_rgb(depth[t], lo, hi)]
        for k in ("mask_m", "mask_e"):
            m = (np.asarray(rec[k][n, t]) > 0).astype(np.uint8) * 255
            row.append(np.repeat(m[..., None], 3, axis=-1))
        for k in ("flow_m", "flow_e"):
            row.append(flow_to_rgb(rec[k][n, t], top))
        out.append(row)
    return out, {"depth_min_m": lo, "depth_max_m": hi, "flow_max_px_per_frame": top}


def write_preview(rec: Mapping[str, np.ndarray], out_dir: str | Path, config: Config, *,
                  n_rows: int = 4, scale: int = 3) -> dict[str, Any]:
    """Writes `preview.png` (a grid: rows = frames, columns = PANELS) and `preview.gif`.

    Args:
      rec: a trajectory record (a shard's arrays), [n, T, ...].
      out_dir: where to write.
      config: the dataset's Config (frame interval for the titles).
      n_rows: frames in the grid, evenly spaced over the trajectory.
      scale: integer upscaling of the GIF (nearest neighbour).
    Returns:
      {"png": path, "gif": path, "trajectory": index used}.
    Raises:
      ValueError: on n_rows < 1 or scale < 1.
    """
    if not isinstance(n_rows, int) or n_rows < 1:
        raise ValueError(f"n_rows={n_rows!r} is invalid; expected an int >= 1")
    if not isinstance(scale, int) or scale < 1:
        raise ValueError(f"scale={scale!r} is invalid; expected an int >= 1")
    out_dir = Path(out_dir)
    ok = np.flatnonzero(np.asarray(rec["status"]) == 0)
    n = int(ok[0]) if ok.size else 0
    # Prefer a trajectory with contact, so the picture shows an interaction.
    with_contact = [int(i) for i in ok if np.asarray(rec["contact"][i]).any()]
    if with_contact:
        n = with_contact[0]
    t_total = rec["rgb"].shape[1]
    rows = sorted(set(np.linspace(0, t_total - 1, min(n_rows, t_total)).round().astype(int)))
    dt = config.sim.frame_dt
    png = _write_grid(out_dir / "preview.png", rec, n, rows, dt)
    strips, _ = panels(rec, n, list(range(t_total)))
    sep = np.full((rec["rgb"].shape[2], 2, 3), 255, np.uint8)
    gif_frames = [np.concatenate([x for p in row for x in (p, sep)][:-1], axis=1)
                  for row in strips]
    # At least 100 ms a frame (slower than real time for short frame intervals) so a person
    # can follow it.
    gif = write_gif(out_dir / "preview.gif", np.stack(gif_frames),
                    frame_ms=max(round(dt * 1000), 100), scale=scale)
    return {"png": str(png), "gif": str(gif), "trajectory": n}


def _write_grid(path: Path, rec: Mapping[str, np.ndarray], n: int, rows: list[int],
                dt: float) -> Path:
    """The PNG grid of trajectory n: one row per frame in `rows`, one column per panel."""
    imgs, scales = panels(rec, n, rows)
    fig, axes = pyplot().subplots(len(rows), len(PANELS), squeeze=False,
                                  figsize=(1.9 * len(PANELS), 2.0 * len(rows) + 0.6))
    for i, t in enumerate(rows):
        for j, name in enumerate(PANELS):
            ax = axes[i, j]
            ax.imshow(imgs[i][j], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(name, fontsize=10)
            if j == 0:
                c = int(np.asarray(rec["contact"][n, t]))
                ax.set_ylabel(f"t={t} ({t * dt:.2f}s)\ncontact={c}", fontsize=8)
    fig.suptitle(f"trajectory {n}: depth {scales['depth_min_m']:.2f}-"
                 f"{scales['depth_max_m']:.2f} m (viridis); flow hue=direction, "
                 f"value=|flow|/{scales['flow_max_px_per_frame']:.2f} px/frame", fontsize=8)
    fig.tight_layout()
    return save_png(fig, path, dpi=100)


__all__ = ["PANELS", "flow_to_rgb", "panels", "write_preview"]
