"""contactjax: learning continuous contact dynamics from vision, in JAX and MuJoCo MJX.

The public API lives here; everything else is internal to its stage folder.

    import contactjax as cj
    model = cj.load(run_dir)                              # a Model pytree (params + static spec)
    x0 = cj.encode(model, frames)                         # [B, K, H, W, C] -> [B, 2 latent_dim]
    ro = cj.rollout(model, x0, controls, ts)              # ro.x: [B, N, 2d]; ro.status
    masks_flows = cj.decode(model, ro.x)                  # Decoded(mask_m, flow_m, mask_e, flow_e)
    p_contact = cj.contact_probability(model, ro.x)       # [B, N]
    pred = cj.predict(model, frames, controls, ts)        # all at once

All functions are pure, work under jax.jit / vmap / grad, and check shapes at trace time
(contactjax/model/api.py documents shapes, errors and the checkpoint layout).
"""

__version__ = "0.1.0"

# First, before any module imports MJX: its notice that the optional Warp backend is absent.
from contactjax._mjx_import import import_quietly

import_quietly("mujoco.mjx")

from contactjax.config import Config, preset  # noqa: E402
from contactjax.model.api import (  # noqa: E402
    Decoded,
    Model,
    Prediction,
    Rollout,
    contact_probability,
    decode,
    encode,
    init_model,
    load,
    param_counts,
    predict,
    rollout,
    save,
    shipped_models,
    split_state,
)
from contactjax.ode import ODESolveError  # noqa: E402

__all__ = [
    "Config", "Decoded", "Model", "ODESolveError", "Prediction", "Rollout", "__version__",
    "contact_probability", "decode", "encode", "init_model", "load", "param_counts", "predict",
    "preset", "rollout", "save", "shipped_models", "split_state",
]
