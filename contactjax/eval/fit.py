"""What is fitted in a run's latent space on training-distribution windows: the linear pose
probe (`probes`) and the classical baselines (`baselines`: hold, DMDc, eDMDc, SINDYc)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contactjax.config import EvalConfig
from contactjax.eval import baselines as bl
from contactjax.eval import probes as pr
from contactjax.eval.runs import LoadedRun
from contactjax.eval.sums import encode_times
from contactjax.eval.windows import WindowSet


def encode_windows(run: LoadedRun, ws: WindowSet, batch_size: int) -> np.ndarray:
    """Encoder latents [M, H+1, 2d] at every window time of a window set."""
    x = np.concatenate([np.asarray(encode_times(run.params, run.spec, b.frames))
                        for b, _, _ in ws.batches(batch_size)])
    return x[:ws.n]


@dataclass
class LatentFit:
    """What is fitted in one run's latent space: the probe (or None), the baselines, and
    scalars describing a fit (e.g. SINDYc's picked degree and threshold)."""

    probe: pr.LinearProbe | None
    baselines: dict[str, bl.LatentBaseline]
    notes: dict[str, dict[str, float]]


def fit_in_latent_space(run: LoadedRun, ws: WindowSet | None, ecfg: EvalConfig) -> LatentFit:
    """The pose probe and the baselines, fitted on this run's latents of training windows.

    Raises:
      ValueError: if `ecfg` needs a fit and `ws` is None.
    """
    if not ecfg.needs_fit:
        return LatentFit(None, {}, {})
    if ws is None:
        raise ValueError("fit windows: EvalConfig asks for a probe or baselines, which are "
                         "fitted on training windows; pass fit_ws")
    x = encode_windows(run, ws, ecfg.batch_size)
    probe = (pr.fit_linear_probe(x.reshape(-1, x.shape[-1]),
                                 ws.targets.reshape(-1, ws.targets.shape[-1]))
             if ecfg.probe else None)
    cfg = run.config
    u = ws.controls()
    fitted, notes = {}, {}
    for k in ecfg.baselines:
        if k == "sindyc" and ecfg.sindy_select:
            fitted[k], info = bl.select_sindyc(x, u, stride=cfg.data.stride, dt=cfg.sim.frame_dt)
            notes[k] = {"sindy_degree": float(info["degree"]),
                        "sindy_threshold": float(info["threshold"])}
        else:
            options = ({"options": bl.EdmdcOptions(dictionary=ecfg.edmd_dictionary)}
                       if k == "edmdc" else {})
            fitted[k] = bl.fit_baseline(k, x, u, stride=cfg.data.stride, dt=cfg.sim.frame_dt,
                                        **options)
    return LatentFit(probe, fitted, notes)


__all__ = ["LatentFit", "encode_windows", "fit_in_latent_space"]
