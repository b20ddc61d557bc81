"""Quantile critics for DRL-mkv and DRL-lim: fixed-level QR outputs, kept sorted.

A critic outputs N quantile values theta_1..theta_N of Z at the levels tau_i = (2i - 1)/(2N)
(QR-DQN). The paper fights quantile crossing by sorting the outputs in the forward pass (Yue
et al. 2020); the sort is a permutation, so gradients flow to every output. The risk
functionals read the sorted values: CVaR_alpha is the mean of the lowest floor(alpha N),
VaR_alpha the ceil(alpha N)-th, and W(k) = mean_i -(k - theta_i)^+ is DRL-lim's objective.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.models.networks import ArchModule, mlp

# Slack for alpha * N landing a rounding error off an integer (0.29 * 100 = 28.999...).
_COUNT_SLACK = 1e-9


def quantile_levels(n: int) -> torch.Tensor:
    """Return the QR-DQN levels tau_i = (2i - 1) / (2n), i = 1..n, as float32 (n,)."""
    if int(n) < 1:
        raise CoreInputError(f'n (the number of quantiles) must be >= 1, got {n}')
    n = int(n)
    return (2.0 * torch.arange(1, n + 1, dtype=torch.float32) - 1.0) / (2.0 * n)


class _Workspace(threading.local):
    """Per-thread (B, N, N') scratch tensors of the loss, kept between calls, per device."""

    def __init__(self) -> None:
        self.buffers: dict[tuple, tuple[torch.Tensor, ...]] = {}

    def get(self, shape: tuple[int, int, int], dtype: torch.dtype,
            device: torch.device) -> tuple[torch.Tensor, ...]:
        """Return three scratch tensors of the shape, dtype and device, reusing earlier ones."""
        key = (shape, dtype, device)
        if key not in self.buffers:
            if len(self.buffers) >= _WORKSPACE_SHAPES:
                self.buffers.clear()
            self.buffers[key] = tuple(torch.empty(shape, dtype=dtype, device=device)
                                      for _ in range(3))
        return self.buffers[key]


# A fresh 6.5 MB tensor per step (B 256, N 80) can cost more in page faults than the
# arithmetic: the loss writes into scratch kept per thread, for at most this many shapes.
_WORKSPACE_SHAPES = 4
_WORKSPACE = _Workspace()


class _QuantileHuber(torch.autograd.Function):
    """The quantile Huber loss with its gradient in pred formed in the same pass."""

    @staticmethod
    def forward(ctx, pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                kappa: float) -> torch.Tensor:
        """Return the loss; save d loss / d pred for backward."""
        # With c = clamp(u, -kappa, kappa): H(u) = c (u - c/2) and H'(u) = c. The weight is
        # tau + (1 - 2 tau) 1[u < 0], so each sum over j splits into one over all pairs and
        # one over min(u, 0), whose clamp is min(c, 0): no masks, only in-place passes.
        u, c, huber = _WORKSPACE.get((pred.shape[0], pred.shape[1], target.shape[1]),
                                     pred.dtype, pred.device)
        torch.sub(target.unsqueeze(-2), pred.unsqueeze(-1), out=u)
        torch.clamp(u, -kappa, kappa, out=c)
        c_all = c.sum(-1)
        h_all = torch.sub(u, c, alpha=0.5, out=huber).mul_(c).sum(-1)
        c_neg = c.clamp_(max=0.0).sum(-1)
        h_neg = u.clamp_(max=0.0).sub_(c, alpha=0.5).mul_(c).sum(-1)
        tau = taus.to(pred.dtype).view(1, -1)
        count = u.numel()
        ctx.save_for_backward(-(tau * c_all + (1.0 - 2.0 * tau) * c_neg) / count)
        return (tau * h_all + (1.0 - 2.0 * tau) * h_neg).sum() / count

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        """Return the saved gradient in pred; target, taus and kappa get none."""
        grad, = ctx.saved_tensors
        return grad_out * grad, None, None, None


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                        kappa: float = 1.0) -> torch.Tensor:
    """Return the quantile Huber loss of predicted quantiles against target samples.

    With u_ij = target_j - pred_i, the loss is the mean over the batch and all (i, j) pairs of
    |tau_i - 1[u_ij < 0]| * H(u_ij), H(u) = u^2 / 2 for |u| <= kappa, else kappa (|u| - kappa/2).
    This is SB3-contrib's convention; the QR-DQN paper sums over i (and divides by kappa), which
    differs by the constant factor N (N / kappa). pred is (B, N), target (B, N'), taus (N,);
    the target is held constant (no gradient flows into it).
    """
    if pred.dim() != 2 or target.dim() != 2 or pred.shape[0] != target.shape[0]:
        raise CoreInputError(f'pred and target must be (B, N) and (B, N\'), got '
                             f'{tuple(pred.shape)} and {tuple(target.shape)}')
    if taus.shape != (pred.shape[1],):
        raise CoreInputError(f'taus must be ({pred.shape[1]},), got {tuple(taus.shape)}')
    if not kappa > 0:
        raise CoreInputError(f'kappa must be > 0, got {kappa}')
    return _QuantileHuber.apply(pred, target.detach(), taus, float(kappa))


def tail_count(n: int, alpha: float) -> int:
    """Return floor(alpha n), at least 1: how many lowest quantiles CVaR_alpha averages."""
    return max(1, math.floor(alpha * n + _COUNT_SLACK))


def _check_alpha(alpha: float) -> None:
    """Raise CoreInputError unless 0 < alpha <= 1."""
    if not (0.0 < alpha <= 1.0):
        raise CoreInputError(f'alpha must be in (0, 1], got {alpha}')


def cvar_from_quantiles(theta_sorted: torch.Tensor, alpha: float) -> torch.Tensor:
    """Return CVaR_alpha: the mean of the lowest floor(alpha N) (>= 1) sorted quantiles."""
    _check_alpha(alpha)
    return theta_sorted[..., :tail_count(theta_sorted.shape[-1], alpha)].mean(-1)


def cvar_unsorted(theta: torch.Tensor, alpha: float) -> torch.Tensor:
    """Return cvar_from_quantiles of theta sorted, by a partial sort (topk) of the tail only."""
    _check_alpha(alpha)
    count = tail_count(theta.shape[-1], alpha)
    if count == theta.shape[-1]:
        return theta.mean(-1)
    return torch.topk(theta, count, dim=-1, largest=False, sorted=False).values.mean(-1)


def var_from_quantiles(theta_sorted: torch.Tensor, alpha: float) -> torch.Tensor:
    """Return VaR_alpha: the ceil(alpha N)-th (1-based) sorted quantile."""
    _check_alpha(alpha)
    index = max(1, math.ceil(alpha * theta_sorted.shape[-1] - _COUNT_SLACK)) - 1
    return theta_sorted[..., index]


def w_value(theta_sorted: torch.Tensor, k: torch.Tensor | float) -> torch.Tensor:
    """Return W(k) = mean_i -(k - theta_i)^+, k broadcast over the quantile axis.

    k has the shape of theta_sorted without its last axis (or broadcasts to it), e.g. for
    theta (B, n_actions, N) pass k as (B, 1) to score every action at its state's k.
    """
    k = torch.as_tensor(k, dtype=theta_sorted.dtype, device=theta_sorted.device)
    return -(k.unsqueeze(-1) - theta_sorted).clamp(min=0.0).mean(-1)


class DiscreteQuantileNet(ArchModule):
    """Z(s, .) = sort(MLP(s)) with N sorted quantiles for each of n_actions actions."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128),
                 n_quantiles: int = 80):
        super().__init__()
        self.arch = {'obs_dim': int(obs_dim), 'n_actions': int(n_actions),
                     'hidden': [int(h) for h in hidden], 'n_quantiles': int(n_quantiles)}
        self.net = mlp(obs_dim, hidden, n_actions * n_quantiles)

    def unsorted(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the raw outputs, (B, n_actions, N), before the sort."""
        return self.net(obs).view(obs.shape[0], self.arch['n_actions'], self.arch['n_quantiles'])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the quantiles of every action, (B, n_actions, N), sorted along N."""
        return torch.sort(self.unsorted(obs), dim=-1).values


class ContinuousQuantileNet(ArchModule):
    """Z(s, a) = sort(MLP([s, a])) with N sorted quantiles."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128),
                 n_quantiles: int = 80):
        super().__init__()
        self.arch = {'obs_dim': int(obs_dim), 'act_dim': int(act_dim),
                     'hidden': [int(h) for h in hidden], 'n_quantiles': int(n_quantiles)}
        self.net = mlp(obs_dim + act_dim, hidden, n_quantiles)

    def unsorted(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return the raw outputs, (B, N), before the sort."""
        return self.net(torch.cat([obs, actions], dim=-1))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return the quantiles of Z(s, a), (B, N), sorted along N."""
        return torch.sort(self.unsorted(obs, actions), dim=-1).values
