"""Error classes of the core: each names the argument or file that was wrong."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any


class CoreInputError(ValueError):
    """An argument given to a core function is invalid (the message names it)."""


class NonFiniteUpdateError(FloatingPointError):
    """An update produced a NaN/inf loss or gradient; the parameters were left unchanged."""


class CheckpointError(ValueError):
    """A checkpoint cannot be loaded into a module (names, shapes or architecture differ)."""


# Rules a config field is checked against: (test, the rule as an error message says it).
UNIT_INTERVAL = (lambda v: 0.0 < v <= 1.0, 'in (0, 1]')
CLOSED_UNIT_INTERVAL = (lambda v: 0.0 <= v <= 1.0, 'in [0, 1]')
POSITIVE = (lambda v: v > 0 and math.isfinite(v), 'finite and > 0')
NON_NEGATIVE = (lambda v: v >= 0 and math.isfinite(v), 'finite and >= 0')
COUNT = (lambda v: not isinstance(v, bool) and int(v) == v and v >= 1, 'an integer >= 1')


def require(config: object, names: tuple[str, ...],
            rule: tuple[Callable[[Any], bool], str]) -> None:
    """Raise CoreInputError naming the first field of `names` whose value breaks `rule`."""
    test, text = rule
    for name in names:
        value = getattr(config, name)
        try:
            ok = bool(test(value))
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok:
            raise CoreInputError(f'{name} must be {text}, got {value!r}')
