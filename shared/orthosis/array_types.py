"""The array types of the core, named once."""

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
"""A float64 array; each function states its shape in its docstring."""
