"""A straightforward single-file IQL (CORL style), the reference for IQL gradient steps/s.

This is the IQL a user would copy from CORL (Tarasov et al., `algorithms/offline/iql.py`):
plain MLPs, twin Q with a Polyak target, an expectile-regressed V and an advantage-weighted
Gaussian actor with a state-independent log-std and a tanh-squashed mean, three Adam
optimisers, one V, actor and Q step per minibatch. It shares nothing with
`mixcvar_ros.core.algorithms.iql` except the sizes, so `bench/throughput.py` can compare gradient
steps/s of the two on the same networks (hidden sizes) and batch size.

Run alone: ``.venv/bin/python bench/iql_reference.py [--hidden 256 256] [--batch 256]``
prints the reference's gradient steps/s on random data.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from torch import nn
from torch.nn import functional


def mlp(dims: list[int], squeeze: bool = False) -> nn.Sequential:
    """Return Linear-ReLU layers through dims (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 2):
        layers += [nn.Linear(dims[i], dims[i + 1]), nn.ReLU()]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    """Two Q(s, a) MLPs."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.q1 = mlp([obs_dim + act_dim, *hidden, 1])
        self.q2 = mlp([obs_dim + act_dim, *hidden, 1])

    def both(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return both Q values, shape (B,) each."""
        sa = torch.cat([obs, act], 1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return min(Q1, Q2)."""
        return torch.min(*self.both(obs, act))


class GaussianPolicy(nn.Module):
    """N(tanh(MLP(s)), exp(log_std)) with a state-independent log-std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim])
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        mean = torch.tanh(self.net(obs))
        std = self.log_std.clamp(-20.0, 2.0).exp()
        return torch.distributions.Normal(mean, std).log_prob(act).sum(-1)


class ReferenceIQL:
    """CORL's ImplicitQLearning, reduced to its update."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], lr: float = 3e-4,
                 gamma: float = 0.99, tau: float = 0.005, expectile: float = 0.8,
                 beta: float = 2.0, exp_adv_max: float = 100.0):
        self.q = TwinQ(obs_dim, act_dim, hidden)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.v = mlp([obs_dim, *hidden, 1])
        self.actor = GaussianPolicy(obs_dim, act_dim, hidden)
        self.q_opt = torch.optim.Adam(self.q.parameters(), lr=lr)
        self.v_opt = torch.optim.Adam(self.v.parameters(), lr=lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.gamma, self.tau, self.expectile = gamma, tau, expectile
        self.beta, self.exp_adv_max = beta, exp_adv_max

    def train_step(self, obs, act, rew, next_obs, done) -> dict[str, float]:
        """One V, actor and Q step (CORL's order: V, Q, policy; the costs are the same)."""
        with torch.no_grad():
            target_q = self.q_target(obs, act)
            next_v = self.v(next_obs).squeeze(-1)
        v = self.v(obs).squeeze(-1)
        adv = target_q - v
        weight = torch.abs(self.expectile - (adv < 0).float())
        v_loss = (weight * adv.pow(2)).mean()
        self.v_opt.zero_grad(set_to_none=True)
        v_loss.backward()
        self.v_opt.step()

        targets = rew + (1.0 - done) * self.gamma * next_v
        q1, q2 = self.q.both(obs, act)
        q_loss = (functional.mse_loss(q1, targets) + functional.mse_loss(q2, targets)) / 2
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()
        with torch.no_grad():
            for target, online in zip(self.q_target.parameters(), self.q.parameters()):
                target.mul_(1.0 - self.tau).add_(online, alpha=self.tau)

        exp_adv = torch.exp(self.beta * adv.detach()).clamp(max=self.exp_adv_max)
        actor_loss = -(exp_adv * self.actor.log_prob(obs, act)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        return {'v_loss': v_loss.item(), 'q_loss': q_loss.item(),
                'actor_loss': actor_loss.item()}


def random_batch(n: int, obs_dim: int, act_dim: int,
                 seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Return (obs, act, rew, next_obs, done) of n random transitions."""
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, obs_dim, generator=g),
            torch.rand(n, act_dim, generator=g) * 2 - 1,
            torch.randn(n, generator=g), torch.randn(n, obs_dim, generator=g),
            (torch.rand(n, generator=g) < 0.01).float())


def steps_per_second(agent: ReferenceIQL, data: tuple[torch.Tensor, ...], batch: int,
                     seconds: float) -> float:
    """Return gradient steps/s over minibatches of data, for about `seconds`."""
    n = len(data[0])
    steps, start = 0, time.perf_counter()
    while True:
        rows = slice((steps * batch) % (n - batch), (steps * batch) % (n - batch) + batch)
        agent.train_step(*[t[rows] for t in data])
        steps += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return steps / elapsed


def main() -> None:
    """Print the reference's gradient steps/s on random data."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--obs-dim', type=int, default=18)
    parser.add_argument('--act-dim', type=int, default=6)
    parser.add_argument('--hidden', type=int, nargs='+', default=[256, 256])
    parser.add_argument('--batch', type=int, default=256)
    parser.add_argument('--seconds', type=float, default=3.0)
    parser.add_argument('--threads', type=int, default=1, help='torch threads (0: default)')
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    agent = ReferenceIQL(args.obs_dim, args.act_dim, args.hidden)
    data = random_batch(20 * args.batch, args.obs_dim, args.act_dim)
    rate = steps_per_second(agent, data, args.batch, args.seconds)
    print(f'reference IQL: {rate:,.0f} gradient steps/s (hidden {args.hidden}, batch '
          f'{args.batch}, {torch.get_num_threads()} torch thread(s))')


if __name__ == '__main__':
    main()
