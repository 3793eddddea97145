"""The simulator's linear first-order dynamics (muscle activation, finger, effort spent) as
filters whose state carries from one block to the next, so that blocks join seamlessly."""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from orthosis.array_types import FloatArray


class LinearFilter:
    """y[k+1] = a·y[k] + b·x[k]; ``run`` returns y[k] before each update, shape (n,)."""

    def __init__(self, a: float, b: float, initial: float) -> None:
        self._num, self._den = np.array([b]), np.array([1.0, -a])
        self.value = initial
        self._state = np.array([a * initial])  # lfilter's zi for y[-1] = initial

    def run(self, inputs: FloatArray) -> FloatArray:
        if inputs.shape[0] == 0:
            return np.empty(0)
        after, self._state = lfilter(self._num, self._den, inputs, zi=self._state)
        before: FloatArray = np.concatenate([[self.value], after[:-1]])
        self.value = float(after[-1])
        return before


def first_order(time_constant_s: float, initial: float, step_s: float) -> LinearFilter:
    """A first-order lag of ``time_constant_s`` sampled every ``step_s``, from ``initial``."""
    alpha = 1.0 - math.exp(-step_s / time_constant_s)
    return LinearFilter(1.0 - alpha, alpha, initial)
