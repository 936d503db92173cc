"""Test-wide settings: JAX's persistent compilation cache, so a second run skips XLA compiles."""

import os
from pathlib import Path

import jax

_CACHE = Path(os.environ.get("CONTACTJAX_JAX_CACHE",
                             Path.home() / ".cache" / "contactjax" / "jax-tests"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
os.environ.setdefault("MUJOCO_GL", "osmesa")
