"""DRL-mkv and DRL-lim (paper Eqs. mkv and lim): a sorted 80-quantile critic, QR-DQN style.

    T theta_j = r + gamma (1 - terminated) theta^-_j(s', a*),   loss = quantile Huber (kappa 1)
    mkv: a* = argmax_a CVaR_alpha(Z^-(s', a))
    lim: a* = argmax_a W^-(s', k', a),  W(s, k, a) = -E[(k - Z(s, a))^+],  k' = (k - r) / gamma

Discrete agents act greedily in the same score (epsilon-greedy while exploring). Continuous
agents follow Tang et al.: an actor mu(s) (lim: mu(s, k * k_scale)) trained either by the
paper's likelihood-ratio formula (a Gaussian actor) or by the deterministic policy gradient
through the critic; the bootstrap action a* is the target actor's action at s'.
A learner's networks live on `device` (core.algorithms.device); an acting agent on the CPU.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mixcvar_ros.core.algorithms.device import CPU, batch_to
from mixcvar_ros.core.errors import (CheckpointError, CLOSED_UNIT_INTERVAL, COUNT, CoreInputError,
                                     NON_NEGATIVE, NonFiniteUpdateError, POSITIVE, require,
                                     UNIT_INTERVAL)
from mixcvar_ros.core.models.networks import ArchModule, GaussianActor, gaussian_log_prob, mlp
from mixcvar_ros.core.algorithms.optim import make_optimizer
from mixcvar_ros.core.algorithms.quantile import (ContinuousQuantileNet, DiscreteQuantileNet,
                                                  cvar_from_quantiles, cvar_unsorted,
                                                  quantile_huber_loss, quantile_levels,
                                                  var_from_quantiles, w_value)
from mixcvar_ros.core.data.ring_buffer import ReplayBatch

VARIANTS = ('mkv', 'lim')
K0_MODES = ('var', 'cvar')
ACTOR_GRADIENTS = ('likelihood', 'dpg')


@dataclass
class DRLConfig:
    """DRL-mkv / DRL-lim hyperparameters (appendix: alpha, gamma, lr, sizes; rest documented)."""

    variant: str = 'mkv'            # 'mkv' (act and bootstrap by CVaR_alpha) | 'lim' (k, act by W)
    alpha: float = 0.1              # CVaR level
    gamma: float = 0.999            # discount of the critic target and of the k recursion
    lr: float = 7e-4                # critic learning rate (the appendix's per-domain value)
    actor_lr: float = 0.0           # continuous actor's rate; 0 = the same as lr (paper silent)
    hidden: tuple[int, ...] = (128, 128)  # hidden sizes of the critic and of the actor
    n_quantiles: int = 80           # N, the critic's outputs per action (appendix)
    batch_size: int = 256           # minibatch of one update (paper silent)
    target_every: int = 1           # Polyak-average the target every this many updates...
    tau: float = 0.005              # ...at this rate (1.0 = hard copy); paper silent
    eps_start: float = 1.0          # discrete epsilon-greedy: linear from eps_start to eps_end...
    eps_end: float = 0.05           # ...the floor it stays at afterwards...
    eps_steps: int = 100_000        # ...over this many env steps (paper silent; 0 = eps_end)
    k0_mode: str = 'var'            # lim's k0: 'var' (Lim & Malik) | 'cvar' (the paper's text)
    actor_gradient: str = 'likelihood'  # continuous: 'likelihood' (paper's formula) | 'dpg'
    explore_std: float = 0.1        # 'dpg' acting noise, as a fraction of the action half-range
    k_scale: float = 1.0            # continuous lim: the actor sees k * k_scale (k can be ~100s)

    def __post_init__(self) -> None:
        """Validate every field, naming the one that is wrong."""
        for name, allowed in (('variant', VARIANTS), ('k0_mode', K0_MODES),
                              ('actor_gradient', ACTOR_GRADIENTS)):
            if getattr(self, name) not in allowed:
                raise CoreInputError(f'{name} must be one of {allowed}, got '
                                     f'{getattr(self, name)!r}')
        require(self, ('alpha', 'gamma', 'tau'), UNIT_INTERVAL)
        require(self, ('eps_start', 'eps_end'), CLOSED_UNIT_INTERVAL)
        require(self, ('lr', 'k_scale'), POSITIVE)
        require(self, ('actor_lr', 'explore_std'), NON_NEGATIVE)
        require(self, ('n_quantiles', 'batch_size', 'target_every'), COUNT)
        if int(self.eps_steps) < 0:
            raise CoreInputError(f'eps_steps must be >= 0, got {self.eps_steps}')
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise CoreInputError(f'hidden must be non-empty sizes >= 1, got {self.hidden}')


class DeterministicActor(ArchModule):
    """mu(x) = tanh(MLP(x)) * scale + bias: the 'dpg' actor, inside the action box."""

    def __init__(self, in_dim: int, act_dim: int, hidden: Sequence[int],
                 action_low: Sequence[float], action_high: Sequence[float]):
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.arch = {'in_dim': int(in_dim), 'act_dim': int(act_dim),
                     'hidden': [int(h) for h in hidden], 'action_low': low.tolist(),
                     'action_high': high.tolist()}
        self.net = mlp(in_dim, hidden, act_dim)
        self.register_buffer('action_scale', (high - low) / 2.0)
        self.register_buffer('action_bias', (high + low) / 2.0)

    def mean(self, inputs: torch.Tensor) -> torch.Tensor:
        """Return the action mu(x), inside the action box."""
        return torch.tanh(self.net(inputs)) * self.action_scale + self.action_bias


class DRLActing(ArchModule):
    """Everything a DRL policy needs to act: the quantile critic and (continuous) the actor.

    The policy node receives it as one blob (checkpoint.to_bytes(agent.acting, 'drl_acting',
    version)); its architecture records the variant, alpha and k_scale with the two networks'.
    """

    def __init__(self, critic: ArchModule, actor: ArchModule | None, variant: str,
                 alpha: float, k_scale: float):
        super().__init__()
        self.critic = critic
        self.actor = actor
        self.arch = {'variant': variant, 'alpha': float(alpha), 'k_scale': float(k_scale),
                     'critic': critic.architecture(),
                     'actor': None if actor is None else actor.architecture()}

    def score(self, theta: torch.Tensor, k: torch.Tensor, is_sorted: bool = True) -> torch.Tensor:
        """Return what the variant maximises: CVaR_alpha (mkv) or W(k) (lim), k over quantiles.

        W does not depend on the quantiles' order; CVaR of unsorted theta takes a partial sort.
        """
        if self.arch['variant'] == 'lim':
            return w_value(theta, k)
        if is_sorted:
            return cvar_from_quantiles(theta, self.arch['alpha'])
        return cvar_unsorted(theta, self.arch['alpha'])

    def actor_input(self, obs: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Return the actor's input: obs (mkv) or [obs, k * k_scale] (lim)."""
        if self.arch['variant'] == 'lim':
            return torch.cat([obs, (k * self.arch['k_scale']).unsqueeze(-1)], dim=-1)
        return obs


class DRLAgent:
    """A DRL-mkv or DRL-lim learner and actor, discrete (n_actions) or continuous (act_dim).

    The networks are built on the CPU, then moved to device, where update() moves its batch;
    act() and initial_k() are the acting side, which runs on a CPU agent (the policy node's).
    """

    def __init__(self, obs_dim: int, config: DRLConfig, n_actions: int | None = None,
                 act_dim: int | None = None, action_low: Sequence[float] | None = None,
                 action_high: Sequence[float] | None = None,
                 device: torch.device | str = CPU):
        if (n_actions is None) == (act_dim is None):
            raise CoreInputError('give exactly one of n_actions (discrete) or act_dim')
        if int(obs_dim) < 1:
            raise CoreInputError(f'obs_dim must be >= 1, got {obs_dim}')
        self.config = config
        self.discrete = n_actions is not None
        cfg = config
        actor: ArchModule | None = None
        if self.discrete:
            if int(n_actions) < 1:
                raise CoreInputError(f'n_actions must be >= 1, got {n_actions}')
            critic: ArchModule = DiscreteQuantileNet(obs_dim, n_actions, cfg.hidden,
                                                     cfg.n_quantiles)
        else:
            if int(act_dim) < 1:
                raise CoreInputError(f'act_dim must be >= 1, got {act_dim}')
            low = [-1.0] * act_dim if action_low is None else [float(v) for v in action_low]
            high = [1.0] * act_dim if action_high is None else [float(v) for v in action_high]
            if len(low) != act_dim or len(high) != act_dim or not all(
                    lo < hi for lo, hi in zip(low, high)):
                raise CoreInputError(f'action_low/action_high must be {act_dim} values with '
                                     f'low < high, got {low} and {high}')
            critic = ContinuousQuantileNet(obs_dim, act_dim, cfg.hidden, cfg.n_quantiles)
            in_dim = obs_dim + (1 if cfg.variant == 'lim' else 0)
            if cfg.actor_gradient == 'likelihood':
                actor = GaussianActor(in_dim, act_dim, cfg.hidden, low, high)
            else:
                actor = DeterministicActor(in_dim, act_dim, cfg.hidden, low, high)
        self.device = torch.device(device)
        if not self.discrete:
            self._low = torch.tensor(low, device=self.device)
            self._high = torch.tensor(high, device=self.device)
        self.acting = DRLActing(critic, actor, cfg.variant, cfg.alpha, cfg.k_scale).to(
            self.device)
        self.target = copy.deepcopy(self.acting).requires_grad_(False)
        self._online_params = list(self.acting.parameters())
        self._target_params = list(self.target.parameters())
        self.taus = quantile_levels(cfg.n_quantiles).to(self.device)
        self.critic_optimizer = make_optimizer('adam', list(critic.parameters()), cfg.lr)
        self.actor_optimizer = (None if actor is None else make_optimizer(
            'adam', list(actor.parameters()), cfg.actor_lr or cfg.lr))
        # The likelihood actor's samples in update(); seeded from torch's global RNG so that
        # torch.manual_seed before construction fixes them, and kept in state().
        self.generator = torch.Generator().manual_seed(
            int(torch.randint(0, 2 ** 62, (1,))))
        self.updates = 0
        self.env_steps = 0   # the last env_steps given to act(), for update()'s 'epsilon'

    # ----------------------------------------------------------------- acting

    def epsilon(self, env_steps: int) -> float:
        """Return the epsilon-greedy rate after env_steps: linear eps_start -> eps_end."""
        cfg = self.config
        if cfg.eps_steps == 0:
            return float(cfg.eps_end)
        frac = min(1.0, max(0, int(env_steps)) / cfg.eps_steps)
        return float(cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start))

    @staticmethod
    def next_k(k, rewards, gamma: float):
        """Return DRL-lim's next tracking variable k' = (k - r) / gamma (numpy or torch)."""
        return (k - rewards) / gamma

    def _checked_k(self, obs: torch.Tensor, k: torch.Tensor | None) -> torch.Tensor:
        """Return k as float32 (B,); lim requires it, mkv ignores it (zeros)."""
        if obs.dim() != 2:
            raise CoreInputError(f'obs must be (B, obs_dim), got {tuple(obs.shape)}')
        if self.config.variant == 'mkv' or k is None:
            if self.config.variant == 'lim':
                raise CoreInputError('k (the tracking variable) is required by DRL-lim')
            return torch.zeros(obs.shape[0])
        return torch.as_tensor(k, dtype=torch.float32).reshape(obs.shape[0])

    def _clip(self, actions: torch.Tensor) -> torch.Tensor:
        """Return actions clipped into the action box."""
        return torch.maximum(torch.minimum(actions, self._high), self._low)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, k: torch.Tensor | None, env_steps: int,
            deterministic: bool, generator: torch.Generator | None) -> torch.Tensor:
        """Return actions for a batch: (B,) long (discrete) or (B, act_dim) inside the box.

        Discrete: argmax CVaR_alpha (mkv) or argmax W(s, k, a) (lim), epsilon-greedy at
        epsilon(env_steps) unless deterministic. Continuous: the actor's mean action, plus
        its own Gaussian noise ('likelihood') or explore_std * half-range noise ('dpg').
        """
        obs = torch.as_tensor(obs, dtype=torch.float32)
        k = self._checked_k(obs, k)
        self.env_steps = int(env_steps)
        if self.discrete:
            theta = self.acting.critic.unsorted(obs)
            greedy = self.acting.score(theta, k.unsqueeze(-1), is_sorted=False).argmax(-1)
            if deterministic:
                return greedy
            n = obs.shape[0]
            explore = torch.rand(n, generator=generator) < self.epsilon(env_steps)
            random = torch.randint(0, self.acting.critic.arch['n_actions'], (n,),
                                   generator=generator)
            return torch.where(explore, random, greedy)
        actor = self.acting.actor
        mean = actor.mean(self.acting.actor_input(obs, k))
        if deterministic:
            return mean
        if self.config.actor_gradient == 'likelihood':
            std = actor.clamped_log_std().exp()
        else:
            std = self.config.explore_std * actor.action_scale
        noise = torch.randn(mean.shape, generator=generator)
        return self._clip(mean + std * noise)

    @torch.no_grad()
    def initial_k(self, obs: torch.Tensor) -> torch.Tensor:
        """Return DRL-lim's k0 at initial states obs (B, obs_dim); zeros for mkv.

        Discrete (Lim & Malik): a0 = argmax_a CVaR_alpha(Z(s0, a)), k0 = VaR_alpha (k0_mode
        'var') or CVaR_alpha ('cvar') of Z(s0, a0). Continuous: the actor needs a k input. Our
        choice is one fixed-point step: k1 = rule(Z(s0, mu(s0, 0))), a0 = mu(s0, k1), and
        k0 = rule(Z(s0, a0)); k input 0 alone would be far outside the k the actor trains on.
        """
        obs = torch.as_tensor(obs, dtype=torch.float32)
        if obs.dim() != 2:
            raise CoreInputError(f'obs must be (B, obs_dim), got {tuple(obs.shape)}')
        cfg = self.config
        k = torch.zeros(obs.shape[0])
        if cfg.variant == 'mkv':
            return k
        critic = self.acting.critic

        def rule(theta: torch.Tensor) -> torch.Tensor:
            """Return VaR_alpha or CVaR_alpha of sorted quantiles, per k0_mode."""
            if cfg.k0_mode == 'var':
                return var_from_quantiles(theta, cfg.alpha)
            return cvar_from_quantiles(theta, cfg.alpha)

        if self.discrete:
            theta = critic(obs)
            best = cvar_from_quantiles(theta, cfg.alpha).argmax(-1)
            return rule(theta[torch.arange(obs.shape[0]), best])
        for _ in range(2):
            k = rule(critic(obs, self.acting.actor.mean(self.acting.actor_input(obs, k))))
        return k

    # ----------------------------------------------------------------- learning

    def _quantiles_at(self, net: ArchModule, obs: torch.Tensor,
                      actions: torch.Tensor) -> torch.Tensor:
        """Return the sorted quantiles of Z(s, a), (B, N), from a critic."""
        if self.discrete:
            # Gather the taken action's outputs before sorting: the same values as sorting
            # every action's row, at a fraction of the sort and its backward.
            raw = net.unsorted(obs)
            index = actions.long().view(-1, 1, 1).expand(-1, 1, raw.shape[-1])
            return torch.sort(raw.gather(1, index).squeeze(1), dim=-1).values
        return net(obs, actions)

    def _target_quantiles(self, batch: ReplayBatch) -> torch.Tensor:
        """Return T theta_j = r + gamma (1 - terminated) theta^-_j(s', a*), (B, N), unsorted.

        The loss pairs every target with every prediction, so the targets' order is free and
        the target net's outputs skip the full sort (a* takes a partial one for CVaR).
        """
        cfg = self.config
        target = self.target
        next_k = (self.next_k(batch.k, batch.rewards, cfg.gamma) if cfg.variant == 'lim'
                  else batch.k)
        if self.discrete:
            theta = target.critic.unsorted(batch.next_obs)            # (B, A, N)
            best = target.score(theta, next_k.unsqueeze(-1), is_sorted=False).argmax(-1)
            next_z = theta[torch.arange(theta.shape[0], device=theta.device), best]
        else:
            mean = target.actor.mean(target.actor_input(batch.next_obs, next_k))
            if cfg.actor_gradient == 'likelihood':
                # Z^pi bootstraps from A' ~ pi(s'): a sample of the stochastic target actor.
                noise = torch.randn(mean.shape, generator=self.generator).to(mean.device)
                mean = self._clip(mean + target.actor.clamped_log_std().exp() * noise)
            next_z = target.critic.unsorted(batch.next_obs, mean)
        discount = cfg.gamma * (1.0 - batch.terminated)
        return batch.rewards.unsqueeze(-1) + discount.unsqueeze(-1) * next_z

    def _actor_loss(self, batch: ReplayBatch) -> torch.Tensor:
        """Return the continuous actor's loss on a batch (its graph reaches the actor only).

        likelihood: -mean(log pi(a|s) * (S(s, a) - S(s, mu(s)))), a ~ pi, S = CVaR_alpha (mkv)
        or W(s, k, a) (lim) of the critic, held constant. S at the mean action is a state-only
        baseline: it leaves the gradient's expectation unchanged and cuts its variance.
        dpg: -mean(S(s, mu(s))), differentiated through the critic.
        """
        acting = self.acting
        actor, critic = acting.actor, acting.critic
        mean = actor.mean(acting.actor_input(batch.obs, batch.k))
        if self.config.actor_gradient == 'dpg':
            return -acting.score(critic.unsorted(batch.obs, mean), batch.k, False).mean()
        log_std = actor.clamped_log_std()
        with torch.no_grad():
            noise = torch.randn(mean.shape, generator=self.generator).to(mean.device)
            sampled = mean + log_std.exp() * noise
            # One critic forward scores the samples (as the env clips them) and the means.
            theta = critic.unsorted(batch.obs.repeat(2, 1),
                                    torch.cat([self._clip(sampled), mean]))
            score = acting.score(theta, batch.k.repeat(2), is_sorted=False)
            advantage = score[:len(sampled)] - score[len(sampled):]
        return -(gaussian_log_prob(mean, log_std, sampled) * advantage).mean()

    def update(self, batch: ReplayBatch) -> dict[str, float]:
        """Apply one critic step (and, continuous, one actor step), then the target update.

        Returns critic_loss, actor_loss (nan if discrete), cvar_mean (the batch's mean
        CVaR_alpha of Z(s, a)) and epsilon (at the last act()'s env_steps; nan if continuous).
        Both losses are taken before either network moves; NonFiniteUpdateError leaves
        every parameter unchanged.
        """
        cfg = self.config
        batch = batch_to(batch, self.device)
        with torch.no_grad():
            target_z = self._target_quantiles(batch)
        pred = self._quantiles_at(self.acting.critic, batch.obs, batch.actions)
        critic_loss = quantile_huber_loss(pred, target_z, self.taus)
        actor_loss = None if self.discrete else self._actor_loss(batch)
        losses = torch.stack([critic_loss.detach(), torch.tensor(math.nan, device=self.device)
                              if actor_loss is None else actor_loss.detach()])
        if not (torch.isfinite(losses[0]) and (actor_loss is None or torch.isfinite(losses[1]))):
            raise NonFiniteUpdateError(f'DRL update {self.updates}: non-finite loss (critic='
                                       f'{float(losses[0])}, actor={float(losses[1])}); skipped')
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        if actor_loss is not None:
            actor_params = list(self.acting.actor.parameters())
            self.actor_optimizer.zero_grad(set_to_none=True)
            # inputs=: no gradient accumulates in the critic from the actor's loss.
            actor_loss.backward(inputs=actor_params)
            self.actor_optimizer.step()
        self.critic_optimizer.step()
        self.updates += 1
        if self.updates % cfg.target_every == 0:
            with torch.no_grad():
                if cfg.tau >= 1.0:
                    torch._foreach_copy_(self._target_params, self._online_params)
                else:
                    torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        critic_value, actor_value = losses.tolist()
        return {'critic_loss': critic_value, 'actor_loss': actor_value,
                'cvar_mean': float(cvar_from_quantiles(pred.detach(), cfg.alpha).mean()),
                'epsilon': self.epsilon(self.env_steps) if self.discrete else math.nan}

    # ----------------------------------------------------------------- persistence

    def modules(self) -> dict[str, nn.Module]:
        """Return every network, targets included (names are checkpoint file stems)."""
        out: dict[str, nn.Module] = {'critic': self.acting.critic,
                                     'critic_target': self.target.critic}
        if not self.discrete:
            out['actor'] = self.acting.actor
            out['actor_target'] = self.target.actor
        return out

    def set_learning_rate(self, lr: float) -> None:
        """Change the critic's learning rate (and the actor's, when actor_lr is 0 = same)."""
        if not (lr > 0 and math.isfinite(lr)):
            raise CoreInputError(f'lr must be finite and > 0, got {lr}')
        self.config.lr = float(lr)
        optimizers = [self.critic_optimizer]
        if self.actor_optimizer is not None and self.config.actor_lr == 0:
            optimizers.append(self.actor_optimizer)
        for opt in optimizers:
            for group in opt.param_groups:
                group['lr'] = float(lr)

    def state(self) -> dict:
        """Return a copy of networks, targets, optimisers, counters and RNG, for resuming."""
        return copy.deepcopy({
            'architecture': self.acting.architecture(), 'acting': self.acting.state_dict(),
            'target': self.target.state_dict(),
            'critic_optimizer': self.critic_optimizer.state_dict(),
            'actor_optimizer': (None if self.actor_optimizer is None
                                else self.actor_optimizer.state_dict()),
            'updates': self.updates, 'env_steps': self.env_steps,
            'generator': self.generator.get_state(), 'lr': self.config.lr})

    def load_state(self, state: dict) -> None:
        """Continue exactly from a state() of an agent of the same architecture."""
        if state['architecture'] != self.acting.architecture():
            raise CheckpointError(f'DRL state has architecture {state["architecture"]}, the '
                                  f'agent is {self.acting.architecture()}')
        self.acting.load_state_dict(state['acting'])
        self.target.load_state_dict(state['target'])
        # Optimizers adopt the given moment tensors as they are: copy, so that updates here
        # leave the caller's state (and a second load of it) untouched.
        self.critic_optimizer.load_state_dict(copy.deepcopy(state['critic_optimizer']))
        if self.actor_optimizer is not None:
            self.actor_optimizer.load_state_dict(copy.deepcopy(state['actor_optimizer']))
        self.updates = int(state['updates'])
        self.env_steps = int(state['env_steps'])
        self.generator.set_state(state['generator'])
        self.config.lr = float(state['lr'])
