"""The CVaR policy-gradient estimator (paper Eq. 5, Tamar et al. 2015) as a surrogate loss.

    grad CVaR_alpha ~= 1/(alpha N) sum_i 1{R_i <= q_alpha} (R_i - q_alpha) g_i,
    g_i = sum_t grad log pi(a_it | s_it)

The surrogate is -sum_i c_i * logp_i with the coefficients c_i held constant, so autograd of the
surrogate is exactly minus the estimator. When every tail return equals q_alpha (a flat lower
tail), all c_i are zero and so is the gradient: the vanishing-gradient case of Sec. 3.1.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.risk import check_alpha, check_sample, cvar, empirical_quantile


class CVaRPGSurrogate(NamedTuple):
    """A CVaR-PG surrogate loss over a batch and the diagnostics the paper plots."""

    loss: torch.Tensor          # scalar; loss.backward() gives minus the Eq. 5 estimator
    coefficients: np.ndarray    # c_i per episode (zero outside the tail)
    q_alpha: float              # empirical alpha-quantile of the batch returns (the baseline)
    n_tail: int                 # episodes with R_i <= q_alpha
    n_contributing: int         # tail episodes with a non-zero coefficient (R_i < q_alpha)
    cvar: float                 # empirical CVaR_alpha of the batch returns


def cvar_pg_coefficients(returns: np.ndarray, alpha: float) -> tuple[np.ndarray, float]:
    """Return (c, baseline) with c_i = 1{R_i <= q} (R_i - q) / (alpha N).

    At alpha = 1 every episode is in the tail and q enters only as a baseline (E[grad log p] = 0),
    so we use the batch mean there: CVaR-PG at alpha = 1 is REINFORCE with the mean as baseline.
    For alpha < 1, q_alpha is part of the estimator (it comes from differentiating the quantile),
    not a free baseline, and is kept.
    """
    n = returns.size
    if alpha == 1.0:
        baseline = float(returns.mean())
        return (returns - baseline) / n, baseline
    q = empirical_quantile(returns, alpha)
    in_tail = returns <= q
    return np.where(in_tail, returns - q, 0.0) / (alpha * n), q


def cvar_pg_surrogate(returns: object, log_prob_sums: torch.Tensor,
                      alpha: float) -> CVaRPGSurrogate:
    """Build the CVaR-PG surrogate for N episodes.

    returns: the N episode returns R(tau_i) (array-like of finite floats).
    log_prob_sums: tensor (N,), sum over t of log pi(a_it | s_it), differentiable in the policy.
    alpha: CVaR level in (0, 1].
    """
    alpha = check_alpha(alpha)
    r = check_sample(returns, 'returns')
    if not isinstance(log_prob_sums, torch.Tensor):
        raise CoreInputError(f'log_prob_sums must be a torch.Tensor, got {type(log_prob_sums)}')
    if tuple(log_prob_sums.shape) != (r.size,):
        raise CoreInputError(f'log_prob_sums has shape {tuple(log_prob_sums.shape)}, '
                             f'expected ({r.size},) to match returns')
    c, q = cvar_pg_coefficients(r, alpha)
    coefficients = torch.as_tensor(c, dtype=log_prob_sums.dtype, device=log_prob_sums.device)
    loss = -(coefficients * log_prob_sums).sum()
    return CVaRPGSurrogate(
        loss=loss,
        coefficients=c,
        q_alpha=q,
        n_tail=int(np.count_nonzero(r <= q)) if alpha < 1.0 else r.size,
        n_contributing=int(np.count_nonzero(c)),
        cvar=cvar(r, alpha),
    )
