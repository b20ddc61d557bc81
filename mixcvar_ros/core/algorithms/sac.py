"""Soft actor-critic (Haarnoja et al. 2018) for continuous actions: the HC and Ant baseline.

The update is CleanRL's `sac_continuous_action.py` (docs spec, section 5): twin Q nets with
Polyak-averaged targets, a tanh-squashed Gaussian actor, delayed-but-compensated actor and
temperature steps (every policy_frequency updates, that many steps), the temperature learnt
towards the entropy -act_dim. One deliberate difference: the paper's single rate 3e-4 is used
for every optimiser, where CleanRL uses 1e-3 for the Q nets and the temperature.
Randomness of the update comes from SAC.generator (seeded), so runs and resumes repeat.
The networks live on `device` (core.algorithms.device); the generator stays on the CPU.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mixcvar_ros.core.algorithms.device import CPU, batch_to
from mixcvar_ros.core.errors import (COUNT, CoreInputError, NON_NEGATIVE, NonFiniteUpdateError,
                                     POSITIVE, require, UNIT_INTERVAL)
from mixcvar_ros.core.models.networks import (ArchModule, ContinuousQNet, LOG_STD_MAX, LOG_STD_MIN,
                                              trunk)
from mixcvar_ros.core.algorithms.optim import make_optimizer
from mixcvar_ros.core.data.ring_buffer import ReplayBatch

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class SACConfig:
    """SAC hyperparameters (paper: lr 3e-4, gamma 0.99, 256 units; the rest CleanRL's)."""

    gamma: float = 0.99                   # discount of the soft Q target
    lr: float = 3e-4                      # Adam rate of actor, both Q nets and temperature
    hidden: tuple[int, ...] = (256, 256)  # hidden sizes of the actor and of each Q net
    batch_size: int = 256                 # minibatch size of one update
    tau: float = 0.005                    # Polyak rate of the target Q nets
    policy_frequency: int = 2             # actor+temperature steps: this many, every this many
    target_frequency: int = 1             # Polyak update of the targets every this many updates
    autotune: bool = True                 # learn the temperature towards entropy -act_dim
    alpha: float = 0.2                    # fixed temperature when autotune is off

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        require(self, ('gamma', 'tau'), UNIT_INTERVAL)
        require(self, ('lr',), POSITIVE)
        require(self, ('alpha',), NON_NEGATIVE)
        self.hidden = tuple(self.hidden)
        if not self.hidden or any(int(size) != size or size < 1 for size in self.hidden):
            raise CoreInputError(f'hidden must be positive layer sizes, got {self.hidden}')
        require(self, ('batch_size', 'policy_frequency', 'target_frequency'), COUNT)
        if not isinstance(self.autotune, bool):
            raise CoreInputError(f'autotune must be a bool, got {self.autotune!r}')


class SquashedGaussianActor(ArchModule):
    """a = tanh(u) * scale + bias, u ~ N(mean(s), std(s)): SAC's policy.

    Mean and log-std heads share a ReLU trunk; the log-std is squashed into
    [LOG_STD_MIN, LOG_STD_MAX] by a tanh, as in CleanRL.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None):
        super().__init__()
        low = torch.as_tensor(action_low if action_low is not None else [-1.0] * act_dim,
                              dtype=torch.float32)
        high = torch.as_tensor(action_high if action_high is not None else [1.0] * act_dim,
                               dtype=torch.float32)
        if low.shape != (act_dim,) or high.shape != (act_dim,):
            raise CoreInputError(f'action_low and action_high must have {act_dim} entries')
        if not (torch.all(torch.isfinite(low)) and torch.all(torch.isfinite(high))
                and torch.all(low < high)):
            raise CoreInputError('action_low and action_high must be finite with low < high')
        self.arch = {'obs_dim': obs_dim, 'act_dim': act_dim, 'hidden': list(hidden),
                     'action_low': low.tolist(), 'action_high': high.tolist()}
        self.trunk, last = trunk(obs_dim, hidden)
        self.mean_head = nn.Linear(last, act_dim)
        self.log_std_head = nn.Linear(last, act_dim)
        self.register_buffer('action_scale', (high - low) / 2.0)
        self.register_buffer('action_bias', (high + low) / 2.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the mean and log-std of u, shape (B, act_dim) each."""
        features = self.trunk(obs)
        raw = torch.tanh(self.log_std_head(features))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (raw + 1.0)
        return self.mean_head(features), log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return (actions, log pi(actions|s), mean action); actions are reparameterised."""
        mean, log_std = self(obs)
        # Drawn on the (CPU) generator, then moved: the same noise on every device.
        noise = torch.randn(mean.shape, generator=generator).to(mean.device)
        squashed = torch.tanh(mean + log_std.exp() * noise)
        # log N(u; mean, std) with (u - mean) / std = noise, minus the log-Jacobian of the
        # squash and rescale (CleanRL's 1e-6 keeps it finite where tanh saturates).
        log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI
                    - torch.log(self.action_scale * (1.0 - squashed.pow(2)) + 1e-6)).sum(-1)
        actions = squashed * self.action_scale + self.action_bias
        return actions, log_prob, torch.tanh(mean) * self.action_scale + self.action_bias

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Return actions (B, act_dim) in the box: sampled, or the squashed mean."""
        if deterministic:
            mean, _ = self(obs)
            return torch.tanh(mean) * self.action_scale + self.action_bias
        return self.sample(obs, generator)[0]


class Temperature(ArchModule):
    """The entropy temperature alpha = exp(log_alpha), a module for checkpoints."""

    def __init__(self, log_alpha: float = 0.0):
        super().__init__()
        self.arch = {}
        self.log_alpha = nn.Parameter(torch.full((1,), float(log_alpha)))


def _twin_q(q1: ContinuousQNet, q2: ContinuousQNet, obs: torch.Tensor,
            actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Return Q1(s, a), Q2(s, a) of shape (B,), concatenating [s, a] once."""
    # ContinuousQNet.forward is net(cat([s, a])): one cat serves both nets.
    pair = torch.cat([obs, actions], dim=-1)
    return q1.net(pair).squeeze(-1), q2.net(pair).squeeze(-1)


class SAC:
    """SAC's actor, twin Q nets with targets and temperature; `update` is one SAC step.

    The update draws its noise from self.generator, in this order: the next-state actions
    (B, act_dim); then, per actor step, the actor's actions and (with autotune) the fresh
    actions of the temperature loss. Every network is built on the CPU, then moved to device.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_low: Sequence[float],
                 action_high: Sequence[float], config: SACConfig, seed: int = 0,
                 device: torch.device | str = CPU):
        for name, value in (('obs_dim', obs_dim), ('act_dim', act_dim)):
            if int(value) < 1:
                raise CoreInputError(f'{name} must be >= 1, got {value}')
        self.config = config
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        hidden = config.hidden
        self.device = torch.device(device)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden, action_low,
                                           action_high).to(self.device)
        self.q1 = ContinuousQNet(obs_dim, act_dim, hidden).to(self.device)
        self.q2 = ContinuousQNet(obs_dim, act_dim, hidden).to(self.device)
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.temperature = Temperature().to(self.device)
        self.target_entropy = -float(act_dim)
        self._actor_params = list(self.actor.parameters())
        self._q_params = [*self.q1.parameters(), *self.q2.parameters()]
        self._target_params = [*self.q1_target.parameters(), *self.q2_target.parameters()]
        self.q_optimizer = make_optimizer('adam', self._q_params, config.lr)
        self.actor_optimizer = make_optimizer('adam', self._actor_params, config.lr)
        self.alpha_optimizer = make_optimizer('adam', [self.temperature.log_alpha], config.lr)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.updates = 0

    def alpha(self) -> torch.Tensor:
        """Return the temperature in use (a detached tensor of shape (1,))."""
        if self.config.autotune:
            return self.temperature.log_alpha.detach().exp()
        return torch.full((1,), self.config.alpha, device=self.device)

    def modules(self) -> dict[str, nn.Module]:
        """Return every network incl. targets and the temperature, for checkpoints."""
        return {'actor': self.actor, 'q1': self.q1, 'q2': self.q2, 'q1_target': self.q1_target,
                'q2_target': self.q2_target, 'temperature': self.temperature}

    def set_learning_rate(self, lr: float) -> None:
        """Change the learning rate of every SAC optimizer."""
        if not (lr > 0 and math.isfinite(lr)):
            raise CoreInputError(f'lr must be a finite number > 0, got {lr}')
        self.config.lr = float(lr)
        for opt in (self.q_optimizer, self.actor_optimizer, self.alpha_optimizer):
            for group in opt.param_groups:
                group['lr'] = float(lr)

    def state(self) -> dict:
        """Return networks, targets, optimisers, temperature and counters, for resuming."""
        return {**{name: module.state_dict() for name, module in self.modules().items()},
                'q_optimizer': self.q_optimizer.state_dict(),
                'actor_optimizer': self.actor_optimizer.state_dict(),
                'alpha_optimizer': self.alpha_optimizer.state_dict(),
                'generator': self.generator.get_state(), 'updates': self.updates,
                'lr': self.config.lr}

    def load_state(self, state: dict) -> None:
        """Continue from a state() of a SAC of the same architecture."""
        for name, module in self.modules().items():
            module.load_state_dict(state[name])
        for name in ('q_optimizer', 'actor_optimizer', 'alpha_optimizer'):
            getattr(self, name).load_state_dict(state[name])
        self.generator.set_state(state['generator'])
        self.updates = int(state['updates'])
        self.config.lr = float(state['lr'])

    @torch.no_grad()
    def td_target(self, batch: ReplayBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the soft target r + gamma (1 - term) (min Q'(s', a') - alpha log pi(a'|s'))."""
        next_actions, next_log_prob, _ = self.actor.sample(batch.next_obs, self.generator)
        q1_next, q2_next = _twin_q(self.q1_target, self.q2_target, batch.next_obs, next_actions)
        soft_value = torch.min(q1_next, q2_next) - self.alpha() * next_log_prob
        # Truncated transitions have terminated = 0 and so bootstrap through the time limit.
        target = batch.rewards + self.config.gamma * (1.0 - batch.terminated) * soft_value
        return target, next_log_prob

    def _check(self, name: str, loss: torch.Tensor) -> None:
        """Raise NonFiniteUpdateError before a step whose loss is NaN or inf."""
        if not bool(torch.isfinite(loss)):
            raise NonFiniteUpdateError(f'SAC update {self.updates}: non-finite {name} '
                                       f'({float(loss.detach())}); that step and the rest skipped')

    def update(self, batch: ReplayBatch) -> dict[str, float]:
        """Apply one SAC update: Q step, delayed actor+temperature steps, Polyak targets.

        Returns q_loss (both nets' MSE summed), actor_loss and alpha_loss (means over this
        call's actor steps; nan on calls without one, alpha_loss also without autotune),
        alpha (after the update), q_mean (the Q nets' mean on the batch) and entropy
        (-mean log pi of the next-state actions drawn for the target).
        """
        cfg = self.config
        if batch.actions.dim() != 2 or batch.actions.shape[1] != self.act_dim:
            raise CoreInputError(f'batch actions must have shape (B, {self.act_dim}), '
                                 f'got {tuple(batch.actions.shape)}')
        batch = batch_to(batch, self.device)
        target, next_log_prob = self.td_target(batch)
        # Both Q nets in one loss, one backward and one optimizer step.
        q1, q2 = _twin_q(self.q1, self.q2, batch.obs, batch.actions)
        q_loss = (q1 - target).pow(2).mean() + (q2 - target).pow(2).mean()
        self._check('q_loss', q_loss)
        self.q_optimizer.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_optimizer.step()

        actor_losses: list[torch.Tensor] = []
        alpha_losses: list[torch.Tensor] = []
        if self.updates % cfg.policy_frequency == 0:
            for _ in range(cfg.policy_frequency):
                actions, log_prob, _ = self.actor.sample(batch.obs, self.generator)
                q1_pi, q2_pi = _twin_q(self.q1, self.q2, batch.obs, actions)
                actor_loss = (self.alpha() * log_prob - torch.min(q1_pi, q2_pi)).mean()
                self._check('actor_loss', actor_loss)
                self.actor_optimizer.zero_grad(set_to_none=True)
                # Only the actor's gradients: the Q nets' weight gradients are not computed.
                actor_loss.backward(inputs=self._actor_params)
                self.actor_optimizer.step()
                actor_losses.append(actor_loss.detach())
                if cfg.autotune:
                    # As CleanRL: log pi of fresh actions from the actor just updated.
                    with torch.no_grad():
                        _, log_prob, _ = self.actor.sample(batch.obs, self.generator)
                    alpha_loss = (-self.temperature.log_alpha.exp()
                                  * (log_prob + self.target_entropy)).mean()
                    self._check('alpha_loss', alpha_loss)
                    self.alpha_optimizer.zero_grad(set_to_none=True)
                    alpha_loss.backward()
                    self.alpha_optimizer.step()
                    alpha_losses.append(alpha_loss.detach())

        if self.updates % cfg.target_frequency == 0:
            with torch.no_grad():
                for target_param, param in zip(self._target_params, self._q_params):
                    target_param.lerp_(param, cfg.tau)
        self.updates += 1
        nan = torch.full((), math.nan, device=self.device)
        # One conversion to Python floats for every reported number.
        q_loss_v, actor_v, alpha_v, alpha_loss_v, q_mean, entropy = torch.stack([
            q_loss.detach(),
            torch.stack(actor_losses).mean() if actor_losses else nan,
            self.alpha()[0],
            torch.stack(alpha_losses).mean() if alpha_losses else nan,
            (q1.detach() + q2.detach()).mean() / 2.0,
            -next_log_prob.mean(),
        ]).tolist()
        return {'q_loss': q_loss_v, 'actor_loss': actor_v, 'alpha': alpha_v,
                'alpha_loss': alpha_loss_v, 'q_mean': q_mean, 'entropy': entropy}
