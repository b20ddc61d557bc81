"""Numbers over seeds as the tables show them: mean ± SE, and JSON without NaN."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Return the mean and standard error of the finite values (SE nan for one value)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else math.nan


def strict_json(value):
    """Return value with every NaN or infinity replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def mean_se_text(pair: tuple[float, float], digits: int = 2) -> str:
    """Return 'mean ± SE', or the mean alone where there is no SE (one seed)."""
    m, se = pair
    if not np.isfinite(m):
        return 'n/a'
    return f'{m:.{digits}f}' if not np.isfinite(se) else f'{m:.{digits}f} ± {se:.{digits}f}'
