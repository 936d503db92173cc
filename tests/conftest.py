"""Test-wide settings: JAX's persistent compilation cache, so a second run skips XLA compiles."""

import gc
import os
from pathlib import Path

import jax
import pytest

_CACHE = Path(os.environ.get("CONTACTJAX_JAX_CACHE",
                             Path.home() / ".cache" / "contactjax" / "jax-tests"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
os.environ.setdefault("MUJOCO_GL", "osmesa")


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Frees each test module's compiled XLA programs after it. Without this the whole suite in
    one process crashed XLA:CPU in a later compile or cache load (never a module alone); every
    executable holds memory maps of its own, so the likely limit is vm.max_map_count (65530).
    With it the maps stay at a few thousand."""
    yield
    jax.clear_caches()
    gc.collect()


def _renderer_problem() -> str | None:
    """None when MuJoCo's own renderer works on this machine, else why not (one line)."""
    import mujoco

    try:
        r = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
        r.close()
    except Exception as e:  # noqa: BLE001 - any GL failure means "no renderer here"
        return type(e).__name__
    return None


def _mujoco_ids_depth(model, data, camera, height: int, width: int):
    """(geom ids [H, W], -1 where no geom, and depth [H, W] in metres) from mujoco.Renderer."""
    import mujoco
    import numpy as np

    r = mujoco.Renderer(model, height, width)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0  # sites (e.g. the touch-sensor volume) are not geoms: hide them
    try:
        r.update_scene(data, camera, scene_option=opt)
        r.enable_segmentation_rendering()
        seg = r.render().copy()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        depth = r.render().copy()
    finally:
        r.close()
    return np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1), depth


@pytest.fixture(scope="session")
def mujoco_renderer():
    """`render(model, data, camera, height, width) -> (geom ids, depth)` with MuJoCo's own
    renderer; skips the test (or, with CONTACTJAX_REQUIRE_RENDERER=1 as in CI, fails it) when
    that renderer cannot run here."""
    problem = _renderer_problem()
    if problem is not None:
        msg = (f"MuJoCo's renderer cannot run here ({problem}): install OSMesa, e.g. "
               f"apt-get install libosmesa6, and set MUJOCO_GL=osmesa")
        if os.environ.get("CONTACTJAX_REQUIRE_RENDERER") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return _mujoco_ids_depth
