"""Implicit Q-Learning (Kostrikov et al. 2022; paper Eqs. 6-8) for the risk-neutral policy.

    L_Q  = E[(r + gamma (1 - done) V(s') - Q(s, a))^2]                      (Eq. 6)
    L_V  = E[|eta - 1{u < 0}| u^2],  u = Q_target(s, a) - V(s)              (Eq. 7)
    L_pi = -E[min(exp(beta (Q_target(s, a) - V(s))), 100) log pi(a|s)]     (Eq. 8)

Eq. 8 in the paper omits the minus sign (the weighted log-likelihood is maximised). As in the
reference implementations we use twin Q networks (their minimum is the target), a Polyak-averaged
target Q, and clip the exponentiated advantage at 100. The networks live on `device`
(core.algorithms.device); an update's transitions cross to it once, all together.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from mixcvar_ros.core.algorithms.device import CPU, batch_to
from mixcvar_ros.core.errors import (COUNT, CoreInputError, NonFiniteUpdateError, POSITIVE,
                                     require, UNIT_INTERVAL)
from mixcvar_ros.core.models.networks import (CategoricalActor, ContinuousQNet, DiscreteQNet,
                                              GaussianActor, ValueNet)
from mixcvar_ros.core.algorithms.optim import make_optimizer


class TransitionBatch(NamedTuple):
    """A minibatch of transitions as float32/long tensors."""

    obs: torch.Tensor        # (B, obs_dim)
    actions: torch.Tensor    # (B,) long for discrete, (B, act_dim) float for continuous
    rewards: torch.Tensor    # (B,)
    next_obs: torch.Tensor   # (B, obs_dim)
    terminals: torch.Tensor  # (B,) 1.0 where s' is terminal (no bootstrap), else 0.0

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], discrete: bool) -> TransitionBatch:
        """Build a batch from the arrays of core.data.episodes.episode_transitions (or a store)."""
        return cls(
            obs=torch.as_tensor(np.asarray(arrays['obs'], dtype=np.float32)),
            actions=(torch.as_tensor(np.asarray(arrays['actions']), dtype=torch.long).reshape(-1)
                     if discrete else torch.as_tensor(np.asarray(arrays['actions'],
                                                                 dtype=np.float32))),
            rewards=torch.as_tensor(np.asarray(arrays['rewards'], dtype=np.float32)),
            next_obs=torch.as_tensor(np.asarray(arrays['next_obs'], dtype=np.float32)),
            terminals=torch.as_tensor(np.asarray(arrays['terminals'], dtype=np.float32)),
        )


@dataclass
class IQLConfig:
    """IQL hyperparameters (appendix: C, eta, beta, learning rate per domain)."""

    gamma: float = 0.999                  # discount of the Q target
    expectile: float = 0.8                # eta of Eq. 7
    beta: float = 1.0                     # temperature of Eq. 8
    lr: float = 1e-4                      # learning rate of Q, V and the actor (Adam)
    hidden: tuple[int, ...] = (128, 128)  # hidden sizes of every network
    activation: str = 'relu'              # hidden activation of every network: relu | tanh
    batch_size: int = 256                 # minibatch size of one gradient step
    tau: float = 0.005                    # Polyak rate of the target Q
    exp_adv_max: float = 100.0            # clip of exp(beta * advantage)
    transitions_per_update: int = 200_000  # transitions sampled per IQL update (appendix)

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        if not (0.0 < self.expectile < 1.0):
            raise CoreInputError(f'expectile must be in (0, 1), got {self.expectile}')
        require(self, ('gamma', 'tau'), UNIT_INTERVAL)
        require(self, ('beta', 'lr', 'exp_adv_max'), POSITIVE)
        require(self, ('batch_size', 'transitions_per_update'), COUNT)

    @property
    def steps_per_update(self) -> int:
        """Return the gradient steps of one IQL update: transitions_per_update / batch_size."""
        return pass_steps(self.transitions_per_update, self.batch_size)


@dataclass
class IQLStats:
    """Mean losses over the gradient steps of one IQL update."""

    steps: int
    q_loss: float
    v_loss: float
    actor_loss: float
    mean_advantage: float


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Return mean |eta - 1{u < 0}| u^2 (at eta = 0.5: half the mean squared error)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def pass_steps(total: int, batch_size: int) -> int:
    """Return the gradient steps of one pass over total transitions in minibatches."""
    return math.ceil(int(total) / batch_size)


def minibatch_pass(sample: Callable[[int], TransitionBatch], total: int, batch_size: int,
                   gradient_step: Callable[[TransitionBatch], dict[str, float]],
                   device: torch.device = CPU,
                   should_stop: Callable[[], bool] | None = None
                   ) -> tuple[int, dict[str, float]]:
    """Draw `total` transitions, step once per consecutive minibatch; return steps, mean stats.

    The draw moves to device in one go, before the first minibatch. should_stop() is asked
    after each step: True ends the pass there (a process told to stop), with the steps
    taken so far.
    """
    if int(total) < 1:
        raise CoreInputError(f'num_transitions must be >= 1, got {total}')
    data = batch_to(sample(int(total)), device)
    steps = pass_steps(total, batch_size)
    sums: dict[str, float] = {}
    taken = 0
    for step in range(steps):
        rows = slice(step * batch_size, (step + 1) * batch_size)
        for key, value in gradient_step(TransitionBatch(*[t[rows] for t in data])).items():
            sums[key] = sums.get(key, 0.0) + value
        taken += 1
        if should_stop is not None and should_stop():
            break
    return taken, {k: v / taken for k, v in sums.items()}


class IQL:
    """IQL's twin Q, V and actor; `train` runs one IQL update of the mixture's pi_neutral.

    The networks are built on the CPU, then moved to device.
    """

    def __init__(self, obs_dim: int, config: IQLConfig, n_actions: int | None = None,
                 act_dim: int | None = None, action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None,
                 device: torch.device | str = CPU):
        if (n_actions is None) == (act_dim is None):
            raise CoreInputError('give exactly one of n_actions (discrete) or act_dim')
        self.config = config
        self.discrete = n_actions is not None
        hidden, act = config.hidden, config.activation
        if self.discrete:
            self.actor: nn.Module = CategoricalActor(obs_dim, n_actions, hidden, act)
            self.q_nets = nn.ModuleList([DiscreteQNet(obs_dim, n_actions, hidden, act)
                                         for _ in range(2)])
        else:
            self.actor = GaussianActor(obs_dim, act_dim, hidden, action_low, action_high,
                                       activation=act)
            self.q_nets = nn.ModuleList([ContinuousQNet(obs_dim, act_dim, hidden, act)
                                         for _ in range(2)])
        self.value = ValueNet(obs_dim, hidden, act)
        self.device = torch.device(device)
        for module in (self.actor, self.q_nets, self.value):
            module.to(self.device)
        self.q_target = copy.deepcopy(self.q_nets).requires_grad_(False)
        self.q_optimizer = make_optimizer('adam', list(self.q_nets.parameters()), config.lr)
        self.v_optimizer = make_optimizer('adam', list(self.value.parameters()), config.lr)
        self.actor_optimizer = make_optimizer('adam', list(self.actor.parameters()), config.lr)
        self.gradient_steps = 0

    def set_learning_rate(self, lr: float) -> None:
        """Change the learning rate of every IQL optimizer."""
        if not lr > 0:
            raise CoreInputError(f'lr must be > 0, got {lr}')
        self.config.lr = float(lr)
        for opt in (self.q_optimizer, self.v_optimizer, self.actor_optimizer):
            for group in opt.param_groups:
                group['lr'] = float(lr)

    def state(self) -> dict:
        """Return every network, target and optimiser state, for resuming."""
        return {'actor': self.actor.state_dict(), 'q_nets': self.q_nets.state_dict(),
                'q_target': self.q_target.state_dict(), 'value': self.value.state_dict(),
                'q_optimizer': self.q_optimizer.state_dict(),
                'v_optimizer': self.v_optimizer.state_dict(),
                'actor_optimizer': self.actor_optimizer.state_dict(),
                'gradient_steps': self.gradient_steps, 'lr': self.config.lr}

    def load_state(self, state: dict) -> None:
        """Continue from a state() of an IQL of the same architecture."""
        for name in ('actor', 'q_nets', 'q_target', 'value', 'q_optimizer', 'v_optimizer',
                     'actor_optimizer'):
            getattr(self, name).load_state_dict(state[name])
        self.gradient_steps = state['gradient_steps']
        self.config.lr = state['lr']

    def gradient_step(self, batch: TransitionBatch) -> dict[str, float]:
        """Apply one V, actor and Q step on a minibatch (the IQL update order of CORL)."""
        cfg = self.config
        with torch.no_grad():
            target_q = torch.min(*[q(batch.obs, batch.actions) for q in self.q_target])
        # V by expectile regression towards the target Q (Eq. 7).
        value = self.value(batch.obs)
        advantage = target_q - value
        v_loss = expectile_loss(advantage, cfg.expectile)
        # Actor by advantage-weighted regression (Eq. 8), with the advantage held constant.
        weights = torch.exp(cfg.beta * advantage.detach()).clamp(max=cfg.exp_adv_max)
        actor_loss = -(weights * self.actor.log_prob(batch.obs, batch.actions)).mean()
        # Q towards r + gamma V(s'), no bootstrap from terminal states (Eq. 6).
        with torch.no_grad():
            next_v = self.value(batch.next_obs)
            q_target = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * next_v
        q_loss = sum((q(batch.obs, batch.actions) - q_target).pow(2).mean() for q in self.q_nets)
        losses = torch.stack([v_loss, actor_loss, q_loss])
        if not torch.all(torch.isfinite(losses)):
            raise NonFiniteUpdateError(f'IQL step {self.gradient_steps}: non-finite loss '
                                       f'(v={float(v_loss)}, actor={float(actor_loss)}, '
                                       f'q={float(q_loss)}); skipped')
        for opt, loss in ((self.v_optimizer, v_loss), (self.actor_optimizer, actor_loss),
                          (self.q_optimizer, q_loss)):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            for target, online in zip(self.q_target.parameters(), self.q_nets.parameters()):
                target.lerp_(online, cfg.tau)
        self.gradient_steps += 1
        v, a, q = losses.detach().tolist()
        return {'q_loss': q, 'v_loss': v, 'actor_loss': a,
                'mean_advantage': float(advantage.detach().mean())}

    def train(self, sample: Callable[[int], TransitionBatch],
              num_transitions: int | None = None,
              should_stop: Callable[[], bool] | None = None) -> IQLStats:
        """Run one IQL update: draw num_transitions transitions, then step on minibatches.

        The appendix says each IQL update "samples 2e5 transitions from the buffer" (1e5 for
        InvertedPendulum) and gives no step count. We read it literally: one update draws that
        many transitions uniformly from everything stored so far and makes one pass over them
        in minibatches of batch_size, i.e. ceil(2e5 / 256) = 782 gradient steps with IQL's
        reference batch of 256. Reading it as 2e5 gradient steps would cost hundreds of times
        a CVaR-PG update per IQL update, which the paper's training budgets do not suggest.

        sample(k) must return a TransitionBatch of k transitions drawn uniformly (with
        replacement) from the buffer or store. should_stop: see minibatch_pass.
        """
        total = self.config.transitions_per_update if num_transitions is None else num_transitions
        steps, means = minibatch_pass(sample, total, self.config.batch_size, self.gradient_step,
                                      self.device, should_stop)
        return IQLStats(steps=steps, **means)
