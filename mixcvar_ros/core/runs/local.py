"""The whole run in one process: envs, episode collection and IQL on top of a TrainingRun.

This is Algorithm 1 of the paper in one process, the loop a user would write by hand, and the
reference that the node graph's throughput is measured against.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from mixcvar_ros.core.algorithms.dqn import DQN
from mixcvar_ros.core.algorithms.iql import IQL
from mixcvar_ros.core.data.collect import EpisodeCollector
from mixcvar_ros.core.data.transition_buffer import TransitionBuffer
from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.base import BufferParts
from mixcvar_ros.core.runs.build import loss_text, make_neutral_learner
from mixcvar_ros.core.runs.checkpoint import to_bytes
from mixcvar_ros.core.runs.episodic import TrainingRun
from mixcvar_ros.core.runs.hooks import EnvHooks
from mixcvar_ros.core.runs.runstate import generator_state, restore_generator, state_dir


class LocalTrainer(TrainingRun):
    """Runs one experiment in this process: envs, episode collection and IQL on top of a run.

    Its checkpoints hold the whole run (the envs' generators, the collector's, IQL and the
    transition buffer, in parts written once each), so `resume=True` continues exactly.
    """

    STATE_NAME = 'local'

    def __init__(self, cfg: ExperimentConfig, hooks: EnvHooks,
                 log: Callable[[str], None] = print, resume: bool = False,
                 tensorboard: bool = False):
        self.env = hooks.vector_env(cfg.env_id, cfg.slots, cfg.seed, cfg.env_kwargs())
        try:
            super().__init__(cfg, self.env.single_observation_space,
                             self.env.single_action_space, log, resume, tensorboard, hooks)
        except BaseException:
            self.env.close()
            raise
        self.collector = EpisodeCollector(self.env, self.policy, cfg.seed)
        self.iql: IQL | DQN | None = None
        self.buffer: TransitionBuffer | None = None
        self.buffer_parts = BufferParts(state_dir(self.run_dir) / 'buffer')
        if self.learns_neutral:
            self.iql = make_neutral_learner(cfg, self.obs_space, self.act_space)
            self.buffer = TransitionBuffer(self.iql.discrete, cfg.seed)
            if self.resume_state is None:
                # Start the mixture from IQL's (untrained) actor so both hold the same weights.
                self.load_neutral(to_bytes(self.iql.actor, 'pi_neutral', 0))
        if self.resume_state is not None:
            self._restore_local(self.resume_state)
            log(f'resumed from the checkpoint at update {self.updates}')
        else:
            self.save_run_state()       # update 0: a run can always resume from its start

    def _restore_local(self, state: dict) -> None:
        self.env.restore(state['env'])
        self.collector.generator.set_state(state['collector']['generator'])
        self.collector.total_steps = state['collector']['total_steps']
        if self.iql is not None:
            self.iql.load_state(state['iql'])
            restore_generator(self.buffer.rng, state['buffer']['rng'])
            for _, rows in self.buffer_parts.restore(state['buffer']['parts']):
                self.buffer.extend(rows)

    def save_run_state(self, extra: dict | None = None) -> Path:
        """Write the whole run's state; the buffer's new transitions go to a part of their own."""
        local = {'env': self.env.snapshot(),
                 'collector': {'generator': self.collector.generator.get_state(),
                               'total_steps': self.collector.total_steps}}
        if self.iql is not None:
            self.buffer_parts.save_new(len(self.buffer), self.buffer.rows)
            local['iql'] = self.iql.state()
            local['buffer'] = {'rng': generator_state(self.buffer.rng),
                               'parts': list(self.buffer_parts.parts)}
        return super().save_run_state({**local, **(extra or {})})

    def apply_live(self, name: str, value: object) -> None:
        """Change a live parameter, including IQL's learning rate."""
        super().apply_live(name, value)
        if name == 'iql_lr' and self.iql is not None:
            self.iql.set_learning_rate(self.cfg.iql_lr)

    def step(self) -> dict:
        """Collect one batch, apply one update (and IQL every C updates); return the row."""
        batch = self.collector.collect(self.cfg.batch_size, version=self.updates,
                                       contexts=self.contexts())
        row = self.update(batch)
        self.take_rows()            # nobody publishes them here: the row is returned
        if self.buffer is not None:
            for episode in batch:
                self.buffer.add_episode(episode)
            # Not after the last update, as in the graph: no batch would use that pi_neutral.
            if self.iql_due and not self.done and len(self.buffer) >= self.cfg.iql_batch_size:
                stats = self.iql.train(self.buffer.sample)
                self.iql_updates += 1
                self.load_neutral(to_bytes(self.iql.actor, 'pi_neutral', self.iql_updates))
                self.log(f'{self.cfg.neutral_source} update {self.iql_updates}: '
                         f'{loss_text(stats)}')
                if self.tensorboard is not None:
                    self.tensorboard.scalars('iql', dataclasses.asdict(stats), self.iql_updates)
        if self.checkpoint_due:
            self.save_run_state()
        return row

    def finish(self) -> Path:
        """Write the run's state (a stop between updates resumes there), close, plot."""
        if self.state_saved_at != self.updates:
            self.save_run_state()
        self.env.close()
        return super().finish()
