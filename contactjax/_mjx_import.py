"""Imports MuJoCo MJX without the notice of its optional Warp backend.

`import mujoco.mjx` tries the optional Warp backend and prints "Failed to import warp: No module
named 'warp'" (and the same for mujoco_warp) when Warp is not installed. contactjax uses MJX's
JAX backend only (MJX-NOTES.md), so that line says nothing wrong and looks like an error on
every command. `import_quietly` drops exactly those lines; anything else the import prints
(Warp installed but broken, say) is printed as before, and an import that fails still raises.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import re
import sys
from types import ModuleType

# What MJX prints when the optional package is simply not installed, and nothing else.
WARP_ABSENT = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp'")


def drop_warp_notice(text: str) -> str:
    """`text` without the lines that match `WARP_ABSENT` (the other lines unchanged)."""
    lines = text.splitlines(keepends=True)
    return "".join(x for x in lines if not WARP_ABSENT.fullmatch(x.rstrip("\r\n")))


def import_quietly(name: str = "mujoco.mjx") -> ModuleType:
    """Imports module `name` with its Warp-absent notice dropped from stdout.

    Raises:
      whatever the import raises (after printing what it printed).
    """
    if name in sys.modules:
        return sys.modules[name]
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            return importlib.import_module(name)
    finally:
        sys.stdout.write(drop_warp_notice(buf.getvalue()))


__all__ = ["WARP_ABSENT", "drop_warp_notice", "import_quietly"]
