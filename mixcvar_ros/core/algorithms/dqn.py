"""DQN for the appendix's pre-trained pi_neutral: pi_neutral(a|s) = softmax(Q(s, .) / T).

    L_Q = E[huber(r + gamma (1 - done) max_a' Q_target(s', a') - Q(s, a))]
    double: Q_target(s', argmax_a' Q(s', a')) in place of the max (van Hasselt et al. 2016)

The appendix ("Incorporate pre-trained risk-neutral policy") learns Q by DQN for the first 3k
episodes and then fixes pi_neutral; it gives no DQN settings. Ours, restated from Mnih et al.
(2015) with the target network IQL uses here: the Huber loss, gradients clipped at norm 10, a
Polyak target (tau 0.005), and the same step count per update as IQL (docs/algorithms.md).
Q and its target live on `device` (core.algorithms.device); `actor` is always a CPU module.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mixcvar_ros.core.algorithms.device import CPU
from mixcvar_ros.core.errors import (COUNT, CoreInputError, NonFiniteUpdateError, POSITIVE,
                                     require, UNIT_INTERVAL)
from mixcvar_ros.core.algorithms.iql import TransitionBatch, minibatch_pass, pass_steps
from mixcvar_ros.core.models.networks import CategoricalActor, DiscreteQNet
from mixcvar_ros.core.algorithms.optim import make_optimizer

TARGETS = ('max', 'double')     # the bootstraps DQNConfig.target names


@dataclass
class DQNConfig:
    """DQN hyperparameters; the unnamed ones are Mnih et al.'s, the rest shared with IQL."""

    gamma: float = 0.999                  # discount of the Q target
    temperature: float = 1.0              # T of pi_neutral = softmax(Q / T)
    lr: float = 1e-4                      # learning rate of Q (Adam)
    hidden: tuple[int, ...] = (128, 128)  # hidden sizes of the Q network
    activation: str = 'relu'              # hidden activation: relu | tanh
    batch_size: int = 256                 # minibatch size of one gradient step
    tau: float = 0.005                    # Polyak rate of the target Q
    max_grad_norm: float = 10.0           # gradient clip of each step
    transitions_per_update: int = 200_000  # transitions sampled per update (as IQL's)
    target: str = 'max'                   # bootstrap: max | double (online Q picks a')

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        require(self, ('gamma', 'tau'), UNIT_INTERVAL)
        require(self, ('temperature', 'lr', 'max_grad_norm'), POSITIVE)
        require(self, ('batch_size', 'transitions_per_update'), COUNT)
        if self.target not in TARGETS:
            raise CoreInputError(f'target must be one of {TARGETS}, got {self.target!r}')

    @property
    def steps_per_update(self) -> int:
        """Return the gradient steps of one update: transitions_per_update / batch_size."""
        return pass_steps(self.transitions_per_update, self.batch_size)


@dataclass
class DQNStats:
    """Mean loss and Q over the gradient steps of one update."""

    steps: int
    q_loss: float
    mean_q: float


class DQN:
    """A Q network and its target; `train` runs one update, `actor` is softmax(Q / T)."""

    discrete = True

    def __init__(self, obs_dim: int, n_actions: int, config: DQNConfig,
                 device: torch.device | str = CPU):
        self.config = config
        self.device = torch.device(device)
        self.q_net = DiscreteQNet(obs_dim, n_actions, config.hidden, config.activation).to(
            self.device)
        self.q_target = copy.deepcopy(self.q_net).requires_grad_(False)
        self.optimizer = make_optimizer('adam', list(self.q_net.parameters()), config.lr)
        self.gradient_steps = 0

    @property
    def actor(self) -> CategoricalActor:
        """Return pi_neutral: a categorical actor whose logits are Q(s, .) / T, on the CPU."""
        arch = self.q_net.arch
        actor = CategoricalActor(arch['obs_dim'], arch['n_actions'], self.config.hidden,
                                 self.config.activation)
        with torch.no_grad():
            for mine, q in zip(actor.net.parameters(), self.q_net.net.parameters()):
                mine.copy_(q)
            last = actor.net[-1]
            last.weight.div_(self.config.temperature)
            last.bias.div_(self.config.temperature)
        return actor

    def set_learning_rate(self, lr: float) -> None:
        """Change the learning rate of Q's optimizer."""
        if not lr > 0:
            raise CoreInputError(f'lr must be > 0, got {lr}')
        self.config.lr = float(lr)
        for group in self.optimizer.param_groups:
            group['lr'] = float(lr)

    def state(self) -> dict:
        """Return the networks' and the optimiser's state, for resuming."""
        return {'q_net': self.q_net.state_dict(), 'q_target': self.q_target.state_dict(),
                'optimizer': self.optimizer.state_dict(),
                'gradient_steps': self.gradient_steps, 'lr': self.config.lr}

    def load_state(self, state: dict) -> None:
        """Continue from a state() of a DQN of the same architecture."""
        for name in ('q_net', 'q_target', 'optimizer'):
            getattr(self, name).load_state_dict(state[name])
        self.gradient_steps = state['gradient_steps']
        self.config.lr = state['lr']

    def gradient_step(self, batch: TransitionBatch) -> dict[str, float]:
        """Apply one Q step on a minibatch, then move the target towards Q."""
        cfg = self.config
        with torch.no_grad():
            next_all = self.q_target.net(batch.next_obs)
            if cfg.target == 'double':
                chosen = self.q_net.net(batch.next_obs).argmax(dim=-1, keepdim=True)
                next_q = next_all.gather(-1, chosen).squeeze(-1)
            else:
                next_q = next_all.max(dim=-1).values
            target = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * next_q
        q = self.q_net(batch.obs, batch.actions)
        loss = F.smooth_l1_loss(q, target)
        if not torch.isfinite(loss):
            raise NonFiniteUpdateError(f'DQN step {self.gradient_steps}: non-finite loss '
                                       f'{float(loss)}; skipped')
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q_net.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            for target_p, online in zip(self.q_target.parameters(), self.q_net.parameters()):
                target_p.lerp_(online, cfg.tau)
        self.gradient_steps += 1
        return {'q_loss': float(loss.detach()), 'mean_q': float(q.detach().mean())}

    def train(self, sample: Callable[[int], TransitionBatch],
              num_transitions: int | None = None,
              should_stop: Callable[[], bool] | None = None) -> DQNStats:
        """Run one update: draw num_transitions transitions, one pass in minibatches."""
        total = self.config.transitions_per_update if num_transitions is None else num_transitions
        steps, means = minibatch_pass(sample, total, self.config.batch_size, self.gradient_step,
                                      self.device, should_stop)
        return DQNStats(steps=steps, **means)
