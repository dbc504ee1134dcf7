"""Command parameters checked before anything acts on them: the protocol's float fields that mean integers."""
from __future__ import annotations

import math

from ..commander import Refused


def integer(value: float, what: str, default: int | None = None) -> int:
    """A parameter the protocol wants as an integer: NaN means `default` (unused; DENIED when there is no
    default), and a value that is infinite or not integral is DENIED, the reason naming `what`."""
    if math.isnan(value) and default is not None:
        return default
    if not math.isfinite(value) or value != int(value):
        raise Refused(f"{what} {value!r} is not an integer", "denied")
    return int(value)
