"""A straightforward quantile-critic (QR-DQN style) DRL-mkv step, the reference for DRL speed.

This is the update a user would write from the QR-DQN recipe: a plain MLP with n_actions x N
outputs (or N for a continuous (s, a) critic), sorted along the quantile axis, the pairwise
quantile Huber loss of SB3-contrib, the CVaR-greedy target action from a Polyak target net,
torch's default Adam; continuous adds a Gaussian actor trained by the likelihood-ratio
formula with the CVaR at the mean action as baseline. It shares nothing with
`mixcvar_ros.core`; `main()` times it against `DRLAgent.update` on the same sizes.

Run: ``.venv/bin/python bench/quantile_reference.py [--seconds 2] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable

import torch
from torch import nn


def mlp(dims: list[int]) -> nn.Sequential:
    """Return Linear-ReLU layers through dims (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 2):
        layers += [nn.Linear(dims[i], dims[i + 1]), nn.ReLU()]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


def pairwise_quantile_huber(current: torch.Tensor, target: torch.Tensor,
                            taus: torch.Tensor) -> torch.Tensor:
    """Return SB3-contrib's quantile Huber loss (kappa 1, mean over all pairs)."""
    delta = target.unsqueeze(-2) - current.unsqueeze(-1)          # (B, N, N')
    abs_delta = delta.abs()
    huber = torch.where(abs_delta > 1.0, abs_delta - 0.5, 0.5 * delta ** 2)
    weight = torch.abs(taus.view(1, -1, 1) - (delta.detach() < 0).float())
    return (weight * huber).mean()


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Move the target's parameters a fraction tau towards the online ones."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1.0 - tau).add_(o, alpha=tau)


class ReferenceDiscrete:
    """QR-DQN with the CVaR-greedy (Markov) target action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], n_quantiles: int = 80,
                 alpha: float = 0.1, gamma: float = 0.999, lr: float = 7e-4,
                 tau: float = 0.005):
        self.n_actions, self.n = n_actions, n_quantiles
        self.net = mlp([obs_dim, *hidden, n_actions * n_quantiles])
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.taus = (torch.arange(n_quantiles, dtype=torch.float32) + 0.5) / n_quantiles
        self.m = max(1, int(alpha * n_quantiles))
        self.gamma, self.tau = gamma, tau

    def quantiles(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Return sorted quantiles, (B, n_actions, N)."""
        return net(obs).view(-1, self.n_actions, self.n).sort(dim=-1).values

    def train_step(self, obs, act, rew, next_obs, done, k) -> float:
        """One critic step; returns the loss."""
        with torch.no_grad():
            next_q = self.quantiles(self.target, next_obs)
            best = next_q[..., :self.m].mean(-1).argmax(-1)
            next_z = next_q[torch.arange(len(best)), best]
            target = rew.unsqueeze(-1) + self.gamma * (1.0 - done).unsqueeze(-1) * next_z
        current = self.quantiles(self.net, obs)[torch.arange(len(act)), act]
        loss = pairwise_quantile_huber(current, target, self.taus)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        polyak(self.target, self.net, self.tau)
        return loss.item()


class ReferenceContinuous:
    """A quantile critic Z(s, a) and a Gaussian actor, both updated once per step."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], low: float, high: float,
                 n_quantiles: int = 80, alpha: float = 0.2, gamma: float = 0.999,
                 lr: float = 7e-4, tau: float = 0.005):
        self.n = n_quantiles
        self.critic = mlp([obs_dim + act_dim, *hidden, n_quantiles])
        self.actor = mlp([obs_dim, *hidden, act_dim])
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.actor_opt = torch.optim.Adam([*self.actor.parameters(), self.log_std], lr=lr)
        self.taus = (torch.arange(n_quantiles, dtype=torch.float32) + 0.5) / n_quantiles
        self.m = max(1, int(alpha * n_quantiles))
        self.low, self.high = low, high
        self.scale, self.bias = (high - low) / 2, (high + low) / 2
        self.gamma, self.tau = gamma, tau

    def z(self, net: nn.Module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return sorted quantiles of Z(s, a), (B, N)."""
        return net(torch.cat([obs, act], -1)).sort(dim=-1).values

    def mean(self, net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """Return the actor's mean action inside the box."""
        return torch.tanh(net(obs)) * self.scale + self.bias

    def train_step(self, obs, act, rew, next_obs, done, k) -> float:
        """One critic and one actor step; returns the critic loss."""
        std = self.log_std.clamp(-5.0, 2.0).exp()
        with torch.no_grad():
            dist = torch.distributions.Normal(self.mean(self.actor_target, next_obs), std)
            next_act = dist.sample().clamp(self.low, self.high)
            next_z = self.z(self.critic_target, next_obs, next_act)
            target = rew.unsqueeze(-1) + self.gamma * (1.0 - done).unsqueeze(-1) * next_z
        current = self.z(self.critic, obs, act)
        critic_loss = pairwise_quantile_huber(current, target, self.taus)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        mean = self.mean(self.actor, obs)
        dist = torch.distributions.Normal(mean, std)
        sampled = dist.sample()
        with torch.no_grad():
            cvar = self.z(self.critic, obs, sampled.clamp(self.low, self.high))[:, :self.m]
            baseline = self.z(self.critic, obs, mean)[:, :self.m]
            advantage = cvar.mean(-1) - baseline.mean(-1)
        actor_loss = -(dist.log_prob(sampled).sum(-1) * advantage).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        polyak(self.critic_target, self.critic, self.tau)
        polyak(self.actor_target, self.actor, self.tau)
        return critic_loss.item()


def random_data(n: int, obs_dim: int, act_dim: int | None, n_actions: int, low: float,
                high: float, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Return (obs, act, rew, next_obs, done, k) of n random transitions."""
    g = torch.Generator().manual_seed(seed)
    act = (torch.randint(0, n_actions, (n,), generator=g) if act_dim is None
           else torch.rand(n, act_dim, generator=g) * (high - low) + low)
    return (torch.randn(n, obs_dim, generator=g), act, torch.randn(n, generator=g),
            torch.randn(n, obs_dim, generator=g), (torch.rand(n, generator=g) < 0.01).float(),
            torch.randn(n, generator=g) * 10)


def rate(step: Callable[..., object], data: tuple[torch.Tensor, ...], batch: int,
         seconds: float) -> float:
    """Return gradient updates/s of step over minibatches of data, for about `seconds`."""
    n = len(data[0])
    steps, start = 0, time.perf_counter()
    while True:
        lo = (steps * batch) % (n - batch)
        step(*[t[lo:lo + batch] for t in data])
        steps += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return steps / elapsed


def main() -> None:
    """Print updates/s of the reference and of DRLAgent.update, interleaved in rounds."""
    from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
    from mixcvar_ros.core.data.ring_buffer import ReplayBatch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=2.0, help='per measurement')
    parser.add_argument('--rounds', type=int, default=5)
    parser.add_argument('--batch', type=int, default=256)
    parser.add_argument('--threads', type=int, default=1, help='torch threads (0: default)')
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    hidden = [128, 128]
    # Sizes: RiskyLunarLander obs (8,), 4 actions, alpha 0.1; RiskyInvertedPendulum obs (4,),
    # action Box(-3, 3, (1,)), alpha 0.2 (sim_bridge.envs.make(...).observation_space).
    domains = {
        'LunarLander (discrete mkv)': dict(
            obs_dim=8, act_dim=None, n_actions=4, low=-1.0, high=1.0, alpha=0.1,
            reference=lambda: ReferenceDiscrete(8, 4, hidden, alpha=0.1),
            ours=lambda: DRLAgent(8, DRLConfig(alpha=0.1, hidden=tuple(hidden)), n_actions=4)),
        'InvertedPendulum (continuous mkv)': dict(
            obs_dim=4, act_dim=1, n_actions=0, low=-3.0, high=3.0, alpha=0.2,
            reference=lambda: ReferenceContinuous(4, 1, hidden, -3.0, 3.0, alpha=0.2),
            ours=lambda: DRLAgent(4, DRLConfig(alpha=0.2, hidden=tuple(hidden)), act_dim=1,
                                  action_low=[-3.0], action_high=[3.0])),
    }
    rows = []
    for name, spec in domains.items():
        data = random_data(20 * args.batch, spec['obs_dim'], spec['act_dim'], spec['n_actions'],
                           spec['low'], spec['high'])
        reference, ours = spec['reference'](), spec['ours']()

        def ours_step(*tensors: torch.Tensor, agent: DRLAgent = ours) -> None:
            agent.update(ReplayBatch(*tensors))

        rates: dict[str, list[float]] = {'reference': [], 'DRLAgent.update': []}
        for _ in range(args.rounds):
            rates['reference'].append(rate(reference.train_step, data, args.batch,
                                           args.seconds))
            rates['DRLAgent.update'].append(rate(ours_step, data, args.batch, args.seconds))
        rows.append((name, {key: statistics.median(v) for key, v in rates.items()}, rates))
    print(f'gradient updates/s, batch {args.batch}, hidden {hidden}, 80 quantiles, '
          f'{torch.get_num_threads()} torch thread(s); median of {args.rounds} interleaved '
          f'rounds of {args.seconds:g} s')
    print(f'{"domain":36s} {"reference":>10s} {"DRLAgent":>10s} {"ratio":>7s}   '
          'rounds (ref | ours)')
    for name, med, rates in rows:
        ratio = med['DRLAgent.update'] / med['reference']
        detail = (' '.join(f'{v:.0f}' for v in rates['reference']) + ' | '
                  + ' '.join(f'{v:.0f}' for v in rates['DRLAgent.update']))
        print(f'{name:36s} {med["reference"]:10.1f} {med["DRLAgent.update"]:10.1f} '
              f'{ratio:6.2f}x   {detail}')


if __name__ == '__main__':
    main()
