"""The evaluation's videos: what is kept of the first held-out window (`video_payload`) and how
it is drawn: ground truth above the decoded rollout, RGB input, masks and colour-coded flow at
each window time (`rollout_frames`), one GIF per model kind (`write_videos`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._figures import write_gif
from contactjax._types import Array
from contactjax.data.windows import Batch
from contactjax.eval.results import RunEvaluation
from contactjax.eval.runs import LoadedRun
from contactjax.model import model as md

FRAME_MS = 100  # one window time per frame, slow enough to follow


def video_payload(run: LoadedRun, b: Batch, x_hat: Array) -> dict[str, Any]:
    """The first window's image, ground truth and decoded rollout at each window time."""
    frames = np.asarray(b.frames[0, run.spec.K - 1:])  # [H+1, Hh, Wh, C] the image at each time
    chans = run.config.render.channels
    if "rgb" in chans:
        i = sum(3 if c == "rgb" else 1 for c in chans[:chans.index("rgb")])
        rgb = frames[..., i:i + 3]
    else:
        d = frames[..., 0]
        rgb = np.repeat(((d - d.min()) / max(np.ptp(d), 1e-6))[..., None], 3, axis=-1)
    xs = jnp.where(jnp.isfinite(x_hat[0]), x_hat[0], 0.0)
    dec = md.decode(run.params, run.spec, xs)
    gt = {k: np.asarray(getattr(b, k)[0]) for k in ("mask_m", "mask_e", "flow_m", "flow_e")}
    pred = {"mask_m": np.asarray(jax.nn.sigmoid(dec["mask_m"])),
            "mask_e": np.asarray(jax.nn.sigmoid(dec["mask_e"])),
            "flow_m": np.asarray(dec["flow_m"]), "flow_e": np.asarray(dec["flow_e"])}
    return {"rgb": rgb, "gt": gt, "pred": pred}


def flow_to_rgb(flow: np.ndarray, max_mag: float) -> np.ndarray:
    """HSV-wheel colour coding of flow (hue = direction, value = |flow| / max_mag), uint8.

    The usual optical-flow visualisation (Baker et al., IJCV 2011). flow: [..., 2] -> [..., 3].
    """
    flow = np.asarray(flow, np.float64)
    mag = np.hypot(flow[..., 0], flow[..., 1])
    h = (np.arctan2(flow[..., 1], flow[..., 0]) / (2 * np.pi)) % 1.0
    v = np.clip(mag / max(max_mag, 1e-9), 0.0, 1.0)
    # HSV -> RGB with s = 1 (Smith 1978)
    i = np.floor(h * 6.0).astype(int) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = np.zeros_like(v), v * (1 - f), v * f
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros(flow.shape[:-1] + (3,))
    for k, (r, g, b) in enumerate(choices):
        sel = i == k
        rgb[sel] = np.stack([r[sel], g[sel], b[sel]], axis=-1)
    return np.round(rgb * 255).astype(np.uint8)


def _gray(mask: np.ndarray) -> np.ndarray:
    m = np.clip(np.asarray(mask, np.float64), 0.0, 1.0)
    return np.repeat(np.round(m * 255).astype(np.uint8)[..., None], 3, axis=-1)


def rollout_frames(rgb: np.ndarray, gt: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray],
                   *, scale: int = 2, times_s: Sequence[float] | None = None) -> np.ndarray:
    """Video frames comparing ground truth (top row) and a decoded rollout (bottom row).

    Args:
      rgb: [T, Hh, Wh, 3] float in [0, 1] (or uint8): the camera image at each window time.
      gt, pred: {"mask_m", "mask_e": [T, Hh, Wh] in [0, 1] (pred: probabilities),
        "flow_m", "flow_e": [T, Hh, Wh, 2] px per window interval}.
      scale: nearest-neighbour upscaling for legibility.
      times_s: [T] seconds after t_0, written on each frame with the row labels (None: no text).

    Returns:
      [T, 2 Hh scale, 5 Wh scale, 3] uint8; the bottom-left panel repeats the image at t_0
      (the only image the rollout saw).
    """
    rgb = np.asarray(rgb)
    rgb8 = rgb if rgb.dtype == np.uint8 else np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    flows = np.concatenate([np.asarray(gt["flow_m"]), np.asarray(gt["flow_e"])])
    mag = np.hypot(flows[..., 0], flows[..., 1])
    top = float(np.percentile(mag[mag > 0], 99)) if np.any(mag > 0) else 1.0
    out = []
    for t in range(rgb8.shape[0]):
        rows = []
        for src, first in ((gt, rgb8[t]), (pred, rgb8[0])):
            panels = [first, _gray(src["mask_m"][t]), _gray(src["mask_e"][t]),
                      flow_to_rgb(src["flow_m"][t], top), flow_to_rgb(src["flow_e"][t], top)]
            rows.append(np.concatenate(panels, axis=1))
        frame = np.concatenate(rows, axis=0)
        frame = np.repeat(np.repeat(frame, scale, axis=0), scale, axis=1)
        if times_s is not None:
            frame = _label(frame, ("truth", f"rollout t={times_s[t]:.2f}s"))
        out.append(frame)
    return np.stack(out)


def _label(frame: np.ndarray, labels: Sequence[str]) -> np.ndarray:
    """Writes one label at the top left of each horizontal half of the frame (PIL's font)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h = frame.shape[0] // len(labels)
    for i, text in enumerate(labels):
        draw.text((2, i * h + 1), text, fill=(255, 255, 0))
    return np.asarray(img)


def write_videos(out_dir: str | Path, runs: Sequence[RunEvaluation]) -> list[Path]:
    """videos/rollout_<kind>.gif of the first run of each model kind that has a video payload."""
    out, seen = [], set()
    for r in runs:
        if r.video is None or r.kind in seen:
            continue
        seen.add(r.kind)
        frames = rollout_frames(r.video["rgb"], r.video["gt"], r.video["pred"], scale=3,
                                times_s=r.horizons_s)
        out.append(write_gif(Path(out_dir) / "videos" / f"rollout_{r.kind}.gif", frames,
                             frame_ms=FRAME_MS))
    return out


__all__ = ["flow_to_rgb", "rollout_frames", "video_payload", "write_videos"]
