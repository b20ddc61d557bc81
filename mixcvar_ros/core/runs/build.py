"""What an experiment config builds: the policy, pi_neutral's learner, the off-policy agent."""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np
import torch
from torch import nn

from mixcvar_ros.core.algorithms.device import CPU
from mixcvar_ros.core.algorithms.dqn import DQN, DQNStats
from mixcvar_ros.core.algorithms.iql import IQL, IQLStats
from mixcvar_ros.core.algorithms.pg import ALGORITHMS as EPISODIC
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import OFF_POLICY, ExperimentConfig
from mixcvar_ros.core.models.networks import TabularValue, ValueNet
from mixcvar_ros.core.models.policies import (
    CategoricalMixturePolicy, CategoricalMLPPolicy, GaussianMixturePolicy, GaussianMLPPolicy,
    Policy, TabularMixturePolicy, TabularSoftmaxPolicy,
)
from mixcvar_ros.core.runs.checkpoint import load_checkpoint
from mixcvar_ros.core.runs.hooks import EnvHooks

# The weights the policy node needs, by algorithm: SAC's actor, or the DRL acting module.
ACTING_COMPONENT = {'sac': 'sac_actor', 'drl_mkv': 'drl_acting', 'drl_lim': 'drl_acting'}


def build_policy(cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space) -> tuple[Policy, torch.nn.Module | None]:
    """Return the policy for the config's algorithm and spaces, and REINFORCE's value net."""
    mix = cfg.algorithm == 'mix'
    hidden = tuple(cfg.hidden_sizes)
    if isinstance(obs_space, gymnasium.spaces.Discrete):
        n_states, n_actions = int(obs_space.n), int(act_space.n)
        policy: Policy = (TabularMixturePolicy(n_states, n_actions) if mix
                          else TabularSoftmaxPolicy(n_states, n_actions))
        value = TabularValue(n_states)
    else:
        obs_dim = int(np.prod(obs_space.shape))
        value = ValueNet(obs_dim, hidden, cfg.activation)
        if isinstance(act_space, gymnasium.spaces.Discrete):
            kind = CategoricalMixturePolicy if mix else CategoricalMLPPolicy
            policy = kind(obs_dim, int(act_space.n), hidden, cfg.activation)
        else:
            kind = GaussianMixturePolicy if mix else GaussianMLPPolicy
            policy = kind(obs_dim, int(np.prod(act_space.shape)), hidden,
                          act_space.low.tolist(), act_space.high.tolist(), cfg.init_log_std,
                          cfg.activation)
    return policy, (value if cfg.algorithm == 'reinforce' else None)


def install_fixed_neutral(policy: Policy, cfg: ExperimentConfig,
                          hooks: EnvHooks | None) -> None:
    """Put a fixed pi_neutral into a MIX policy: the maze's precomputed one or a checkpoint.

    With neutral_source 'iql' (or a plain policy) nothing happens: IQL's weights arrive later.
    """
    if cfg.algorithm != 'mix':
        return
    if cfg.neutral_source == 'maze_precomputed':
        if hooks is None:
            raise CoreInputError('neutral_source maze_precomputed needs the environment '
                                 'hooks (the maze\'s value iteration)')
        policy.set_neutral(hooks.neutral_table(cfg.neutral_temperature, cfg.gamma))
    elif cfg.neutral_source == 'checkpoint':
        load_checkpoint(cfg.neutral_checkpoint, policy.neutral, 'pi_neutral')


def make_neutral_learner(cfg: ExperimentConfig, obs_space: gymnasium.Space,
                         act_space: gymnasium.Space) -> IQL | DQN:
    """Return pi_neutral's learner for the spaces: IQL, or DQN for neutral_source dqn.

    Its networks are on cfg.device (CoreInputError if that is cuda and there is none).
    """
    obs_dim = int(np.prod(obs_space.shape))
    device = cfg.torch_device()
    if cfg.neutral_source == 'dqn':
        return DQN(obs_dim, int(act_space.n), cfg.dqn_config(), device)
    if isinstance(act_space, gymnasium.spaces.Discrete):
        return IQL(obs_dim, cfg.iql_config(), n_actions=int(act_space.n), device=device)
    return IQL(obs_dim, cfg.iql_config(), act_dim=int(np.prod(act_space.shape)),
               action_low=act_space.low.tolist(), action_high=act_space.high.tolist(),
               device=device)


def loss_text(stats: IQLStats | DQNStats) -> str:
    """Return one line of a pi_neutral update's step count and mean losses."""
    return ', '.join(f'{k} {v:.4g}' for k, v in dataclasses.asdict(stats).items())


def supported_algorithms(obs_space: gymnasium.Space,
                         act_space: gymnasium.Space) -> tuple[str, ...]:
    """Return the algorithms that can run on these spaces (SAC: continuous actions only)."""
    if isinstance(obs_space, gymnasium.spaces.Discrete):
        return EPISODIC                 # tabular states: the maze's episodic learners
    if isinstance(act_space, gymnasium.spaces.Discrete):
        return EPISODIC + ('drl_mkv', 'drl_lim')
    return EPISODIC + OFF_POLICY


def check_supported(cfg: ExperimentConfig, obs_space: gymnasium.Space,
                    act_space: gymnasium.Space) -> None:
    """Refuse an algorithm the domain cannot run, listing what it supports."""
    supported = supported_algorithms(obs_space, act_space)
    if cfg.algorithm not in supported:
        raise CoreInputError(f'algorithm {cfg.algorithm!r} cannot run on {cfg.experiment} '
                             f'({cfg.env_id}); it supports {", ".join(supported)}')


def build_agent(cfg: ExperimentConfig, obs_space: gymnasium.Space,
                act_space: gymnasium.Space, device: torch.device = CPU):
    """Return the SAC or DRL agent of the config, for these spaces, with networks on device.

    The learner passes cfg.torch_device(); an acting agent (the policy node's) stays on the CPU.
    """
    check_supported(cfg, obs_space, act_space)
    obs_dim = int(np.prod(obs_space.shape))
    hidden = tuple(cfg.hidden_sizes)
    if cfg.algorithm == 'sac':
        from mixcvar_ros.core.algorithms.sac import SAC, SACConfig
        return SAC(obs_dim, int(np.prod(act_space.shape)), act_space.low.tolist(),
                   act_space.high.tolist(), SACConfig(
                       gamma=cfg.gamma, lr=cfg.sac_lr, hidden=hidden,
                       batch_size=cfg.replay_batch_size, tau=cfg.target_tau), seed=cfg.seed,
                   device=device)
    from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
    lim = cfg.algorithm == 'drl_lim'
    config = DRLConfig(
        variant='lim' if lim else 'mkv', alpha=cfg.alpha, gamma=cfg.gamma,
        lr=cfg.drl_lim_lr if lim else cfg.drl_mkv_lr, actor_lr=cfg.drl_actor_lr,
        hidden=hidden, n_quantiles=cfg.n_quantiles, batch_size=cfg.replay_batch_size,
        target_every=cfg.target_every, tau=cfg.target_tau, eps_start=cfg.eps_start,
        eps_end=cfg.eps_end, eps_steps=cfg.eps_steps, k0_mode=cfg.k0_mode,
        actor_gradient=cfg.actor_gradient)
    if isinstance(act_space, gymnasium.spaces.Discrete):
        return DRLAgent(obs_dim, config, n_actions=int(act_space.n), device=device)
    return DRLAgent(obs_dim, config, act_dim=int(np.prod(act_space.shape)),
                    action_low=act_space.low.tolist(), action_high=act_space.high.tolist(),
                    device=device)


def acting_module(agent) -> nn.Module:
    """Return the module the policy node loads: SAC's actor or the DRL acting module."""
    return agent.acting if hasattr(agent, 'acting') else agent.actor
