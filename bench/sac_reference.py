"""A straightforward single-file SAC (CleanRL style), the reference for SAC updates/s.

This is the SAC a user would write from CleanRL's `sac_continuous_action.py`: plain MLPs,
twin Q nets with Polyak targets, a tanh-squashed Gaussian actor (torch.distributions), the
temperature learnt towards entropy -act_dim, default torch.optim.Adam, the actor and
temperature stepped policy_frequency times every policy_frequency updates. It shares nothing
with `mixcvar_ros.core.algorithms.sac` but the sizes.

Run: ``.venv/bin/python bench/sac_reference.py`` compares gradient updates/s of the reference
and of mixcvar_ros.core.algorithms.sac.SAC on random data, interleaved in rounds;
``--env-loop --steps N --learning-starts L`` runs the reference's whole training loop on
RiskyHalfCheetah instead.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ENV_ID = 'mixcvar/RiskyHalfCheetah-v0'


class QNetwork(nn.Module):
    """Q(s, a): three Linear layers on [s, a] with ReLU between."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + act_dim, hidden[0])
        self.fc2 = nn.Linear(hidden[0], hidden[1])
        self.fc3 = nn.Linear(hidden[1], 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return Q(s, a), shape (B, 1)."""
        x = functional.relu(self.fc1(torch.cat([obs, act], 1)))
        return self.fc3(functional.relu(self.fc2(x)))


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy with mean and log-std heads."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int],
                 low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, hidden[0])
        self.fc2 = nn.Linear(hidden[0], hidden[1])
        self.fc_mean = nn.Linear(hidden[1], act_dim)
        self.fc_logstd = nn.Linear(hidden[1], act_dim)
        self.register_buffer('scale', torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer('bias', torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def get_action(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Return (action, log_prob (B, 1), mean action) with a reparameterised sample."""
        x = functional.relu(self.fc2(functional.relu(self.fc1(obs))))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = normal.rsample()
        y = torch.tanh(u)
        log_prob = normal.log_prob(u) - torch.log(self.scale * (1 - y.pow(2)) + 1e-6)
        return (y * self.scale + self.bias, log_prob.sum(1, keepdim=True),
                torch.tanh(mean) * self.scale + self.bias)


class ReferenceSAC:
    """CleanRL's SAC update, with one learning rate for every optimizer."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], low: np.ndarray,
                 high: np.ndarray, lr: float = 3e-4, gamma: float = 0.99, tau: float = 0.005,
                 policy_frequency: int = 2):
        self.actor = Actor(obs_dim, act_dim, hidden, low, high)
        self.qf1 = QNetwork(obs_dim, act_dim, hidden)
        self.qf2 = QNetwork(obs_dim, act_dim, hidden)
        self.qf1_target = copy.deepcopy(self.qf1)
        self.qf2_target = copy.deepcopy(self.qf2)
        self.q_optimizer = torch.optim.Adam(
            list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.alpha = self.log_alpha.exp().item()
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        self.gamma, self.tau, self.policy_frequency = gamma, tau, policy_frequency
        self.step = 0

    def train_step(self, obs, act, rew, next_obs, done) -> dict[str, float]:
        """One Q step, the delayed actor and temperature steps and the Polyak update."""
        with torch.no_grad():
            next_act, next_log_pi, _ = self.actor.get_action(next_obs)
            q1_next = self.qf1_target(next_obs, next_act)
            q2_next = self.qf2_target(next_obs, next_act)
            min_next = torch.min(q1_next, q2_next) - self.alpha * next_log_pi
            target = rew.flatten() + (1 - done.flatten()) * self.gamma * min_next.view(-1)
        q1 = self.qf1(obs, act).view(-1)
        q2 = self.qf2(obs, act).view(-1)
        q_loss = functional.mse_loss(q1, target) + functional.mse_loss(q2, target)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        out = {'q_loss': q_loss.item()}

        if self.step % self.policy_frequency == 0:
            for _ in range(self.policy_frequency):
                pi, log_pi, _ = self.actor.get_action(obs)
                min_q_pi = torch.min(self.qf1(obs, pi), self.qf2(obs, pi))
                actor_loss = ((self.alpha * log_pi) - min_q_pi).mean()
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                with torch.no_grad():
                    _, log_pi, _ = self.actor.get_action(obs)
                alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
                self.a_optimizer.zero_grad()
                alpha_loss.backward()
                self.a_optimizer.step()
                self.alpha = self.log_alpha.exp().item()
            out['actor_loss'] = actor_loss.item()
            out['alpha_loss'] = alpha_loss.item()

        with torch.no_grad():
            for online, target_net in ((self.qf1, self.qf1_target), (self.qf2, self.qf2_target)):
                for param, target_param in zip(online.parameters(), target_net.parameters()):
                    target_param.data.copy_(self.tau * param.data
                                            + (1 - self.tau) * target_param.data)
        self.step += 1
        return out


class ReferenceBuffer:
    """A numpy ring of transitions sampled uniformly with replacement."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int = 0):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, act, rew, done) -> None:
        """Store one transition."""
        i = self.pos
        self.obs[i], self.next_obs[i], self.act[i] = obs, next_obs, act
        self.rew[i], self.done[i] = rew, done
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int) -> tuple[torch.Tensor, ...]:
        """Return (obs, act, rew, next_obs, done) of n random transitions."""
        idx = self.rng.integers(0, self.size, n)
        return tuple(torch.as_tensor(a[idx])
                     for a in (self.obs, self.act, self.rew, self.next_obs, self.done))


def random_batches(count: int, batch: int, obs_dim: int, act_dim: int,
                   seed: int = 0) -> list[tuple[torch.Tensor, ...]]:
    """Return count random minibatches (obs, act, rew, next_obs, done)."""
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(batch, obs_dim, generator=g),
             torch.rand(batch, act_dim, generator=g) * 2 - 1,
             torch.randn(batch, generator=g), torch.randn(batch, obs_dim, generator=g),
             (torch.rand(batch, generator=g) < 0.01).float()) for _ in range(count)]


def updates_per_second(update, batches: list, updates: int) -> float:
    """Return updates/s of `updates` calls of update(batch), cycling through batches."""
    start = time.perf_counter()
    for i in range(updates):
        update(batches[i % len(batches)])
    return updates / (time.perf_counter() - start)


def compare_updates(args: argparse.Namespace) -> None:
    """Print updates/s of the reference and of core.algorithms.sac.SAC, interleaved in rounds."""
    from mixcvar_ros.core.data.ring_buffer import ReplayBatch
    from mixcvar_ros.core.algorithms.sac import SAC, SACConfig

    low, high = -np.ones(args.act_dim), np.ones(args.act_dim)
    torch.manual_seed(0)
    ref = ReferenceSAC(args.obs_dim, args.act_dim, args.hidden, low, high)
    ours = SAC(args.obs_dim, args.act_dim, low, high,
               SACConfig(hidden=tuple(args.hidden), batch_size=args.batch))
    plain = random_batches(8, args.batch, args.obs_dim, args.act_dim)
    ours_batches = [ReplayBatch(*b, torch.zeros(args.batch)) for b in plain]
    runners = {'reference': (lambda b: ref.train_step(*b), plain),
               'core.algorithms.sac': (ours.update, ours_batches)}
    for update, batches in runners.values():
        updates_per_second(update, batches, 10)   # warm-up
    rows = []
    print(f'SAC gradient updates/s: obs {args.obs_dim}, act {args.act_dim}, hidden '
          f'{args.hidden}, batch {args.batch}, {torch.get_num_threads()} torch thread(s)')
    print(f'{"round":>5} {"reference":>10} {"core.algorithms.sac":>10} {"ratio":>7}')
    for r in range(args.rounds):
        rates = {name: updates_per_second(update, batches, args.updates)
                 for name, (update, batches) in runners.items()}
        rows.append(rates['core.algorithms.sac'] / rates['reference'])
        print(f'{r + 1:>5} {rates["reference"]:>10.1f} {rates["core.algorithms.sac"]:>10.1f} '
              f'{rows[-1]:>7.3f}')
    print(f'ours/reference: median {statistics.median(rows):.3f} '
          f'(min {min(rows):.3f}, max {max(rows):.3f})')


def env_loop(args: argparse.Namespace) -> None:
    """Run the reference training loop on RiskyHalfCheetah and print env steps/s."""
    from sim_bridge.envs import make

    env = make(ENV_ID)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    torch.manual_seed(args.seed)
    env.action_space.seed(args.seed)
    agent = ReferenceSAC(obs_dim, act_dim, args.hidden, low, high)
    buffer = ReferenceBuffer(max(args.steps, 1), obs_dim, act_dim, args.seed)
    obs, _ = env.reset(seed=args.seed)
    episode_return, returns = 0.0, []
    start = time.perf_counter()
    learn_start = start
    for step in range(args.steps):
        if step == args.learning_starts:
            learn_start = time.perf_counter()
        if step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = agent.actor.get_action(torch.as_tensor(obs[None], dtype=torch.float32)
                                                )[0][0].numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # Bootstrap through time-limit truncation: only true terminations are stored as done.
        buffer.add(obs, next_obs, action, reward, float(terminated))
        episode_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            returns.append(episode_return)
            episode_return = 0.0
            obs, _ = env.reset()
        if step >= args.learning_starts:
            agent.train_step(*buffer.sample(args.batch))
    end = time.perf_counter()
    learning = args.steps - min(args.learning_starts, args.steps)
    print(f'reference SAC on {ENV_ID}: {args.steps} env steps, learning starts at '
          f'{args.learning_starts}, batch {args.batch}, hidden {args.hidden}, '
          f'{torch.get_num_threads()} torch thread(s)')
    print(f'  all steps: {args.steps / (end - start):,.1f} env steps/s')
    if args.learning_starts > 0:
        print(f'  random-action steps: '
              f'{min(args.learning_starts, args.steps) / (learn_start - start):,.1f} '
              f'env steps/s')
    if learning > 0:
        print(f'  steps with one update each: {learning / (end - learn_start):,.1f} '
              f'env steps/s')
    if returns:
        print(f'  {len(returns)} episodes, last return {returns[-1]:.1f}')


def main() -> None:
    """Compare updates/s with core.algorithms.sac (default) or run the reference env loop."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--obs-dim', type=int, default=18)
    parser.add_argument('--act-dim', type=int, default=6)
    parser.add_argument('--hidden', type=int, nargs=2, default=[256, 256])
    parser.add_argument('--batch', type=int, default=256)
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--updates', type=int, default=300, help='updates per round and side')
    parser.add_argument('--threads', type=int, default=1, help='torch threads (0: default)')
    parser.add_argument('--env-loop', action='store_true',
                        help='run the reference training loop on RiskyHalfCheetah')
    parser.add_argument('--steps', type=int, default=2000, help='env steps of --env-loop')
    parser.add_argument('--learning-starts', type=int, default=1000)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.env_loop:
        env_loop(args)
    else:
        compare_updates(args)


if __name__ == '__main__':
    main()
