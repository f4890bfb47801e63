"""The numbers a command prints: floats at float32's significant digits."""

from __future__ import annotations

#: significant digits of the floats afm prints: float32's, which the model computes in;
#: enough for every quantity here and none of a float's binary tail (1.0554999999999999)
DIGITS = 7


def tidy(x, digits: int = DIGITS):
    """``x`` (JSON-ready: dicts, lists, numbers) with every float rounded to ``digits``
    significant digits; ints, bools and the rest as they are."""
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, dict):
        return {k: tidy(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [tidy(v, digits) for v in x]
    return x
