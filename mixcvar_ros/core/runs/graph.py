"""The runs the learner node drives: an episodic or an off-policy run, one interface.

graph_run() picks the kind for the algorithm. EpisodicGraphRun is the TrainingRun whose
checkpoint is complete only once the bridge (and IQL) have saved their parts as well.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gymnasium

from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.base import Run
from mixcvar_ros.core.runs.episodic import TrainingRun
from mixcvar_ros.core.runs.hooks import EnvHooks
from mixcvar_ros.core.runs.offpolicy import OffPolicyRun
from mixcvar_ros.core.runs.runstate import node_state_path, read_json, state_dir, update_dir


class EpisodicGraphRun(TrainingRun):
    """An episodic run over the graph: its checkpoint needs the bridge's and IQL's states."""

    def required_states(self, update: int) -> list[Path]:
        """Return the bridge's state at the update and, with IQL, that of its version."""
        manifest = update_dir(self.run_dir, update) / 'learner.json'
        paths = [manifest, node_state_path(self.run_dir, update, 'sim_bridge')]
        neutral = int(read_json(manifest, {}).get('neutral_version', 0))
        if self.learns_neutral and neutral > 0:
            paths.append(state_dir(self.run_dir) / 'iql' / f'v{neutral:06d}.safetensors')
        return paths


def graph_run(cfg: ExperimentConfig, obs_space: gymnasium.Space, act_space: gymnasium.Space,
              log: Callable[[str], None] = print, resume: bool = False,
              tensorboard: bool = False, hooks: EnvHooks | None = None) -> Run:
    """Return the learner node's run for the config's algorithm."""
    kind = OffPolicyRun if cfg.off_policy else EpisodicGraphRun
    return kind(cfg, obs_space, act_space, log=log, resume=resume, tensorboard=tensorboard,
                hooks=hooks)
