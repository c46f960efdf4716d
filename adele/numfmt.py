"""Two number helpers shared by the package: the nearest integer and a float cut to n decimals.

Both give exactly what Python's built-in does for a float (ties to even; a correctly rounded decimal),
written out so that every caller reads the same way.
"""

from __future__ import annotations

import math


def nearest_int(x: float) -> int:
    """The integer nearest to ``x``, ties to the even one (``nearest_int(2.5) == 2``, ``nearest_int(3.5) == 4``)."""
    f = math.floor(x)
    d = x - f
    if d > 0.5 or (d == 0.5 and f % 2 == 1):
        f += 1
    return int(f)


def decimals(x: float, n: int) -> float:
    """``x`` as the float nearest to its correctly rounded n-decimal form (timings and logged figures)."""
    return float(f"{x:.{n}f}")
