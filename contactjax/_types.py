"""Shape aliases used in signatures; the shapes themselves are documented in docstrings."""

from typing import Any

import jax
import numpy as np

Array = jax.Array
ArrayLike = jax.typing.ArrayLike
PRNGKey = jax.Array
PyTree = Any
NPArray = np.ndarray
