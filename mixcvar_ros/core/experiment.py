"""Experiments: the paper's domains, their hyperparameters, and the risk-averse measure of each.

An ExperimentConfig is the flat set of values every node of a run shares or needs; the ROS
nodes declare one parameter per field (with the description given here) and the params YAML of
each domain in config/ holds the appendix's values. Loading a domain's YAML gives the defaults;
explicit overrides win.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.device import DEVICES, resolve_device
from mixcvar_ros.core.algorithms.dqn import TARGETS as DQN_TARGETS, DQNConfig
from mixcvar_ros.core.algorithms.drl import ACTOR_GRADIENTS, K0_MODES
from mixcvar_ros.core.algorithms.iql import IQLConfig
from mixcvar_ros.core.models.networks import ACTIVATIONS
from mixcvar_ros.core.algorithms.optim import OPTIMIZERS
from mixcvar_ros.core.algorithms.pg import ALGORITHMS, PGConfig

NEUTRAL_SOURCES = ('maze_precomputed', 'iql', 'dqn', 'checkpoint')
# pi_neutral learned from the run's own transitions by the iql node (core.algorithms.iql,
# core.algorithms.dqn).
LEARNED_NEUTRAL = ('iql', 'dqn')
# Domains with discrete actions and feature observations: DQN's softmax(Q/T) fits them.
DQN_DOMAINS = ('lunar_lander', 'driving')
# Learners that take a gradient step per env step from a replay buffer (core.runs.offpolicy).
OFF_POLICY = ('sac', 'drl_mkv', 'drl_lim')

# Parameters a running learner applies from its next update on; every other one is read-only.
LIVE_PARAMETERS = frozenset({'lr', 'alpha', 'batch_size', 'max_updates', 'checkpoint_every',
                             'iql_every', 'iql_lr', 'max_grad_norm'})


def _rate(flags: Sequence[bool]) -> float:
    return float(np.mean(flags)) if len(flags) else float('nan')


def maze_long_path_rate(episodes: Sequence[Episode]) -> float:
    """Return the fraction of risk-averse maze episodes (up first, reach G, <= 14 moves)."""
    return _rate([bool(e.info.get('risk_averse', False)) for e in episodes])


def left_landing_rate(episodes: Sequence[Episode]) -> float:
    """Return the fraction of LunarLander episodes that landed left of the pad centre."""
    return _rate([e.info.get('landing_side') == 'left' for e in episodes])


def safe_region_rate(episodes: Sequence[Episode]) -> float:
    """Return the fraction of steps spent outside the noisy region (pendulum: X <= 0.04)."""
    steps = sum(e.length for e in episodes)
    noisy = sum(int(e.info.get('noisy_steps', 0)) for e in episodes)
    return 1.0 - noisy / steps if steps else float('nan')


def collision_free_rate(episodes: Sequence[Episode]) -> float:
    """Return the fraction of Driving Game episodes without a collision with the leader."""
    return _rate([float(e.info.get('collisions', 0.0)) == 0.0 for e in episodes])


def positive_final_x_rate(episodes: Sequence[Episode]) -> float:
    """Return the fraction of episodes that end at X > 0, away from the noisy region X < -3."""
    return _rate([float(e.info.get('final_x', 0.0)) > 0.0 for e in episodes])


@dataclass(frozen=True)
class Domain:
    """One of the paper's domains."""

    env_id: str
    risk_averse_rate: Callable[[Sequence[Episode]], float]
    risk_averse_meaning: str
    off_policy_env_steps: int = 0     # the appendix's env-step budget of SAC / DRL (0: none)
    # Env kwargs of the evaluation test set over the training ones (Driving: CeSoR's mid 0.2).
    test_env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    contexts: bool = False            # reset options choose each episode's world (CeSoR)


DOMAINS: dict[str, Domain] = {
    'maze': Domain('mixcvar/RiskyMaze-v0', maze_long_path_rate,
                   'long-path rate: first move up, reaches G, <= 14 moves'),
    'lunar_lander': Domain('mixcvar/RiskyLunarLander-v0', left_landing_rate,
                           'left-landing rate', 2_000_000),
    'inverted_pendulum': Domain('mixcvar/RiskyInvertedPendulum-v0', safe_region_rate,
                                'fraction of steps at X <= 0.04', 1_000_000),
    'half_cheetah': Domain('mixcvar/RiskyHalfCheetah-v0', positive_final_x_rate,
                           'fraction of episodes ending at X > 0', 1_000_000),
    'ant': Domain('mixcvar/RiskyAnt-v0', positive_final_x_rate,
                  'fraction of episodes ending at X > 0', 1_000_000),
    'driving': Domain('mixcvar/DrivingGame-v0', collision_free_rate,
                      'fraction of episodes without a collision',
                      test_env_kwargs={'mid_ratio': 0.2}, contexts=True),
}
RISK_SCHEDULES = ('none', 'soft')
EPISODE_SAMPLERS = ('original', 'cross_entropy')


def meta(description: str, **constraints: Any) -> dict[str, Any]:
    """Attach a parameter description (and ranges / choices / read_only) to a field."""
    return {'description': description, **constraints}


@dataclass
class ExperimentConfig:
    """Everything a run needs; one ROS parameter per field."""

    experiment: str = field(default='maze', metadata=meta(
        'paper domain whose params YAML gives the defaults', choices=tuple(DOMAINS),
        read_only=True))
    env: str = field(default='', metadata=meta(
        'gymnasium id of the environment; empty = the domain\'s', read_only=True))
    noise_mode: str = field(default='', metadata=meta(
        'region noise of the MuJoCo envs: entry | per_step; empty = env default',
        choices=('', 'entry', 'per_step'), read_only=True))
    seed: int = field(default=0, metadata=meta('seed of envs, policy sampling and networks',
                                               min=0, max=2**31 - 1, read_only=True))
    num_envs: int = field(default=0, metadata=meta(
        'environments stepped together (B); 0 = batch_size (off-policy: 1)', min=0, max=1024,
        read_only=True))
    batch_size: int = field(default=50, metadata=meta(
        'episodes per policy-gradient update (N)', min=1, max=100000))
    alpha: float = field(default=0.1, metadata=meta('CVaR level of the objective',
                                                    min=1e-6, max=1.0))
    gamma: float = field(default=0.999, metadata=meta('discount of R(tau) and of IQL',
                                                      min=1e-6, max=1.0, read_only=True))
    algorithm: str = field(default='mix', metadata=meta(
        'learner: episodic mix | cvar_pg | reinforce, or off-policy sac | drl_mkv | drl_lim',
        choices=ALGORITHMS + OFF_POLICY, read_only=True))
    lr: float = field(default=1e-2, metadata=meta(
        'policy learning rate (pi_adj and w for mix)', min=1e-9, max=10.0))
    value_lr: float = field(default=1e-1, metadata=meta(
        'REINFORCE baseline learning rate (appendix: 10x lr)', min=1e-9, max=10.0, read_only=True))
    optimizer: str = field(default='sgd', metadata=meta(
        'optimizer of the policy-gradient step: adam | sgd', choices=OPTIMIZERS, read_only=True))
    hidden_sizes: list[int] = field(default_factory=lambda: [128, 128], metadata=meta(
        'hidden layer sizes of every network (ignored by the tabular maze)', read_only=True))
    activation: str = field(default='relu', metadata=meta(
        'hidden activation of every episodic and IQL network: relu | tanh (Driving)',
        choices=tuple(ACTIVATIONS), read_only=True))
    device: str = field(default='cpu', metadata=meta(
        'torch device of the networks that train: the off-policy agents (sac, drl_mkv, '
        'drl_lim) and pi_neutral\'s IQL or DQN; the episodic policy-gradient learner and '
        'every acting policy stay on the cpu; cuda needs torch.cuda.is_available()',
        choices=DEVICES, read_only=True))
    init_log_std: float = field(default=0.0, metadata=meta(
        'initial log-std of Gaussian policies', min=-5.0, max=2.0, read_only=True))
    max_grad_norm: float = field(default=0.0, metadata=meta(
        'clip the policy gradient to this norm; 0 = off (paper)', min=0.0, max=1e9))
    max_updates: int = field(default=200, metadata=meta(
        'the run stops by itself after this many policy updates (episodic learners)',
        min=1, max=10**9))
    max_env_steps: int = field(default=0, metadata=meta(
        'the run stops once this many env steps are consumed (every learner; the episodic '
        'ones after the update that reaches it); 0 = none (off-policy: the paper\'s budget)',
        min=0, max=10**12, read_only=True))
    neutral_source: str = field(default='maze_precomputed', metadata=meta(
        'where pi_neutral comes from: maze_precomputed | iql | dqn | checkpoint',
        choices=NEUTRAL_SOURCES, read_only=True))
    neutral_temperature: float = field(default=0.1, metadata=meta(
        'temperature T of a softmax(Q/T) pi_neutral: the maze\'s Q* or DQN\'s Q',
        min=1e-4, max=100.0, read_only=True))
    dqn_target: str = field(default='max', metadata=meta(
        'DQN\'s bootstrap: max (Mnih et al. 2015) | double (van Hasselt et al. 2016: Q picks '
        'the next action, the target Q values it)', choices=DQN_TARGETS, read_only=True))
    neutral_pretrain_episodes: int = field(default=0, metadata=meta(
        'a learned pi_neutral is trained after every batch of the first K episodes while '
        'pi_adj and w stay fixed, then fixed itself while they learn (appendix: 3000 with '
        'dqn); 0 = off: trained every iql_every updates throughout',
        min=0, max=10**9, read_only=True))
    neutral_checkpoint: str = field(default='', metadata=meta(
        'safetensors file of a pre-trained pi_neutral (neutral_source: checkpoint)',
        read_only=True))
    iql_every: int = field(default=50, metadata=meta(
        'IQL update frequency C, in policy updates', min=1, max=10**6))
    iql_lr: float = field(default=1e-4, metadata=meta('IQL learning rate (Q, V, actor)',
                                                      min=1e-9, max=10.0))
    iql_expectile: float = field(default=0.8, metadata=meta('IQL expectile eta',
                                                            min=0.01, max=0.99, read_only=True))
    iql_beta: float = field(default=1.0, metadata=meta('IQL temperature beta',
                                                       min=1e-3, max=1e3, read_only=True))
    iql_batch_size: int = field(default=256, metadata=meta('IQL minibatch size',
                                                           min=1, max=65536, read_only=True))
    iql_transitions: int = field(default=200000, metadata=meta(
        'transitions sampled per IQL update (appendix: 2e5)', min=1, max=10**9, read_only=True))
    learning_starts: int = field(default=5000, metadata=meta(
        'off-policy: env steps of uniformly random actions before the first update',
        min=0, max=10**9, read_only=True))
    updates_per_step: int = field(default=1, metadata=meta(
        'off-policy: gradient updates per env step after learning_starts', min=1, max=64,
        read_only=True))
    weights_every_steps: int = field(default=1, metadata=meta(
        'off-policy: the acting weights lag the learner by at most this many env steps',
        min=1, max=10**6, read_only=True))
    log_every_steps: int = field(default=1000, metadata=meta(
        'off-policy: a metrics row (and checkpoints) every this many env steps, and at the '
        'end', min=1, max=10**9, read_only=True))
    state_every_steps: int = field(default=10_000, metadata=meta(
        'off-policy: save the resume state (networks, optimisers, new transitions) at the '
        'first metrics row after every this many env steps', min=1, max=10**9,
        read_only=True))
    replay_size: int = field(default=1_000_000, metadata=meta(
        'off-policy: replay buffer capacity in transitions (CleanRL: 1e6)', min=1,
        max=10**8, read_only=True))
    replay_batch_size: int = field(default=256, metadata=meta(
        'off-policy: minibatch of one gradient update (CleanRL: 256)', min=1, max=65536,
        read_only=True))
    sac_lr: float = field(default=3e-4, metadata=meta(
        'SAC: learning rate of actor, Q nets and temperature (the paper\'s single rate)',
        min=1e-9, max=10.0, read_only=True))
    drl_mkv_lr: float = field(default=7e-4, metadata=meta(
        'DRL-mkv: critic learning rate (appendix, per domain)', min=1e-9, max=10.0,
        read_only=True))
    drl_lim_lr: float = field(default=1e-3, metadata=meta(
        'DRL-lim: critic learning rate (appendix, per domain)', min=1e-9, max=10.0,
        read_only=True))
    drl_actor_lr: float = field(default=0.0, metadata=meta(
        'DRL continuous actor learning rate; 0 = the critic\'s (paper silent)', min=0.0,
        max=10.0, read_only=True))
    n_quantiles: int = field(default=80, metadata=meta(
        'DRL: quantiles of the critic (appendix: 80)', min=1, max=1024, read_only=True))
    target_tau: float = field(default=0.005, metadata=meta(
        'off-policy: Polyak rate of the target networks (1 = hard copy)', min=1e-6, max=1.0,
        read_only=True))
    target_every: int = field(default=1, metadata=meta(
        'DRL: update the target critic every this many gradient updates', min=1, max=10**7,
        read_only=True))
    eps_start: float = field(default=1.0, metadata=meta(
        'DRL discrete: epsilon-greedy, linear from eps_start...', min=0.0, max=1.0,
        read_only=True))
    eps_end: float = field(default=0.05, metadata=meta(
        '...to eps_end...', min=0.0, max=1.0, read_only=True))
    eps_steps: int = field(default=100_000, metadata=meta(
        '...over this many env steps', min=1, max=10**9, read_only=True))
    k0_mode: str = field(default='var', metadata=meta(
        'DRL-lim: initial tracking variable, VaR (Lim & Malik) | cvar (the paper\'s text)',
        choices=K0_MODES, read_only=True))
    actor_gradient: str = field(default='likelihood', metadata=meta(
        'DRL continuous actor: likelihood (the paper\'s formula) | dpg',
        choices=ACTOR_GRADIENTS, read_only=True))
    risk_schedule: str = field(default='none', metadata=meta(
        'CVaR level of the updates: none (alpha throughout) | soft (SoR: from '
        'soft_risk_start down to alpha over soft_risk_fraction of max_updates)',
        choices=RISK_SCHEDULES, read_only=True))
    soft_risk_start: float = field(default=1.0, metadata=meta(
        'SoR: the level alpha\' starts at (CeSoR\'s code: 1.0; the paper\'s text: 0.8)',
        min=1e-6, max=1.0, read_only=True))
    soft_risk_fraction: float = field(default=0.8, metadata=meta(
        'SoR: share of max_updates by which alpha\' reaches alpha (CeSoR\'s code: 0.8)',
        min=0.0, max=1.0, read_only=True))
    episode_sampler: str = field(default='original', metadata=meta(
        'what each episode\'s world is drawn from: original (the env\'s) | cross_entropy '
        '(CeSoR\'s sampler over the leader\'s manoeuvres; Driving only)',
        choices=EPISODE_SAMPLERS, read_only=True))
    ce_reference_fraction: float = field(default=0.2, metadata=meta(
        'CeSoR: share of each batch drawn from the original distribution (n_orig)',
        min=0.0, max=0.99, read_only=True))
    ce_alpha: float = field(default=0.2, metadata=meta(
        'CeSoR: level of the sampler\'s own elite set before the reference share',
        min=0.01, max=0.99, read_only=True))
    ce_w_clip: float = field(default=5.0, metadata=meta(
        'CeSoR: importance weights clipped to [1/w_clip, w_clip]', min=1.0, max=1e9,
        read_only=True))
    episode_len_curriculum: str = field(default='off', metadata=meta(
        'Driving: episode length 6 s -> 30 s over the first half of the training episodes, '
        'as CeSoR\'s code does (the paper never mentions it): off | cesor',
        choices=('off', 'cesor'), read_only=True))
    lr_decay_every: int = field(default=0, metadata=meta(
        'multiply the policy lr by lr_decay_factor every this many updates (CeSoR\'s '
        'StepLR(100, 0.5); the paper never mentions it); 0 = off', min=0, max=10**9,
        read_only=True))
    lr_decay_factor: float = field(default=0.5, metadata=meta(
        'the factor of lr_decay_every', min=1e-6, max=1.0, read_only=True))
    keep_best: str = field(default='off', metadata=meta(
        'also keep checkpoints/best_policy.safetensors, the policy of the evaluation '
        '(eval_every) with the highest CVaR, which --evaluate then uses (CeSoR\'s model '
        'selection; the paper never mentions it): off | eval_cvar',
        choices=('off', 'eval_cvar'), read_only=True))
    eval_every: int = field(default=0, metadata=meta(
        'episodic learners: every this many updates, roll out the fixed test set with the '
        'policy sampled and greedy and, for MIX, with pi_neutral alone and pi_adj alone, '
        'never learned from (eval.csv); 0 = off', min=0, max=10**9, read_only=True))
    eval_episodes: int = field(default=10, metadata=meta(
        'episodes per policy of each evaluation: the same fixed test set every time',
        min=1, max=100000, read_only=True))
    checkpoint_every: int = field(default=50, metadata=meta(
        'write safetensors checkpoints every this many updates (and at the end)',
        min=1, max=10**9))
    run_dir: str = field(default='', metadata=meta(
        'run directory (metrics.csv, checkpoints/, plots/); empty = runs/<experiment>-<time>',
        read_only=True))

    def __post_init__(self) -> None:
        """Validate the fields that ranges alone do not cover."""
        check_fields(self)

    @property
    def domain(self) -> Domain:
        """Return the Domain of this experiment."""
        return DOMAINS[self.experiment]

    @property
    def env_id(self) -> str:
        """Return the environment id (the domain's unless env overrides it)."""
        return self.env or self.domain.env_id

    @property
    def off_policy(self) -> bool:
        """Return True for a learner that updates from a replay buffer every env step."""
        return self.algorithm in OFF_POLICY

    @property
    def env_step_budget(self) -> int:
        """Return the env steps after which the run stops (0: no such limit)."""
        if self.max_env_steps or not self.off_policy:
            return self.max_env_steps
        return self.domain.off_policy_env_steps

    @property
    def slots(self) -> int:
        """Return B, the number of environments stepped together."""
        return self.num_envs or (1 if self.off_policy else self.batch_size)

    def pg_config(self) -> PGConfig:
        """Return the policy-gradient learner's config."""
        return PGConfig(algorithm=self.algorithm, alpha=self.alpha, lr=self.lr,
                        value_lr=self.value_lr, optimizer=self.optimizer, gamma=self.gamma,
                        max_grad_norm=self.max_grad_norm)

    def iql_config(self) -> IQLConfig:
        """Return IQL's config."""
        return IQLConfig(gamma=self.gamma, expectile=self.iql_expectile, beta=self.iql_beta,
                         lr=self.iql_lr, hidden=tuple(self.hidden_sizes),
                         activation=self.activation,
                         batch_size=self.iql_batch_size,
                         transitions_per_update=self.iql_transitions)

    def dqn_config(self) -> DQNConfig:
        """Return DQN's config: IQL's learning rate, minibatch and transitions per update."""
        return DQNConfig(gamma=self.gamma, temperature=self.neutral_temperature,
                         lr=self.iql_lr, hidden=tuple(self.hidden_sizes),
                         activation=self.activation, batch_size=self.iql_batch_size,
                         transitions_per_update=self.iql_transitions, target=self.dqn_target)

    def torch_device(self) -> torch.device:
        """Return the device of the training networks; CoreInputError if cuda is absent."""
        return resolve_device(self.device)

    @property
    def learns_neutral(self) -> bool:
        """Return True if pi_neutral is learned from this run's transitions (IQL or DQN)."""
        return self.algorithm == 'mix' and self.neutral_source in LEARNED_NEUTRAL

    def env_kwargs(self) -> dict[str, Any]:
        """Return constructor arguments for the environment."""
        return {'noise_mode': self.noise_mode} if self.noise_mode else {}


# A decimal exponent without a dot ('3e-4'), which YAML 1.1 reads as a string and ROS's
# `-p NAME:=VALUE` reads as a double.
_EXPONENT = re.compile(r'[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+')


def parse_value(text: str) -> Any:
    """Read a command-line value as ROS reads `-p NAME:=VALUE`: YAML, and 3e-4 as a float."""
    value = yaml.safe_load(text)
    if isinstance(value, str) and _EXPONENT.fullmatch(value.strip()):
        return float(value)
    return value


def check_value(name: str, value: Any) -> Any:
    """Check one field's value against its type, range and choices; return it normalised."""
    spec = {f.name: f for f in dataclasses.fields(ExperimentConfig)}
    if name not in spec:
        raise CoreInputError(f'unknown parameter {name!r}')
    f, m = spec[name], spec[name].metadata
    kind = {'int': int, 'float': float, 'str': str, 'list[int]': list}[f.type]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is list:
        if not isinstance(value, (list, tuple)) or not value or not all(
                isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
            raise CoreInputError(f'{name} must be a non-empty list of positive integers, '
                                 f'got {value!r}')
        return list(value)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CoreInputError(f'{name} must be of type {kind.__name__}, got {value!r}')
    if 'choices' in m and value not in m['choices']:
        raise CoreInputError(f'{name} must be one of {m["choices"]}, got {value!r}')
    if 'min' in m and not (m['min'] <= value <= m['max']):
        raise CoreInputError(f'{name} must be in [{m["min"]}, {m["max"]}], got {value!r}')
    return value


def check_fields(config: ExperimentConfig) -> None:
    """Check every field of a config, naming the first that is wrong."""
    for f in dataclasses.fields(config):
        setattr(config, f.name, check_value(f.name, getattr(config, f.name)))
    if config.neutral_source == 'checkpoint' and not config.neutral_checkpoint:
        raise CoreInputError('neutral_checkpoint must name a file when neutral_source is '
                             'checkpoint')
    if config.episode_sampler != 'original' and not config.domain.contexts:
        raise CoreInputError(f'episode_sampler {config.episode_sampler} chooses each '
                             f'episode\'s world through reset options, which only the driving '
                             f'domain has (experiment is {config.experiment})')
    shaped = config.episode_sampler != 'original' or config.risk_schedule != 'none'
    if shaped and config.algorithm not in ('mix', 'cvar_pg'):
        raise CoreInputError(f'risk_schedule and episode_sampler shape the CVaR-PG step of '
                             f'mix and cvar_pg, not {config.algorithm}')
    if config.episode_len_curriculum != 'off' and not config.domain.contexts:
        raise CoreInputError(f'episode_len_curriculum sets each episode\'s length through reset '
                             f'options, which only the driving domain has (experiment is '
                             f'{config.experiment})')
    if config.neutral_source == 'dqn' and config.experiment not in DQN_DOMAINS:
        raise CoreInputError(f'neutral_source dqn needs discrete actions and feature '
                             f'observations {DQN_DOMAINS}, not {config.experiment}')
    if config.neutral_pretrain_episodes and not config.learns_neutral:
        raise CoreInputError(f'neutral_pretrain_episodes trains a learned pi_neutral: it needs '
                             f'algorithm mix with neutral_source iql or dqn (got '
                             f'{config.algorithm}, {config.neutral_source})')
    if config.keep_best != 'off' and not config.eval_every:
        raise CoreInputError('keep_best selects among the evaluations: set eval_every too')
    if config.risk_schedule == 'soft' and config.soft_risk_start < config.alpha:
        raise CoreInputError(f'soft_risk_start ({config.soft_risk_start}) must be >= alpha '
                             f'({config.alpha})')


def config_dir() -> Path:
    """Return the params YAML folder: a source checkout's, else the installed share/ one.

    Looked for in order: config/ beside the package (a source checkout), the data files the
    installed distribution lists (pip puts them under <prefix>/share/mixcvar_ros/config),
    <sys.prefix>/share/mixcvar_ros/config, then the ament index (a colcon install), so the
    Python API works from any directory without AMENT_PREFIX_PATH.
    """
    candidates = [Path(__file__).resolve().parents[2] / 'config']
    try:
        from importlib.metadata import PackageNotFoundError, distribution
        dist = distribution('mixcvar_ros')
        candidates += [Path(dist.locate_file(f)).resolve().parent for f in dist.files or ()
                       if str(f).replace('\\', '/').endswith('share/mixcvar_ros/config/maze.yaml')]
    except (ImportError, PackageNotFoundError):
        pass
    candidates.append(Path(sys.prefix) / 'share' / 'mixcvar_ros' / 'config')
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('mixcvar_ros')) / 'config')
    except (ImportError, LookupError, OSError):
        pass
    for folder in candidates:
        if (folder / 'maze.yaml').is_file():
            return folder
    raise CoreInputError('cannot find the params YAML folder (config/*.yaml); looked in '
                         + ', '.join(str(c) for c in candidates))


def domain_parameters(experiment: str,
                      nodes: Sequence[str] = ('learner', 'iql')) -> dict[str, Any]:
    """Return a domain's YAML params: its '/**' section, then each node's section in turn."""
    if experiment not in DOMAINS:
        raise CoreInputError(f'experiment must be one of {tuple(DOMAINS)}, got {experiment!r}')
    path = config_dir() / f'{experiment}.yaml'
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CoreInputError(f'{path}: cannot read the params file: {exc}') from None
    values: dict[str, Any] = {}
    for section in ('/**', *nodes):
        values.update(((document or {}).get(section) or {}).get('ros__parameters') or {})
    return values


def load_experiment(experiment: str, overrides: Mapping[str, Any] | None = None,
                    nodes: Sequence[str] = ('learner', 'iql')) -> ExperimentConfig:
    """Return the domain's config from its YAML, with overrides applied on top."""
    known = {f.name for f in dataclasses.fields(ExperimentConfig)}
    values = {k: v for k, v in domain_parameters(experiment, nodes).items() if k in known}
    values.update(overrides or {})
    values['experiment'] = experiment
    unknown = sorted(set(values) - known)
    if unknown:
        raise CoreInputError(f'unknown parameters: {unknown}')
    return ExperimentConfig(**values)
