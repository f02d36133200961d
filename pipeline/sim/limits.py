"""Upper bounds on what the simulator is asked to render, and the check of a request against them.

Kept free of NumPy and OpenCV: the ``citrusmap simulate`` and ``citrusmap demo`` parsers show the
bounds in their ``--help``, which must not load the renderer.
"""
from __future__ import annotations

import math
import numbers

# Upper bounds (of `citrusmap simulate` and `citrusmap demo`), or a typo runs for hours before
# printing anything. Placing the canopy's fruit grows about quadratically (500 fruit: 9 s, 1000:
# 68 s, here); the canopy stretches 10 cm per view and every view is rendered (200 views: about
# 6 s each).
MAX_FRUITS = 500
MAX_VIEWS = 200
SCALE_RANGE = (0.05, 4.0)  # below: a few pixels per fruit; above: 2560x1920 images


def check_numbers(seed, fruits, views, scale, error, names=("--seed", "--fruits", "--views", "--scale")) -> None:
    """Raise ``error`` naming (by ``names``) the first number out of its range (None: not given).

    Used by ``citrusmap simulate`` and ``citrusmap demo`` (their flags) and by
    :func:`pipeline.demo.check_config` (the ``DemoConfig`` fields of library callers), whose
    scan is a simulated session.
    """
    def integer(value):
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)

    if not integer(seed) or seed < 0:
        raise error(f"{names[0]} {seed!r}: must be a non-negative integer")
    for name, value, most in ((names[1], fruits, MAX_FRUITS), (names[2], views, MAX_VIEWS)):
        if value is not None and (not integer(value) or value < 1):
            raise error(f"{name} {value!r}: must be a positive integer")
        if value is not None and value > most:
            raise error(f"{name} {value!r}: must be at most {most}")
    lo, hi = SCALE_RANGE
    if scale is not None and not (isinstance(scale, numbers.Real) and math.isfinite(scale) and lo <= scale <= hi):
        raise error(f"{names[3]} {scale!r}: must be between {lo:g} and {hi:g}")


__all__ = ["MAX_FRUITS", "MAX_VIEWS", "SCALE_RANGE", "check_numbers"]
