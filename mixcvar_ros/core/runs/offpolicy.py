"""Off-policy learners in a run: SAC, DRL-mkv and DRL-lim, a gradient update per env step.

An OffPolicyRun consumes transitions as they happen (the learner node pairs them from the step
topics), keeps them in a bounded replay buffer and, after `learning_starts` env steps, applies
`updates_per_step` updates per env step. The acting weights carry the version
env_steps // weights_every_steps, which the bridge requires of the next state: the policy
acts with weights at most that many steps old, and the run stays a function of its seed.
OffPolicyActor is what acting needs, in the policy node (learning or deployed).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium
import numpy as np
import torch
from torch import nn

from mixcvar_ros.core.runs.checkpoint import (BlobInfo, load_checkpoint, load_into,
                                              save_checkpoint, to_bytes)
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CheckpointError, CoreInputError, NonFiniteUpdateError
from mixcvar_ros.core.experiment import OFF_POLICY, ExperimentConfig
from mixcvar_ros.core.runs.metrics import MetricsWriter, TensorBoardWriter
from mixcvar_ros.core.algorithms.pg import ALGORITHMS as EPISODIC
from mixcvar_ros.core.runs.plots import plot_run
from mixcvar_ros.core.data.ring_buffer import ReplayBuffer
from mixcvar_ros.core.algorithms.risk import cvar
from mixcvar_ros.core.runs.runstate import (RunDirError, check_new_run_dir, generator_state,
                                            load_state, restore_generator, run_contents,
                                            save_state, state_dir)

# The weights the policy node needs, by algorithm: SAC's actor, or the DRL acting module.
ACTING_COMPONENT = {'sac': 'sac_actor', 'drl_mkv': 'drl_acting', 'drl_lim': 'drl_acting'}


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
                act_space: gymnasium.Space):
    """Return the SAC or DRL agent of the config, for these spaces."""
    check_supported(cfg, obs_space, act_space)
    obs_dim = int(np.prod(obs_space.shape))
    hidden = tuple(cfg.hidden_sizes)
    if cfg.algorithm == 'sac':
        from mixcvar_ros.core.algorithms.sac import SAC, SACConfig
        return SAC(obs_dim, int(np.prod(act_space.shape)), act_space.low.tolist(),
                   act_space.high.tolist(), SACConfig(
                       gamma=cfg.gamma, lr=cfg.sac_lr, hidden=hidden,
                       batch_size=cfg.replay_batch_size, tau=cfg.target_tau), seed=cfg.seed)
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
        return DRLAgent(obs_dim, config, n_actions=int(act_space.n))
    return DRLAgent(obs_dim, config, act_dim=int(np.prod(act_space.shape)),
                    action_low=act_space.low.tolist(), action_high=act_space.high.tolist())


def acting_module(agent) -> nn.Module:
    """Return the module the policy node loads: SAC's actor or the DRL acting module."""
    return agent.acting if hasattr(agent, 'acting') else agent.actor


def resume_state_path(run_dir: str | Path) -> Path:
    """Return where an off-policy run keeps its resume state."""
    return state_dir(run_dir) / 'offpolicy' / 'state.safetensors'


class OffPolicyActor:
    """The acting side of an off-policy learner: its weights, action rule and exploration.

    A state that requires version -1 comes before learning_starts: its actions are uniform
    over the action space. Otherwise the agent acts at env_steps = version * weights_every_steps
    (DRL's epsilon schedule). Every draw comes from the generator the caller seeds per state.
    """

    def __init__(self, cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space):
        self.cfg = cfg
        self.act_space = act_space
        self.agent = build_agent(cfg, obs_space, act_space)
        self.module = acting_module(self.agent)
        self.component = ACTING_COMPONENT[cfg.algorithm]
        self.tracks_k = cfg.algorithm == 'drl_lim'
        self.discrete = isinstance(act_space, gymnasium.spaces.Discrete)
        self.obs_dim = int(np.prod(obs_space.shape))
        if not self.discrete:   # (low, high - low) of the uniform actions before learning
            low = torch.as_tensor(act_space.low, dtype=torch.float64)
            self._box = (low, torch.as_tensor(act_space.high, dtype=torch.float64) - low)

    def load(self, blob: bytes) -> BlobInfo:
        """Install a weights blob from the learner (checked before anything changes)."""
        return load_into(self.module, blob, self.component)

    def load_file(self, path: str) -> BlobInfo:
        """Install a checkpoint file (checkpoints/policy.safetensors of an off-policy run)."""
        return load_checkpoint(path, self.module, self.component)

    def random_actions(self, n: int, generator: torch.Generator) -> np.ndarray:
        """Return n uniform actions, (n, act_width)."""
        if self.discrete:
            return torch.randint(int(self.act_space.n), (n, 1), generator=generator).numpy()
        low, span = self._box
        u = torch.rand((n, len(low)), generator=generator, dtype=torch.float64)
        return (low + u * span).numpy()

    def initial_k(self, obs: np.ndarray) -> np.ndarray:
        """Return DRL-lim's k0 for episode-start observations."""
        with torch.inference_mode():
            k = self.agent.initial_k(torch.as_tensor(obs, dtype=torch.float32))
        return k.double().numpy().reshape(-1)

    def act(self, obs: np.ndarray, k: np.ndarray | None, version: int, deterministic: bool,
            generator: torch.Generator) -> np.ndarray:
        """Return actions (n, act_width) for observations, by the learner's version rule."""
        n = len(obs)
        if version < 0 and not deterministic:
            return self.random_actions(n, generator)
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        with torch.inference_mode():
            if self.cfg.algorithm == 'sac':
                actions = self.module.act(obs_t, deterministic, generator)
            else:
                k_t = None if k is None else torch.as_tensor(k, dtype=torch.float32)
                steps = max(version, 0) * self.cfg.weights_every_steps
                actions = self.agent.act(obs_t, k_t, steps, deterministic, generator)
        return actions.double().numpy().reshape(n, -1)


class OffPolicyRun:
    """The learner's side of an off-policy run: replay buffer, agent, metrics, checkpoints."""

    uses_iql = False                  # no pi_neutral here
    neutral_version = -1

    def __init__(self, cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space, run_dir: Path,
                 log: Callable[[str], None] = print, resume: bool = False,
                 tensorboard: bool = False):
        check_supported(cfg, obs_space, act_space)
        if not cfg.env_step_budget:
            raise CoreInputError(f'max_env_steps must be set (> 0) for {cfg.algorithm}: an '
                                 f'off-policy budget is given in env steps')
        if cfg.state_every_steps + cfg.log_every_steps > cfg.replay_size:
            raise CoreInputError(f'state_every_steps + log_every_steps must be <= replay_size '
                                 f'({cfg.replay_size}): a resume state holds every '
                                 f'transition added since the previous one')
        self.cfg, self.log, self.run_dir = cfg, log, Path(run_dir)
        check_new_run_dir(self.run_dir, resume)
        torch.manual_seed(cfg.seed)
        self.agent = build_agent(cfg, obs_space, act_space)
        self.acting = acting_module(self.agent)
        self.component = ACTING_COMPONENT[cfg.algorithm]
        self.tracks_k = cfg.algorithm == 'drl_lim'
        self.discrete = discrete = isinstance(act_space, gymnasium.spaces.Discrete)
        self.buffer = ReplayBuffer(cfg.replay_size, int(np.prod(obs_space.shape)),
                                   None if discrete else int(np.prod(act_space.shape)),
                                   seed=cfg.seed)
        self.updates = 0
        self.episodes = 0
        self.env_steps = 0
        self.max_lag = 0              # the most env steps the acting weights lagged
        self.skipped_updates = 0      # updates whose loss was not finite (not applied)
        self.rows = 0
        self.last_row_steps = -1      # env steps of the latest row
        self.next_row = cfg.log_every_steps
        self.next_state = cfg.state_every_steps   # the resume state is saved at a row from here
        self.row_episodes: list[Episode] = []     # ended since the previous row
        self.row_losses: dict[str, list[float]] = {}
        self.new_rows: list[dict] = []           # written, not yet published by the node
        self.buffer_parts: list[tuple[int, int]] = []   # (start, stop) of each part file
        self.state_extra: dict = {}              # what the node keeps in the state (epoch)
        self.started = time.monotonic()
        self.resumed_from: int | None = None     # env steps of the state resumed from
        self.state_saved_at = -1
        self.resume_state: dict | None = None
        if resume and run_contents(self.run_dir):
            if not self.state_path.exists():
                raise RunDirError(f'run_dir {self.run_dir} holds a run but no resume state '
                                  f'({self.state_path}); choose a new run_dir')
            self.resume_state = self.load_run_state()
            self.resumed_from = self.env_steps
        self.metrics = MetricsWriter(self.run_dir, keep_until=self.resumed_from,
                                     key='env_steps')
        if self.resume_state is None:
            self.save_run_state()       # env step 0: a run can always resume from its start
        self.tensorboard = (TensorBoardWriter(self.run_dir / 'tb', purge_step=(
            self.resumed_from + 1 if self.resumed_from is not None else None))
            if tensorboard else None)

    # --- resume state ---------------------------------------------------------------------

    @property
    def state_path(self) -> Path:
        """Return the resume state file (its buffer parts beside it)."""
        return resume_state_path(self.run_dir)

    def _part_path(self, start: int, stop: int) -> Path:
        return self.state_path.parent / 'buffer' / f'{start:012d}-{stop:012d}.safetensors'

    def save_run_state(self) -> Path:
        """Write the run's state at a row: agent, counters, the buffer's new rows as a part."""
        stored = self.buffer_parts[-1][1] if self.buffer_parts else 0
        if self.buffer.added > stored:
            save_state(self._part_path(stored, self.buffer.added), 'buffer',
                       self.buffer.rows(stored, self.buffer.added))
            self.buffer_parts.append((stored, self.buffer.added))
        oldest = self.buffer.added - len(self.buffer)      # parts wholly overwritten since
        for start, stop in [p for p in self.buffer_parts if p[1] <= oldest]:
            self._part_path(start, stop).unlink(missing_ok=True)
        self.buffer_parts = [p for p in self.buffer_parts if p[1] > oldest]
        self.state_saved_at = self.env_steps
        counters = {name: getattr(self, name) for name in (
            'updates', 'episodes', 'env_steps', 'max_lag', 'skipped_updates', 'rows',
            'last_row_steps', 'next_row', 'next_state')}
        return save_state(self.state_path, 'offpolicy', {
            'config': dataclasses.asdict(self.cfg), 'agent': self.agent.state(),
            'counters': counters, 'wall_time_s': time.monotonic() - self.started,
            'buffer': {'rng': generator_state(self.buffer.rng),
                       'parts': [list(p) for p in self.buffer_parts]},
            'torch_rng': torch.get_rng_state(), **self.state_extra})

    def load_run_state(self) -> dict:
        """Continue from the saved state; a read-only setting that differs is refused."""
        state = load_state(self.state_path, 'offpolicy')
        saved = state['config']
        differ = [f'{name} is {getattr(self.cfg, name)!r} here, {saved[name]!r} in the run'
                  for name in sorted(saved) if name not in {'run_dir', 'max_env_steps'}
                  and getattr(self.cfg, name, None) != saved[name]]
        if differ:
            raise CheckpointError(f'cannot resume {self.run_dir} with other settings: '
                                  + '; '.join(differ))
        self.agent.load_state(state['agent'])
        for name, value in state['counters'].items():
            setattr(self, name, value)
        self.buffer_parts = [tuple(p) for p in state['buffer']['parts']]
        for start, stop in self.buffer_parts:
            rows = load_state(self._part_path(start, stop), 'buffer')
            if start < self.buffer.added:        # the part's first rows were overwritten
                rows = {k: v[self.buffer.added - start:] for k, v in rows.items()}
            self.buffer.add(**rows)
        restore_generator(self.buffer.rng, state['buffer']['rng'])
        torch.set_rng_state(state['torch_rng'])
        self.started = time.monotonic() - state['wall_time_s']
        self.log(f'resumed from the state at {self.env_steps} env steps ({self.updates} '
                 f'updates, {len(self.buffer)} transitions in the buffer)')
        return state

    @property
    def weights_version(self) -> int:
        """Return the version of the current acting weights (env steps // weights_every)."""
        return self.env_steps // self.cfg.weights_every_steps

    @property
    def done(self) -> bool:
        """Return True once max_env_steps env steps are consumed."""
        return self.env_steps >= self.cfg.env_step_budget

    def policy_blob(self) -> bytes:
        """Return the acting weights, tagged with their version."""
        return to_bytes(self.acting, self.component, self.weights_version)

    def add_episodes(self, episodes: Sequence[Episode]) -> None:
        """Count episodes that ended; the next metrics row reports them."""
        self.episodes += len(episodes)
        self.row_episodes.extend(episodes)

    def add_steps(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                  next_obs: np.ndarray, terminated: np.ndarray, k: np.ndarray | None,
                  acted_version: np.ndarray) -> bool:
        """Store one vector step's transitions and apply the updates owed.

        Returns True if the acting weights' version changed: they must be published.
        """
        before = self.weights_version
        lagged = acted_version[acted_version >= 0]
        if lagged.size:
            lag = self.env_steps - int(lagged.min()) * self.cfg.weights_every_steps
            self.max_lag = max(self.max_lag, lag)
        if self.discrete:       # the action topic's column holds the index
            actions = np.rint(np.asarray(actions).reshape(len(rewards))).astype(np.int64)
        self.buffer.add(obs, actions, rewards, next_obs, terminated, k)
        self.env_steps += len(rewards)
        cfg = self.cfg
        owed = max(0, self.env_steps - cfg.learning_starts) * cfg.updates_per_step
        if hasattr(self.agent, 'env_steps'):
            self.agent.env_steps = self.env_steps       # DRL's epsilon, as the actor has it
        while self.updates < owed:
            self.updates += 1
            try:
                stats = self.agent.update(self.buffer.sample(cfg.replay_batch_size))
            except NonFiniteUpdateError as exc:     # the step is not applied; the run goes on
                self.skipped_updates += 1
                self.log(f'{exc} ({self.skipped_updates} skipped so far)')
                continue
            for name, value in stats.items():
                self.row_losses.setdefault(name, []).append(float(value))
        while self.env_steps >= self.next_row:
            self.next_row += cfg.log_every_steps      # before the row: a state saved there
            self.write_row()
        if self.done and self.last_row_steps != self.env_steps:
            self.write_row()          # the budget's last row, before the run says it ended
        return self.weights_version != before

    def write_row(self) -> dict:
        """Write a metrics row for the episodes ended since the previous one; checkpoint."""
        cfg, batch = self.cfg, self.row_episodes
        returns = np.array([e.total_reward for e in batch], dtype=float)
        final_x = [e.info['final_x'] for e in batch if 'final_x' in e.info]
        nan = math.nan
        row = {
            'update': self.updates, 'episodes': self.episodes, 'env_steps': self.env_steps,
            'mean_return': float(returns.mean()) if len(returns) else nan,
            'cvar_return': cvar(returns, cfg.alpha) if len(returns) else nan,
            'risk_averse_rate': cfg.domain.risk_averse_rate(batch) if batch else nan,
            'grad_norm': nan, 'mean_w': nan,
            'wall_time_s': round(time.monotonic() - self.started, 3),
            'final_x': float(np.mean(final_x)) if final_x else nan,
            'wasted_fraction': 0.0, 'iql_updates': 0, 'lr': self.learning_rate,
            'alpha': cfg.alpha, 'policy_version': self.weights_version,
            'weights_lag': self.max_lag,
        }
        self.metrics.write(row)
        self.new_rows.append(row)
        # nanmean: SAC's actor and temperature losses are NaN on the updates without a step
        losses = {name: float(np.nanmean(values)) for name, values in self.row_losses.items()
                  if np.isfinite(values).any()}
        if self.tensorboard is not None:
            self.tensorboard.row(row, self.env_steps)
            self.tensorboard.scalars(cfg.algorithm, losses, self.env_steps)
        self.last_losses = losses
        self.row_episodes, self.row_losses = [], {}
        self.rows += 1
        self.last_row_steps = self.env_steps
        self.save_checkpoints()
        if self.env_steps >= self.next_state:
            self.next_state = (self.env_steps // cfg.state_every_steps + 1) * \
                cfg.state_every_steps
            self.save_run_state()
        return row

    @property
    def learning_rate(self) -> float:
        """Return the learning rate of the config's algorithm."""
        cfg = self.cfg
        return {'sac': cfg.sac_lr, 'drl_mkv': cfg.drl_mkv_lr, 'drl_lim': cfg.drl_lim_lr}[
            cfg.algorithm]

    def save_checkpoints(self) -> list[Path]:
        """Write every network, target and the temperature, and policy.safetensors (acting)."""
        folder = self.run_dir / 'checkpoints'
        paths = [save_checkpoint(folder / 'policy.safetensors', self.acting, self.component,
                                 self.weights_version)]
        for name, module in self.agent.modules().items():
            paths.append(save_checkpoint(folder / f'{self.cfg.algorithm}_{name}.safetensors',
                                         module, f'{self.cfg.algorithm}_{name}',
                                         self.updates))
        return paths

    def finish(self) -> Path:
        """Write the last row (steps since the previous one), checkpoints and plots."""
        if self.last_row_steps != self.env_steps:
            self.write_row()
        if self.state_saved_at != self.env_steps:
            self.save_run_state()       # a stop between rows resumes there
        self.metrics.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        plot_run(self.run_dir, f'{self.cfg.experiment} / {self.cfg.algorithm} / seed '
                               f'{self.cfg.seed}', self.cfg.domain.risk_averse_meaning,
                 x='env_steps')
        return self.run_dir

    def progress_line(self) -> str:
        """Return the one-line progress report of the latest row."""
        rate = self.env_steps / max(time.monotonic() - self.started, 1e-9)
        losses = '  '.join(f'{k} {v:.3g}' for k, v in getattr(self, 'last_losses', {}).items())
        return (f'env steps {self.env_steps}/{self.cfg.env_step_budget}  updates {self.updates}'
                f'  episodes {self.episodes}  steps/s {rate:,.0f}  {losses}')


def rollout_actor(actor: OffPolicyActor, vec_env, n: int, version: int, seed: int = 0,
                  deterministic: bool = False) -> list[Episode]:
    """Run n episodes of a loaded actor on a sim_bridge VectorEnv (DRL-lim's k included).

    The loop of core.data.collect.EpisodeCollector, with k started at each reset and moved by
    each reward; its traces and episode records are the collector's.
    """
    from mixcvar_ros.core.data.collect import EpisodeCollector, SlotTrace, env_action

    generator = torch.Generator().manual_seed(int(seed))
    b = vec_env.num_envs
    first = list(range(min(n, b)))
    obs = vec_env.reset(first).reshape(b, -1)
    k = np.zeros(b)
    if actor.tracks_k:
        k[first] = actor.initial_k(obs[first].astype(np.float32))
    traces = [SlotTrace() for _ in range(b)]
    started, done = len(first), []
    while len(done) < n:
        active = vec_env.active.copy()
        actions = np.zeros((b, max(1, int(np.prod(actor.act_space.shape)))))
        rows = np.flatnonzero(active)
        actions[rows] = actor.act(obs[rows].astype(np.float32),
                                  k[rows] if actor.tracks_k else None, version,
                                  deterministic, generator)
        shaped = (np.rint(actions[:, 0]).astype(np.int64) if actor.discrete
                  else actions.reshape((b,) + actor.act_space.shape))
        step = vec_env.step(env_action(actor.act_space, shaped), active)
        for i in np.flatnonzero(step.stepped).tolist():
            traces[i].add(obs[i], actions[i], step.reward[i], step.infos[i])
            if actor.tracks_k:
                k[i] = actor.agent.next_k(k[i], step.reward[i], actor.cfg.gamma)
            if step.terminated[i] or step.truncated[i]:
                done.append(EpisodeCollector.finish_episode(traces[i], step, i, version))
                traces[i] = SlotTrace()
                if started < n:
                    vec_env.reset([i])
                    started += 1
                    if actor.tracks_k:
                        k[i] = actor.initial_k(
                            vec_env.observations.reshape(b, -1)[[i]].astype(np.float32))[0]
        obs = vec_env.observations.reshape(b, -1)
    return done[:n]
