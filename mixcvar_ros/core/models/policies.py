"""Policies trained by the episodic policy-gradient learners.

Plain policies (CVaR-PG, REINFORCE) and the paper's mixture policies (Eq. 9):

    pi(a|s) = w(s) pi_adj(a|s) + (1 - w(s)) pi_neutral(a|s)

pi_adj and w are trained by CVaR-PG; pi_neutral is frozen inside every CVaR-PG step (its
parameters are excluded from `trainable_parameters()` and have requires_grad off) and is
replaced from outside: precomputed for the maze, IQL's actor elsewhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.models.networks import (ArchModule, CategoricalActor, GaussianActor,
                                              LOG_STD_MAX, LOG_STD_MIN, arch_activation,
                                              gaussian_log_prob, trunk)


def mixture_log_prob(w_logit: torch.Tensor, log_p_adj: torch.Tensor,
                     log_p_neutral: torch.Tensor) -> torch.Tensor:
    """Return log(w p_adj + (1 - w) p_neutral) with w = sigmoid(w_logit), stably."""
    return torch.logaddexp(F.logsigmoid(w_logit) + log_p_adj,
                           F.logsigmoid(-w_logit) + log_p_neutral)


class MixtureParts(NamedTuple):
    """A mixture policy's two components at (s, a): what log pi and its diagnostics need."""

    w_logit: torch.Tensor          # (B,) logit of w(s)
    log_adj: torch.Tensor          # (B,) log pi_adj(a|s)
    log_neutral: torch.Tensor      # (B,) log pi_neutral(a|s)
    entropy_adj: torch.Tensor      # (B,) entropy of pi_adj(.|s)
    entropy_neutral: torch.Tensor  # (B,) entropy of pi_neutral(.|s)

    def log_prob(self) -> torch.Tensor:
        """Return log pi(a|s) of the mixture, shape (B,)."""
        return mixture_log_prob(self.w_logit, self.log_adj, self.log_neutral)

    def stats(self) -> dict[str, float]:
        """Return w(s) min / max, pi_adj's share of the actions and both entropies (means).

        The share is the posterior probability that pi_adj drew each action,
        w p_adj / (w p_adj + (1 - w) p_neutral), averaged: the expected fraction of the
        batch's actions that pi_adj drew, given the actions.
        """
        with torch.no_grad():
            w = torch.sigmoid(self.w_logit)
            share = torch.exp(F.logsigmoid(self.w_logit) + self.log_adj - self.log_prob())
            values = torch.stack([w.min(), w.max(), share.mean(), self.entropy_adj.mean(),
                                  self.entropy_neutral.mean()]).double().tolist()
        return dict(zip(('w_min', 'w_max', 'adj_share', 'entropy_adj', 'entropy_neutral'),
                        values))


def categorical_entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """Return -sum_a p log p over the last axis."""
    return -(log_probs.exp() * log_probs).sum(-1)


def gaussian_entropy(log_std: torch.Tensor, rows: int) -> torch.Tensor:
    """Return a diagonal Gaussian's entropy, sum(log std) + d/2 log(2 pi e), per row."""
    value = log_std.sum() + 0.5 * log_std.numel() * (1.0 + np.log(2.0 * np.pi))
    return value.expand(rows)


class Policy(ArchModule):
    """Interface of a policy that the episodic learners train."""

    discrete: bool = True   # categorical actions (long tensors) vs continuous (float tensors)
    tabular: bool = False   # observations are state indices rather than feature vectors

    def obs_tensor(self, obs: object) -> torch.Tensor:
        """Convert a batch of observations into this policy's input tensor."""
        if self.tabular:
            return torch.as_tensor(np.asarray(obs), dtype=torch.long).reshape(-1)
        return torch.as_tensor(np.asarray(obs, dtype=np.float32))

    def action_tensor(self, actions: object) -> torch.Tensor:
        """Convert a batch of actions into the tensor log_prob expects."""
        if self.discrete:
            return torch.as_tensor(np.asarray(actions), dtype=torch.long).reshape(-1)
        return torch.as_tensor(np.asarray(actions, dtype=np.float32))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s) per row, shape (B,)."""
        raise NotImplementedError

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per row of obs."""
        raise NotImplementedError

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the deterministic action per row (see each class for its rule)."""
        raise NotImplementedError

    def act(self, obs: torch.Tensor, deterministic: bool = False,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Return mode(obs) when deterministic, else a sample (SB3's `deterministic=`)."""
        return self.mode(obs) if deterministic else self.sample(obs, generator)

    def mixture_weight(self, obs: torch.Tensor) -> torch.Tensor | None:
        """Return w(s) per row for mixture policies, None for plain ones."""
        return None

    def mixture_parts(self, obs: torch.Tensor, actions: torch.Tensor) -> MixtureParts | None:
        """Return the two components at (s, a) for mixture policies, None for plain ones."""
        return None

    def component_distribution(self, obs: torch.Tensor, which: str
                               ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Return one mixture component at obs: (log-probs, None) or (mean, log-std)."""
        raise CoreInputError(f'{type(self).__name__} is not a mixture: no component {which!r}')

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Return the parameters the policy-gradient step updates."""
        return [p for p in self.parameters() if p.requires_grad]

    def trained_log_std(self) -> nn.Parameter | None:
        """Return the log-std parameter CVaR-PG trains (pi_adj's in a mixture); None if none."""
        return None


class ComponentPolicy(Policy):
    """One component of a mixture policy acting alone ('adjustable' or 'neutral'): evaluation."""

    def __init__(self, mixture: Policy, which: str):
        super().__init__()
        if which not in ('adjustable', 'neutral'):
            raise CoreInputError(f'component must be adjustable or neutral, got {which!r}')
        self.mixture, self.which = mixture, which
        self.discrete, self.tabular = mixture.discrete, mixture.tabular
        self.arch = {'component': which, **mixture.arch}

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per row from the component."""
        first, log_std = self.mixture.component_distribution(obs, self.which)
        if log_std is None:
            return torch.multinomial(first.exp(), 1, generator=generator).squeeze(-1)
        return first + torch.randn(first.shape, generator=generator,
                                   dtype=first.dtype) * log_std.exp()

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the component's most probable action (a Gaussian's mean) per row."""
        first, log_std = self.mixture.component_distribution(obs, self.which)
        return first.argmax(-1) if log_std is None else first


# --- tabular (maze) -------------------------------------------------------------------------

class TabularSoftmaxPolicy(Policy):
    """pi(a|s) = softmax(theta[s]): the appendix's one-hot-feature softmax policy."""

    tabular = True

    def __init__(self, n_states: int, n_actions: int):
        super().__init__()
        self.arch = {'n_states': n_states, 'n_actions': n_actions}
        self.theta = nn.Parameter(torch.zeros(n_states, n_actions, dtype=torch.float64))

    def log_probs(self, states: torch.Tensor) -> torch.Tensor:
        """Return log pi(.|s), shape (B, n_actions)."""
        return F.log_softmax(self.theta[states.long()], dim=-1)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.log_probs(obs).gather(-1, actions.long().view(-1, 1)).squeeze(-1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per state."""
        return torch.multinomial(self.log_probs(obs).exp(), 1, generator=generator).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the most probable action per state."""
        return self.log_probs(obs).argmax(-1)


class TabularMixturePolicy(Policy):
    """w(s) softmax(theta1[s]) + (1 - w(s)) pi_neutral[s], with w(s) = sigmoid(theta2[s]).

    The appendix writes the weight as sigmoid(zeta(s, a) . theta2), a weight per (s, a). That
    does not give a normalised policy (the weights differ across actions of one state), so, as
    in Eq. 9, we use one weight per state: w(s) = sigmoid(theta2[s]). The appendix's closed-form
    gradients hold with zeta(s, a) . theta2 replaced by theta2[s].
    """

    tabular = True

    def __init__(self, n_states: int, n_actions: int, neutral_probs: np.ndarray | None = None,
                 init_w_logit: float = 0.0):
        super().__init__()
        self.arch = {'n_states': n_states, 'n_actions': n_actions}
        self.theta1 = nn.Parameter(torch.zeros(n_states, n_actions, dtype=torch.float64))
        self.theta2 = nn.Parameter(torch.full((n_states,), float(init_w_logit),
                                              dtype=torch.float64))
        uniform = np.full((n_states, n_actions), 1.0 / n_actions)
        self.register_buffer('neutral_probs', torch.zeros(n_states, n_actions,
                                                          dtype=torch.float64))
        self.set_neutral(uniform if neutral_probs is None else neutral_probs)

    def set_neutral(self, probs: np.ndarray) -> None:
        """Install a (n_states, n_actions) table of risk-neutral action probabilities."""
        table = torch.as_tensor(np.asarray(probs), dtype=torch.float64)
        if tuple(table.shape) != tuple(self.neutral_probs.shape):
            raise CoreInputError(f'neutral_probs has shape {tuple(table.shape)}, expected '
                                 f'{tuple(self.neutral_probs.shape)}')
        if not torch.all(torch.isfinite(table)) or torch.any(table < 0) or not torch.allclose(
                table.sum(-1), torch.ones(table.shape[0], dtype=torch.float64), atol=1e-6):
            raise CoreInputError('neutral_probs rows must be finite, non-negative, sum to 1')
        self.neutral_probs.copy_(table)

    def probs(self, states: torch.Tensor) -> torch.Tensor:
        """Return pi(.|s), shape (B, n_actions)."""
        s = states.long()
        w = torch.sigmoid(self.theta2[s]).unsqueeze(-1)
        return w * F.softmax(self.theta1[s], dim=-1) + (1.0 - w) * self.neutral_probs[s]

    def mixture_parts(self, obs: torch.Tensor, actions: torch.Tensor) -> MixtureParts:
        """Return the two components at (s, a)."""
        s = obs.long()
        a = actions.long().view(-1, 1)
        log_adj_all = F.log_softmax(self.theta1[s], dim=-1)
        neutral = self.neutral_probs[s]
        log_neutral_all = torch.log(neutral)
        return MixtureParts(
            self.theta2[s], log_adj_all.gather(-1, a).squeeze(-1),
            log_neutral_all.gather(-1, a).squeeze(-1), categorical_entropy(log_adj_all),
            -(neutral * torch.where(neutral > 0, log_neutral_all, 0.0)).sum(-1))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.mixture_parts(obs, actions).log_prob()

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per state."""
        return torch.multinomial(self.probs(obs), 1, generator=generator).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the action the mixture makes most probable per state."""
        return self.probs(obs).argmax(-1)

    def mixture_weight(self, obs: torch.Tensor) -> torch.Tensor:
        """Return w(s), shape (B,)."""
        return torch.sigmoid(self.theta2[obs.long()])

    def component_distribution(self, obs: torch.Tensor, which: str
                               ) -> tuple[torch.Tensor, None]:
        """Return log pi_adj(.|s) or log pi_neutral(.|s), (B, n_actions)."""
        s = obs.long()
        if which == 'adjustable':
            return F.log_softmax(self.theta1[s], dim=-1), None
        return torch.log(self.neutral_probs[s]), None


# --- function approximation -----------------------------------------------------------------

class TwoHeadNet(nn.Module):
    """A shared trunk with two linear heads: the adjustable policy's output and w's logit."""

    def __init__(self, obs_dim: int, hidden: Sequence[int], out_dim: int,
                 activation: str = 'relu'):
        super().__init__()
        self.trunk, last = trunk(obs_dim, hidden, activation)
        self.policy_head = nn.Linear(last, out_dim)
        self.weight_head = nn.Linear(last, 1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (policy head output, w logit of shape (B,))."""
        features = self.trunk(obs)
        return self.policy_head(features), self.weight_head(features).squeeze(-1)


class CategoricalMLPPolicy(Policy):
    """A categorical MLP policy (CVaR-PG and REINFORCE on discrete actions)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.actor = CategoricalActor(obs_dim, n_actions, hidden, activation)
        self.arch = self.actor.arch

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.actor.log_prob(obs, actions)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per row."""
        probs = self.actor.log_probs(obs).exp()
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the most probable action per row."""
        return self.actor.log_probs(obs).argmax(-1)


class CategoricalMixturePolicy(Policy):
    """MIX on discrete actions: pi_adj and w are two heads of one net; pi_neutral is separate."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (128, 128),
                 activation: str = 'relu'):
        super().__init__()
        self.arch = {'obs_dim': obs_dim, 'n_actions': n_actions, 'hidden': list(hidden),
                     **arch_activation(activation)}
        self.adjustable = TwoHeadNet(obs_dim, hidden, n_actions, activation)
        self.neutral = CategoricalActor(obs_dim, n_actions, hidden, activation)
        self.neutral.requires_grad_(False)

    def _log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        logits, w_logit = self.adjustable(obs)
        return mixture_log_prob(w_logit.unsqueeze(-1), F.log_softmax(logits, dim=-1),
                                self.neutral.log_probs(obs))

    def mixture_parts(self, obs: torch.Tensor, actions: torch.Tensor) -> MixtureParts:
        """Return the two components at (s, a)."""
        logits, w_logit = self.adjustable(obs)
        log_adj, log_neutral = F.log_softmax(logits, dim=-1), self.neutral.log_probs(obs)
        a = actions.long().view(-1, 1)
        return MixtureParts(w_logit, log_adj.gather(-1, a).squeeze(-1),
                            log_neutral.gather(-1, a).squeeze(-1), categorical_entropy(log_adj),
                            categorical_entropy(log_neutral))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.mixture_parts(obs, actions).log_prob()

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one action per row from the mixed categorical distribution."""
        return torch.multinomial(self._log_probs(obs).exp(), 1, generator=generator).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the action the mixture makes most probable per row."""
        return self._log_probs(obs).argmax(-1)

    def mixture_weight(self, obs: torch.Tensor) -> torch.Tensor:
        """Return w(s), shape (B,)."""
        return torch.sigmoid(self.adjustable(obs)[1])

    def component_distribution(self, obs: torch.Tensor, which: str
                               ) -> tuple[torch.Tensor, None]:
        """Return log pi_adj(.|s) or log pi_neutral(.|s), (B, n_actions)."""
        if which == 'adjustable':
            return F.log_softmax(self.adjustable(obs)[0], dim=-1), None
        return self.neutral.log_probs(obs), None


class GaussianMLPPolicy(Policy):
    """A Gaussian MLP policy (tanh mean, state-independent log-std) for CVaR-PG and REINFORCE."""

    discrete = False

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128),
                 action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None, init_log_std: float = 0.0,
                 activation: str = 'relu'):
        super().__init__()
        self.actor = GaussianActor(obs_dim, act_dim, hidden, action_low, action_high,
                                   init_log_std, activation)
        self.arch = self.actor.arch

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.actor.log_prob(obs, actions)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one (unclipped) action per row."""
        mean = self.actor.mean(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + noise * self.actor.clamped_log_std().exp()

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the Gaussian's mean per row (unclipped)."""
        return self.actor.mean(obs)

    def trained_log_std(self) -> nn.Parameter:
        """Return the policy's state-independent log-std."""
        return self.actor.log_std


class GaussianMixturePolicy(Policy):
    """MIX on continuous actions: a mixture of two diagonal Gaussians.

    pi_adj's mean (tanh, mapped onto the action box) and w's logit are two heads of one net,
    pi_adj's log-std is a state-independent parameter; pi_neutral is a separate GaussianActor.
    The log-density is the log-sum-exp of the weighted component log-densities; sampling picks
    pi_adj with probability w(s), else pi_neutral, then samples that component.
    """

    discrete = False

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (128, 128),
                 action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None, init_log_std: float = 0.0,
                 activation: str = 'relu'):
        super().__init__()
        self.neutral = GaussianActor(obs_dim, act_dim, hidden, action_low, action_high,
                                     init_log_std, activation)
        self.neutral.requires_grad_(False)
        self.arch = dict(self.neutral.arch)
        self.adjustable = TwoHeadNet(obs_dim, hidden, act_dim, activation)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def _adjustable(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw_mean, w_logit = self.adjustable(obs)
        mean = torch.tanh(raw_mean) * self.neutral.action_scale + self.neutral.action_bias
        return mean, w_logit

    def mixture_parts(self, obs: torch.Tensor, actions: torch.Tensor) -> MixtureParts:
        """Return the two components at (s, a)."""
        mean, w_logit = self._adjustable(obs)
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        rows = len(w_logit)
        return MixtureParts(w_logit, gaussian_log_prob(mean, log_std, actions),
                            self.neutral.log_prob(obs, actions), gaussian_entropy(log_std, rows),
                            gaussian_entropy(self.neutral.clamped_log_std(), rows))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s) of the two-component mixture, shape (B,)."""
        return self.mixture_parts(obs, actions).log_prob()

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Pick a component per row with probability w(s), then sample it (unclipped)."""
        mean, w_logit = self._adjustable(obs)
        pick_adj = torch.rand(w_logit.shape, generator=generator,
                              dtype=mean.dtype) < torch.sigmoid(w_logit)
        # pi_neutral's net only on the rows that drew it; integer indices, as boolean-mask
        # indexing costs several times more at these sizes.
        neutral = (~pick_adj).nonzero().squeeze(-1)
        if len(neutral):
            mean = mean.index_copy(0, neutral, self.neutral.mean(obs.index_select(0, neutral)))
        log_std = torch.where(pick_adj.unsqueeze(-1),
                              self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX),
                              self.neutral.clamped_log_std())
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + noise * log_std.exp()

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the mean of the heavier component per row: pi_adj's where w(s) >= 0.5.

        A mixture of two Gaussians has no closed-form mode; the heavier component's mean is
        its mode when the components lie apart, and a point of high density otherwise.
        """
        mean, w_logit = self._adjustable(obs)
        return torch.where((w_logit >= 0).unsqueeze(-1), mean, self.neutral.mean(obs))

    def trained_log_std(self) -> nn.Parameter:
        """Return pi_adj's log-std (pi_neutral's is IQL's to train)."""
        return self.log_std

    def mixture_weight(self, obs: torch.Tensor) -> torch.Tensor:
        """Return w(s), shape (B,)."""
        return torch.sigmoid(self.adjustable(obs)[1])

    def component_distribution(self, obs: torch.Tensor, which: str
                               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return pi_adj's or pi_neutral's (mean, log-std) at obs."""
        if which == 'adjustable':
            return (self._adjustable(obs)[0], self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX))
        return self.neutral.mean(obs), self.neutral.clamped_log_std()
