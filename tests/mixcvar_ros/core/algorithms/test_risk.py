"""Empirical quantile and CVaR (Eq. 1) against hand-computed values and Eq. 2."""

import numpy as np
import pytest

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.risk import cvar, cvar_rockafellar_uryasev, empirical_quantile


def test_quantile_is_min_z_with_cdf_at_least_alpha():
    z = [5.0, 1.0, 4.0, 2.0, 3.0]          # F jumps by 0.2 at 1, 2, 3, 4, 5
    assert empirical_quantile(z, 0.2) == 1.0
    assert empirical_quantile(z, 0.21) == 2.0
    assert empirical_quantile(z, 0.4) == 2.0
    assert empirical_quantile(z, 1.0) == 5.0


def test_cvar_hand_computed_with_fractional_boundary_atom():
    z = [1.0, 2.0, 3.0, 4.0]                # mass 0.25 each
    # alpha = 0.25: exactly the lowest atom.
    assert cvar(z, 0.25) == pytest.approx(1.0)
    # alpha = 0.3: all of atom 1 (0.25) and 0.05 of atom 2 -> (0.25*1 + 0.05*2) / 0.3.
    assert cvar(z, 0.3) == pytest.approx((0.25 + 0.1) / 0.3)
    # alpha = 0.1 lies inside the first atom.
    assert cvar(z, 0.1) == pytest.approx(1.0)
    assert cvar(z, 0.5) == pytest.approx(1.5)


def test_cvar_ties_and_alpha_one_is_the_mean():
    z = [2.0, 2.0, 2.0, 7.0, 9.0]
    assert cvar(z, 0.5) == pytest.approx(2.0)
    assert cvar(z, 0.7) == pytest.approx((0.6 * 2.0 + 0.1 * 7.0) / 0.7)
    assert cvar(z, 1.0) == pytest.approx(np.mean(z))


def test_float_noise_does_not_add_an_atom():
    z = np.arange(30.0)                     # 0.1 * 30 = 3.0000000000000004 in floating point
    assert empirical_quantile(z, 0.1) == 2.0
    assert cvar(z, 0.1) == pytest.approx(1.0)


@pytest.mark.parametrize('seed', range(20))
def test_cvar_matches_rockafellar_uryasev_on_random_samples(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 200))
    z = rng.normal(size=n) * rng.uniform(0.1, 50)
    if seed % 3 == 0:
        z = np.round(z)                     # many ties
    alpha = float(rng.uniform(0.01, 1.0))
    assert cvar(z, alpha) == pytest.approx(cvar_rockafellar_uryasev(z, alpha), abs=1e-9)
    # Eq. 2's maximiser is q_alpha.
    q = empirical_quantile(z, alpha)
    assert q - np.maximum(q - z, 0).mean() / alpha == pytest.approx(cvar(z, alpha), abs=1e-9)


@pytest.mark.parametrize('alpha', [0.0, -0.1, 1.5, float('nan'), 'x'])
def test_bad_alpha_is_refused_by_name(alpha):
    with pytest.raises(CoreInputError, match='alpha'):
        cvar([1.0, 2.0], alpha)


@pytest.mark.parametrize('samples, fragment', [([], 'empty'), ([1.0, np.nan], 'NaN'),
                                               ([[1.0, 2.0]], '1-D')])
def test_bad_samples_are_refused(samples, fragment):
    with pytest.raises(CoreInputError, match=fragment):
        empirical_quantile(samples, 0.5)
