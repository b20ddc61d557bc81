"""Config checks: each rule's edges, and the error names the first wrong field."""

import math

import pytest

from mixcvar_ros.core.algorithms.drl import DRLConfig
from mixcvar_ros.core.algorithms.iql import IQLConfig
from mixcvar_ros.core.algorithms.sac import SACConfig
from mixcvar_ros.core.errors import CoreInputError


@pytest.mark.parametrize('config, field, value, message', [
    (IQLConfig, 'gamma', 0.0, r"gamma must be in \(0, 1\], got 0.0"),
    (IQLConfig, 'tau', 1.5, r"tau must be in \(0, 1\], got 1.5"),
    (IQLConfig, 'lr', math.inf, "lr must be finite and > 0, got inf"),
    (IQLConfig, 'beta', -1.0, "beta must be finite and > 0"),
    (IQLConfig, 'batch_size', 0, "batch_size must be an integer >= 1, got 0"),
    (SACConfig, 'batch_size', True, "batch_size must be an integer >= 1, got True"),
    (SACConfig, 'policy_frequency', 2.5, "policy_frequency must be an integer >= 1, got 2.5"),
    (SACConfig, 'alpha', math.nan, "alpha must be finite and >= 0, got nan"),
    (DRLConfig, 'eps_end', 1.01, r"eps_end must be in \[0, 1\], got 1.01"),
    (DRLConfig, 'n_quantiles', 'ten', "n_quantiles must be an integer >= 1, got 'ten'"),
])
def test_a_wrong_field_is_named_with_its_rule(config, field, value, message):
    with pytest.raises(CoreInputError, match=message):
        config(**{field: value})


@pytest.mark.parametrize('config, field, value', [
    (IQLConfig, 'gamma', 1.0), (IQLConfig, 'batch_size', 1), (SACConfig, 'alpha', 0.0),
    (DRLConfig, 'eps_end', 0.0), (DRLConfig, 'actor_lr', 0.0),
])
def test_the_edges_inside_a_rule_pass(config, field, value):
    assert getattr(config(**{field: value}), field) == value
