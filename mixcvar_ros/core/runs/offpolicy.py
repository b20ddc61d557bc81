"""Off-policy learners in a run: SAC, DRL-mkv and DRL-lim, a gradient update per env step.

An OffPolicyRun consumes transitions as they happen (the learner node pairs them from the step
topics), keeps them in a bounded replay buffer and, after `learning_starts` env steps, applies
`updates_per_step` updates per env step. The acting weights carry the version
env_steps // weights_every_steps, which the bridge requires of the next state: the policy
acts with weights at most that many steps old, and the run stays a function of its seed.
What acting needs is core.models.actor.OffPolicyActor (in the policy node).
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

from mixcvar_ros.core.algorithms.risk import cvar
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.data.ring_buffer import ReplayBuffer
from mixcvar_ros.core.errors import CoreInputError, NonFiniteUpdateError
from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.base import BufferParts, Run
from mixcvar_ros.core.runs.build import (ACTING_COMPONENT, acting_module, build_agent,
                                         check_supported)
from mixcvar_ros.core.runs.checkpoint import save_checkpoint, to_bytes
from mixcvar_ros.core.runs.hooks import EnvHooks
from mixcvar_ros.core.runs.runstate import (generator_state, load_state,
                                            restore_generator, save_state, state_dir)


def resume_state_path(run_dir: str | Path) -> Path:
    """Return where an off-policy run keeps its resume state."""
    return state_dir(run_dir) / 'offpolicy' / 'state.safetensors'


class OffPolicyRun(Run):
    """The learner's side of an off-policy run: replay buffer, agent, metrics, checkpoints."""

    STATE_NAME = 'offpolicy'
    ROW_KEY = 'env_steps'
    PLOT_X = 'env_steps'
    INPUTS = ('state', 'action', 'reward')
    neutral_version = -1              # no pi_neutral here

    def __init__(self, cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space, log: Callable[[str], None] = print,
                 resume: bool = False, tensorboard: bool = False,
                 hooks: EnvHooks | None = None):
        check_supported(cfg, obs_space, act_space)
        if not cfg.env_step_budget:
            raise CoreInputError(f'max_env_steps must be set (> 0) for {cfg.algorithm}: an '
                                 f'off-policy budget is given in env steps')
        if cfg.state_every_steps + cfg.log_every_steps > cfg.replay_size:
            raise CoreInputError(f'state_every_steps + log_every_steps must be <= replay_size '
                                 f'({cfg.replay_size}): a resume state holds every '
                                 f'transition added since the previous one')
        device = cfg.torch_device()     # a cuda that is not there is refused before the run
        super().__init__(cfg, log, resume, tensorboard, hooks)
        self.agent = build_agent(cfg, obs_space, act_space, device)
        self.acting = acting_module(self.agent)
        self.component = ACTING_COMPONENT[cfg.algorithm]
        self.tracks_k = cfg.algorithm == 'drl_lim'
        self.discrete = discrete = isinstance(act_space, gymnasium.spaces.Discrete)
        self.buffer = ReplayBuffer(cfg.replay_size, int(np.prod(obs_space.shape)),
                                   None if discrete else int(np.prod(act_space.shape)),
                                   seed=cfg.seed)
        self.max_lag = 0              # the most env steps the acting weights lagged
        self.skipped_updates = 0      # updates whose loss was not finite (not applied)
        self.rows = 0
        self.last_row_steps = -1      # env steps of the latest row
        self.next_row = cfg.log_every_steps
        self.next_state = cfg.state_every_steps   # the resume state is saved at a row from here
        self.row_episodes: list[Episode] = []     # ended since the previous row
        self.row_losses: dict[str, list[float]] = {}
        self.buffer_parts = BufferParts(self.state_path.parent / 'buffer')
        self.state_saved_at = -1
        if self.resuming and not self.state_path.exists():
            self.no_resume_point(f'no resume state ({self.state_path})')
        if self.resuming:
            self.resume_state = self.load_run_state()
            self.resumed_from = self.env_steps
        self.open_records()
        if self.resume_state is None:
            self.save_run_state()       # env step 0: a run can always resume from its start

    # --- resume state ---------------------------------------------------------------------

    @property
    def state_path(self) -> Path:
        """Return the resume state file (its buffer parts beside it)."""
        return resume_state_path(self.run_dir)

    def save_run_state(self) -> Path:
        """Write the run's state at a row: agent, counters, the buffer's new rows as a part."""
        self.buffer_parts.save_new(self.buffer.added, self.buffer.rows)
        self.buffer_parts.drop_through(self.buffer.added - len(self.buffer))
        self.state_saved_at = self.env_steps
        counters = {name: getattr(self, name) for name in (
            'updates', 'episodes', 'env_steps', 'max_lag', 'skipped_updates', 'rows',
            'last_row_steps', 'next_row', 'next_state')}
        return save_state(self.state_path, 'offpolicy', {
            'config': dataclasses.asdict(self.cfg), 'agent': self.agent.state(),
            'counters': counters, 'wall_time_s': time.monotonic() - self.started,
            'buffer': {'rng': generator_state(self.buffer.rng),
                       'parts': [list(p) for p in self.buffer_parts.parts]},
            'torch_rng': torch.get_rng_state(), **self.state_extra})

    def load_run_state(self) -> dict:
        """Continue from the saved state; a read-only setting that differs is refused."""
        state = load_state(self.state_path, 'offpolicy')
        # A run trained on cuda resumes on the cpu and back: the state holds CPU tensors.
        self.check_same_config(state['config'], {'run_dir', 'max_env_steps', 'device'})
        self.agent.load_state(state['agent'])
        for name, value in state['counters'].items():
            setattr(self, name, value)
        for start, rows in self.buffer_parts.restore(state['buffer']['parts']):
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
        return to_bytes(self.acting, self.component, self.weights_version, epoch=self.epoch)

    def budget_text(self) -> str:
        """Return the env-step budget and where the updates start."""
        cfg = self.cfg
        return f'{cfg.env_step_budget} env steps (updates from step {cfg.learning_starts})'

    def peer_waits(self) -> dict[str, Callable[[], str]]:
        """Return what the run waits for from the bridge and the policy."""
        return {'sim_bridge': lambda: f'states after env step {self.env_steps}',
                'policy': lambda: f'actions of version {self.weights_version}'}

    def collect_request(self, count: int | None = None, present: list | tuple = ()) -> dict:
        """Return the one request of the run: episodes on until the env-step budget.

        Its version is the env steps consumed, from which the bridge counts on.
        """
        return {'version': self.env_steps, 'neutral_version': -1,
                'episodes': self.cfg.env_step_budget, 'contexts': None}

    def resume_text(self, epoch: int) -> str:
        """Return where the resumed run goes on from."""
        return (f'resumed at {self.env_steps} env steps (epoch {epoch}); the episodes running '
                f'then start anew')

    def live_refusal(self, names: list[str]) -> str | None:
        """Refuse every live change: an off-policy run's settings are fixed for the run."""
        return (f'{", ".join(names)}: {self.cfg.algorithm} takes no live changes (its '
                f'settings are fixed for the run)') if names else None

    @property
    def plot_due(self) -> bool:
        """Return True: the last row is written before the plots, so there is one."""
        return True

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
        self.record(row)
        # nanmean: SAC's actor and temperature losses are NaN on the updates without a step
        losses = {name: float(np.nanmean(values)) for name, values in self.row_losses.items()
                  if np.isfinite(values).any()}
        if self.tensorboard is not None:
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
        return super().finish()

    def progress_line(self) -> str:
        """Return the one-line progress report of the latest row."""
        rate = self.env_steps / max(time.monotonic() - self.started, 1e-9)
        losses = '  '.join(f'{k} {v:.3g}' for k, v in getattr(self, 'last_losses', {}).items())
        return (f'env steps {self.env_steps}/{self.cfg.env_step_budget}  updates {self.updates}'
                f'  episodes {self.episodes}  steps/s {rate:,.0f}  {losses}')
