"""Type checks shared by the configs' ``__post_init__``.

Contract
--------
Where a number is meant, Python and numpy integers and floats are accepted (``np.float32(0.3)``,
``np.int64(3)``) and bools refused: ``True`` is an int to Python, never a meant value of alpha_s
or a step count.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["is_int", "is_real", "real"]


def is_real(value: Any) -> bool:
    """True for int, float and numpy integer/floating scalars; False for bools and the rest."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def is_int(value: Any) -> bool:
    """True for int and numpy integer scalars; False for bools and the rest."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def real(value: Any, name: str, finite: bool = True) -> float:
    """``value`` as a Python float, or ValueError naming ``name`` (bools and non-numbers
    refused; NaN/inf too when ``finite``)."""
    if not is_real(value):
        raise ValueError(f"{name} must be a real number, got {value!r} "
                         f"({type(value).__name__})")
    v = float(value)
    if finite and not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v
