"""contactjax: learning continuous contact dynamics from vision, in JAX and MuJoCo MJX.

The public API lives here; everything else is internal to its stage folder.
"""

__version__ = "0.1.0"

from contactjax.config import Config, preset

__all__ = ["Config", "__version__", "preset"]
