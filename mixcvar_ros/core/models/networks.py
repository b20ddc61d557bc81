"""Small torch modules shared by the policies, the REINFORCE baseline and IQL.

Sizes follow the appendix: 2 hidden layers with ReLU (128 units for LunarLander and
InvertedPendulum, 256 for HalfCheetah and Ant; 32 with Tanh for the Driving Game). Every module
records the constructor arguments that define it in `self.arch`, which checkpoints store and
check on load (`activation` only when it is not ReLU, so older checkpoints still load).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


ACTIVATIONS = {'relu': nn.ReLU, 'tanh': nn.Tanh}


def check_activation(activation: str) -> str:
    """Return ``activation`` if it is one of ACTIVATIONS, else raise ValueError."""
    if activation not in ACTIVATIONS:
        raise ValueError(f'activation must be one of {tuple(ACTIVATIONS)}, got {activation!r}')
    return activation


def arch_activation(activation: str) -> dict:
    """Return the arch entry of an activation: none for ReLU (the layout of older files)."""
    return {} if check_activation(activation) == 'relu' else {'activation': activation}


def trunk(in_dim: int, hidden: Sequence[int],
          activation: str = 'relu') -> tuple[nn.Sequential, int]:
    """Return Linear-activation layers of the given sizes (no output layer) and their width."""
    layers: list[nn.Module] = []
    last = in_dim
    for size in hidden:
        layers += [nn.Linear(last, size), ACTIVATIONS[check_activation(activation)]()]
        last = size
    return nn.Sequential(*layers), last


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int,
        activation: str = 'relu') -> nn.Sequential:
    """Return Linear-activation layers of the given hidden sizes, then a Linear to out_dim."""
    body, last = trunk(in_dim, hidden, activation)
    return nn.Sequential(*body, nn.Linear(last, out_dim))


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor,
                      actions: torch.Tensor) -> torch.Tensor:
    """Return the log-density of a diagonal Gaussian, summed over the last (action) axis."""
    std = log_std.exp()
    z = (actions - mean) / std
    return (-0.5 * z.pow(2) - log_std - 0.5 * torch.log(torch.tensor(2.0 * torch.pi))).sum(-1)


class ArchModule(nn.Module):
    """A module that remembers the constructor arguments fixing its parameter shapes."""

    arch: dict

    def architecture(self) -> dict:
        """Return class name and shape-defining arguments (stored in checkpoints)."""
        return {'class': type(self).__name__, **self.arch}


class CategoricalActor(ArchModule):
    """pi(a|s) = softmax(MLP(s)): IQL's discrete actor and the categorical pi_neutral."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.arch = {'obs_dim': obs_dim, 'n_actions': n_actions, 'hidden': list(hidden),
                     **arch_activation(activation)}
        self.net = mlp(obs_dim, hidden, n_actions, activation)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """Return log pi(.|s) for every action, shape (B, n_actions)."""
        return F.log_softmax(self.net(obs), dim=-1)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.log_probs(obs).gather(-1, actions.long().view(-1, 1)).squeeze(-1)


class GaussianActor(ArchModule):
    """N(tanh(MLP(s)) * scale + bias, exp(log_std)): IQL's continuous actor and pi_neutral.

    The mean is squashed by tanh and mapped onto the action box; the log-std is a
    state-independent parameter, as the appendix describes.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128),
                 action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None, init_log_std: float = 0.0,
                 activation: str = 'relu'):
        super().__init__()
        low = torch.as_tensor(action_low if action_low is not None else [-1.0] * act_dim,
                              dtype=torch.float32)
        high = torch.as_tensor(action_high if action_high is not None else [1.0] * act_dim,
                               dtype=torch.float32)
        self.arch = {'obs_dim': obs_dim, 'act_dim': act_dim, 'hidden': list(hidden),
                     'action_low': low.tolist(), 'action_high': high.tolist(),
                     **arch_activation(activation)}
        self.net = mlp(obs_dim, hidden, act_dim, activation)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.register_buffer('action_scale', (high - low) / 2.0)
        self.register_buffer('action_bias', (high + low) / 2.0)

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the mean action, inside the action box."""
        return torch.tanh(self.net(obs)) * self.action_scale + self.action_bias

    def clamped_log_std(self) -> torch.Tensor:
        """Return the log-std, clamped to a sane range so densities stay finite."""
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return gaussian_log_prob(self.mean(obs), self.clamped_log_std(), actions)


class ValueNet(ArchModule):
    """V(s) = MLP(s): the REINFORCE baseline and IQL's value function."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.arch = {'obs_dim': obs_dim, 'hidden': list(hidden), **arch_activation(activation)}
        self.net = mlp(obs_dim, hidden, 1, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return V(s), shape (B,)."""
        return self.net(obs).squeeze(-1)


class TabularValue(ArchModule):
    """V(s) = v[s]: the maze's REINFORCE baseline (linear in one-hot state features)."""

    def __init__(self, n_states: int):
        super().__init__()
        self.arch = {'n_states': n_states}
        self.v = nn.Parameter(torch.zeros(n_states, dtype=torch.float64))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """Return V(s), shape (B,)."""
        return self.v[states.long()]


class DiscreteQNet(ArchModule):
    """Q(s, .) = MLP(s) with one output per action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.arch = {'obs_dim': obs_dim, 'n_actions': n_actions, 'hidden': list(hidden),
                     **arch_activation(activation)}
        self.net = mlp(obs_dim, hidden, n_actions, activation)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return Q(s, a), shape (B,)."""
        return self.net(obs).gather(-1, actions.long().view(-1, 1)).squeeze(-1)


class ContinuousQNet(ArchModule):
    """Q(s, a) = MLP([s, a])."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.arch = {'obs_dim': obs_dim, 'act_dim': act_dim, 'hidden': list(hidden),
                     **arch_activation(activation)}
        self.net = mlp(obs_dim + act_dim, hidden, 1, activation)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return Q(s, a), shape (B,)."""
        return self.net(torch.cat([obs, actions], dim=-1)).squeeze(-1)
