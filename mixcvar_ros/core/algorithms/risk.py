"""Risk measures of an empirical return distribution (paper Sec. 2.1, Eqs. 1-2).

For a sample z_1..z_N the empirical distribution puts mass 1/N on each z_i. Its alpha-quantile
is q_alpha = min{z | F(z) >= alpha} and its CVaR is (1/alpha) * integral_0^alpha q_beta dbeta
(Eq. 1), computed exactly: the atom that straddles alpha contributes only its fractional mass.
"""

from __future__ import annotations

import math

import numpy as np

from mixcvar_ros.core.errors import CoreInputError


def check_alpha(alpha: float) -> float:
    """Return alpha as a float, or raise CoreInputError unless 0 < alpha <= 1."""
    try:
        value = float(alpha)
    except (TypeError, ValueError):
        raise CoreInputError(f'alpha must be a number in (0, 1], got {alpha!r}') from None
    if not (0.0 < value <= 1.0):
        raise CoreInputError(f'alpha must be in (0, 1], got {value}')
    return value


def check_sample(samples: object, name: str = 'samples') -> np.ndarray:
    """Return a 1-D float64 copy of samples; reject empty, non-1-D or non-finite input."""
    array = np.asarray(samples, dtype=np.float64)
    if array.ndim != 1:
        raise CoreInputError(f'{name} must be 1-D, got shape {array.shape}')
    if array.size == 0:
        raise CoreInputError(f'{name} is empty')
    if not np.all(np.isfinite(array)):
        raise CoreInputError(f'{name} contains NaN or inf: {array[~np.isfinite(array)][:5]}')
    return array


def tail_count(n: int, alpha: float) -> int:
    """Return K = ceil(alpha * n): the rank of the alpha-quantile among n sorted samples."""
    # The tolerance keeps float noise (0.1 * 30 = 3.0000000000000004) from adding an atom.
    return max(1, math.ceil(alpha * n - 1e-9))


def empirical_quantile(samples: object, alpha: float) -> float:
    """Return q_alpha = min{z | F(z) >= alpha} of the empirical distribution of samples."""
    alpha = check_alpha(alpha)
    z = np.sort(check_sample(samples))
    return float(z[tail_count(z.size, alpha) - 1])


def cvar(samples: object, alpha: float) -> float:
    """Return CVaR_alpha of the empirical distribution of samples, exactly (Eq. 1)."""
    alpha = check_alpha(alpha)
    z = np.sort(check_sample(samples))
    n = z.size
    k = tail_count(n, alpha)
    # Atoms 1..k-1 lie wholly below alpha; atom k covers the rest of the mass up to alpha.
    full = z[:k - 1].sum() / n
    boundary = (alpha - (k - 1) / n) * z[k - 1]
    return float((full + boundary) / alpha)


def cvar_rockafellar_uryasev(samples: object, alpha: float) -> float:
    """Return max_k k - E[(k - Z)^+] / alpha (Eq. 2), for cross-checking cvar().

    The objective is concave and piecewise linear in k with kinks at the samples, so its
    maximum is attained at one of them; evaluating every sample is exact.
    """
    alpha = check_alpha(alpha)
    z = check_sample(samples)
    k = z[:, None]
    objective = z - np.maximum(k - z[None, :], 0.0).mean(axis=1) / alpha
    return float(objective.max())
