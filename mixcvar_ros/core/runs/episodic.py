"""The episodic learners' run: batches of N single-version episodes, one update each.

TrainingRun consumes batches however they were collected (the learner node receives them
over topics; local.LocalTrainer collects them in this process); TestSet is the fixed set of
evaluation episodes every evaluation rolls out.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np
import torch

from mixcvar_ros.core.algorithms.cesor import (LAB_LEADER_PROBS, LEADER_COUNT_KEYS,
                                               CESamplerConfig, CrossEntropySampler,
                                               SoftRiskConfig, counts_from_infos)
from mixcvar_ros.core.algorithms.pg import EpisodicPGLearner, RiskBatch
from mixcvar_ros.core.algorithms.risk import cvar
from mixcvar_ros.core.data.collect import EpisodeCollector
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import LIVE_PARAMETERS, ExperimentConfig, check_value
from mixcvar_ros.core.models.policies import ComponentPolicy, Policy
from mixcvar_ros.core.runs.base import Run
from mixcvar_ros.core.runs.build import build_policy, install_fixed_neutral
from mixcvar_ros.core.runs.checkpoint import load_into, save_checkpoint, to_bytes
from mixcvar_ros.core.runs.hooks import EnvHooks
from mixcvar_ros.core.runs.metrics import EVAL_COLUMNS, MetricsWriter
from mixcvar_ros.core.runs.plots import plot_evaluations
from mixcvar_ros.core.runs.runstate import (checkpoint_updates, load_state,
                                            node_state_path, save_state, update_dir)

# The seed stream of the evaluation envs (core.data.collect, sim_bridge.vector): never a
# training one.
EVAL_STREAM = 999
# The seed of the fixed test set every evaluation of every run rolls out (one episode per slot).
TEST_SET_SEED = 1_000_003
# The context tag of CeSoR's reference episodes, drawn from the original distribution.
REFERENCE_TAG = 1
# The trained Gaussian's log-std and entropy (PGStats; nan for categorical policies).
EXPLORATION_COLUMNS = ('log_std_mean', 'log_std_min', 'log_std_max', 'log_std_step',
                       'entropy_policy')
# keep_best's checkpoint: the evaluated policy with the highest test-set CVaR so far.
BEST_POLICY = 'best_policy.safetensors'


class TestSet:
    """A fixed set of evaluation episodes: the same worlds for every policy, update and run.

    Each slot plays exactly one episode from its own seed (TEST_SET_SEED, stream EVAL_STREAM),
    in chunks of at most `chunk` slots, with the domain's test_env_kwargs; the envs go back to
    their snapshot before every rollout, so only the policy differs between rollouts.
    """

    def __init__(self, cfg: ExperimentConfig, hooks: EnvHooks, episodes: int,
                 chunk: int = 100, seed: int = TEST_SET_SEED):
        kwargs = {**cfg.env_kwargs(), **cfg.domain.test_env_kwargs}
        sizes = [min(chunk, episodes - start) for start in range(0, episodes, chunk)]
        self.envs = []
        try:
            for k, size in enumerate(sizes):
                self.envs.append(hooks.vector_env(cfg.env_id, size, seed + k, kwargs,
                                                  stream=EVAL_STREAM))
        except BaseException:
            self.close()
            raise
        self.snapshots = [env.snapshot() for env in self.envs]

    def rollout(self, policy: Policy, deterministic: bool = False,
                seed: int = 0) -> list[Episode]:
        """Return the policy's episodes on the test set (actions sampled from `seed`)."""
        episodes: list[Episode] = []
        for k, (env, snapshot) in enumerate(zip(self.envs, self.snapshots)):
            env.restore(snapshot)
            collector = EpisodeCollector(env, policy, seed * 1_000_003 + k, deterministic)
            episodes += collector.collect(env.num_envs)
        return episodes

    def close(self) -> None:
        """Close the envs."""
        for env in self.envs:
            env.close()


class TrainingRun(Run):
    """The episodic learner's run: policy, policy-gradient learner, evaluations, checkpoints.

    It consumes batches of episodes however they were collected: LocalTrainer collects them in
    this process, the learner node receives them over topics.
    """

    STATE_NAME = 'learner'
    INPUTS = ('episodes', 'weights/pi_neutral')

    def __init__(self, cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space, log: Callable[[str], None] = print,
                 resume: bool = False, tensorboard: bool = False,
                 hooks: EnvHooks | None = None):
        if cfg.off_policy:
            raise CoreInputError(f'{cfg.algorithm} learns every env step: it runs in the node '
                                 f'graph (python -m mixcvar_ros learner), not in an episodic '
                                 f'TrainingRun')
        device = cfg.torch_device()     # a cuda that is not there is refused before the run
        super().__init__(cfg, log, resume, tensorboard, hooks)
        if device.type != 'cpu':
            # One step per batch of whole episodes, on the policy that also acts: on the cpu.
            log(f'device {cfg.device}: '
                + ("pi_neutral's learner trains there; " if cfg.learns_neutral else '')
                + f'the {cfg.algorithm} policy-gradient learner stays on the cpu')
        self.obs_space, self.act_space = obs_space, act_space
        self.policy, value = build_policy(cfg, obs_space, act_space)
        self.learner = EpisodicPGLearner(self.policy, cfg.pg_config(), value)
        self.neutral_version = -1     # the pi_neutral version inside the policy (-1: fixed)
        self.iql_updates = 0
        self.pretrain_updates = 0     # leading updates that only trained pi_neutral
        install_fixed_neutral(self.policy, cfg, hooks)
        # SoR's level schedule and CeSoR's sampler of each episode's world (None: off).
        self.soft_risk = (SoftRiskConfig(cfg.alpha, cfg.max_updates, cfg.soft_risk_start,
                                         cfg.soft_risk_fraction)
                          if cfg.risk_schedule == 'soft' else None)
        self.sampler = (CrossEntropySampler(CESamplerConfig(
            ce_alpha=cfg.ce_alpha, w_clip=cfg.ce_w_clip,
            reference_fraction=cfg.ce_reference_fraction), seed=cfg.seed)
            if cfg.episode_sampler == 'cross_entropy' else None)
        self.best_eval_cvar = -float('inf')     # keep_best: the best evaluation's CVaR
        self.wasted = 0               # episodes that arrived from an older policy version
        if self.resuming:       # from the newest checkpoint whose every part is on disk
            self.resumed_from = self.resume_point()
            if self.resumed_from is None:
                self.no_resume_point('no complete checkpoint')
        if self.resuming:
            self.resume_state = load_state(
                node_state_path(self.run_dir, self.resumed_from, self.STATE_NAME),
                self.STATE_NAME)
            self.load_state(self.resume_state['run'])
            self.state_saved_at = self.resumed_from
        self.open_records()
        self.evaluations = (MetricsWriter(self.run_dir, keep_until=self.resumed_from,
                                          name='eval', columns=EVAL_COLUMNS)
                            if cfg.eval_every else None)
        self.eval_env: TestSet | None = None    # made at the first evaluation

    @property
    def learns_neutral(self) -> bool:
        """Return True when pi_neutral is learned during the run (by IQL or DQN)."""
        return self.cfg.learns_neutral

    @property
    def pretraining(self) -> bool:
        """Return True while batches only train pi_neutral (neutral_pretrain_episodes)."""
        return self.learns_neutral and self.episodes < self.cfg.neutral_pretrain_episodes

    @property
    def iql_due(self) -> bool:
        """Return True when pi_neutral must learn before the next batch.

        Every C updates; with neutral_pretrain_episodes after each pretraining batch, then
        never again (pi_neutral stays fixed).
        """
        if not self.learns_neutral or self.updates == 0:
            return False
        if self.cfg.neutral_pretrain_episodes:
            return self.updates == self.pretrain_updates
        return self.updates % self.cfg.iql_every == 0

    @property
    def weights_version(self) -> int:
        """Return the policy version: the updates applied so far."""
        return self.updates

    def budget_text(self) -> str:
        """Return the batch size and the update budget."""
        return f'N={self.cfg.batch_size}, {self.cfg.max_updates} updates'

    def peer_waits(self) -> dict[str, Callable[[], str]]:
        """Return what the run waits for from the bridge, the policy and the rollout."""
        return {'sim_bridge': lambda: f'the episodes of version {self.updates}',
                'policy': lambda: f'actions for version {self.updates}',
                'rollout': lambda: f'the episodes of version {self.updates}'}

    def collect_request(self, count: int | None = None, present: list | tuple = ()) -> dict:
        """Return a request for N episodes of the current version (or the batch's rest)."""
        count = count or self.cfg.batch_size
        return {'version': self.updates, 'neutral_version': self.neutral_version,
                'episodes': count, 'contexts': self.contexts(count, present)}

    @property
    def request_checkpoint(self) -> bool:
        """Return True at a checkpoint boundary whose state is not written yet."""
        return (self.updates % self.cfg.checkpoint_every == 0
                and self.state_saved_at != self.updates)

    def resume_text(self, epoch: int) -> str:
        """Return where the resumed run goes on from."""
        return f'resumed from the checkpoint at update {self.resumed_from} (epoch {epoch})'

    def policy_blob(self) -> bytes:
        """Return the weights the policy node needs from the learner (pi_adj and w for MIX)."""
        if self.cfg.algorithm == 'mix':
            return to_bytes(self.policy, 'pi_adj_w', self.updates,
                            skip=('neutral.', 'neutral_probs'), epoch=self.epoch)
        return to_bytes(self.policy, 'policy', self.updates, epoch=self.epoch)

    def load_neutral(self, blob: bytes) -> int:
        """Install IQL's actor weights as pi_neutral; return their version."""
        info = load_into(self.policy.neutral, blob, 'pi_neutral')
        self.neutral_version = info.version
        return info.version

    def apply_live(self, name: str, value: object) -> None:
        """Change a live parameter (LIVE_PARAMETERS); it takes effect at the next update."""
        if name not in LIVE_PARAMETERS:
            raise CoreInputError(f'{name} cannot change while a run is going')
        value = check_value(name, value)
        if name == 'lr':
            self.learner.set_learning_rate(value)
        elif name == 'alpha':
            self.learner.set_alpha(value)
        elif name == 'max_grad_norm':
            self.learner.config.max_grad_norm = value
        setattr(self.cfg, name, value)

    # --- resume state -----------------------------------------------------------------------

    def state(self) -> dict:
        """Return everything the next updates depend on (networks, optimisers, counters)."""
        learner = self.learner
        return {
            'policy': self.policy.state_dict(),
            'optimizer': learner.optimizer.state_dict(),
            'value_net': learner.value_net.state_dict() if learner.value_net else None,
            'value_optimizer': (learner.value_optimizer.state_dict()
                                if learner.value_optimizer else None),
            'learner_updates': learner.updates,
            'pg': {'lr': learner.config.lr, 'value_lr': learner.config.value_lr,
                   'alpha': learner.config.alpha,
                   'max_grad_norm': learner.config.max_grad_norm},
            'live': {name: getattr(self.cfg, name) for name in sorted(LIVE_PARAMETERS)},
            'config': dataclasses.asdict(self.cfg),
            'counters': {'updates': self.updates, 'episodes': self.episodes,
                         'env_steps': self.env_steps, 'wasted': self.wasted,
                         'iql_updates': self.iql_updates,
                         'pretrain_updates': self.pretrain_updates,
                         'neutral_version': self.neutral_version,
                         'best_eval_cvar': self.best_eval_cvar},
            'wall_time_s': time.monotonic() - self.started,
            'torch_rng': torch.get_rng_state(),
            'sampler': self.sampler.state() if self.sampler is not None else None,
        }

    def load_state(self, state: dict) -> None:
        """Continue from a state() of a run of the same experiment.

        The values changed live during that run are restored (they shaped it), except the
        budget and the checkpoint interval, which are this invocation's: a run can be resumed
        to go on longer. A read-only value that differs from the run's is refused.
        """
        # device is free: every state and checkpoint holds CPU tensors.
        self.check_same_config(state.get('config', {}), LIVE_PARAMETERS | {'run_dir', 'device'})
        learner = self.learner
        self.policy.load_state_dict(state['policy'])
        learner.optimizer.load_state_dict(state['optimizer'])
        if learner.value_net is not None:
            learner.value_net.load_state_dict(state['value_net'])
            learner.value_optimizer.load_state_dict(state['value_optimizer'])
        learner.updates = state['learner_updates']
        for name, value in state['pg'].items():
            setattr(learner.config, name, value)
        for name, value in state['live'].items():
            if name not in ('max_updates', 'checkpoint_every'):
                setattr(self.cfg, name, value)
        for name, value in state['counters'].items():
            setattr(self, name, value)
        self.started = time.monotonic() - state['wall_time_s']
        torch.set_rng_state(state['torch_rng'])
        if self.sampler is not None:
            self.sampler.load_state(state['sampler'])

    def required_states(self, update: int) -> list[str]:
        """Return the state files a checkpoint at this update needs besides this run's own."""
        return []

    def resume_point(self, before: int | None = None) -> int | None:
        """Return the newest checkpoint update (below `before`) whose state files all exist."""
        for update in reversed(checkpoint_updates(self.run_dir)):
            if before is not None and update >= before:
                continue
            own = node_state_path(self.run_dir, update, self.STATE_NAME)
            if own.exists() and all(Path(p).exists() for p in self.required_states(update)):
                return update
        return None

    def save_run_state(self, extra: dict | None = None) -> Path:
        """Write this run's state at the current update; drop checkpoints older than the last.

        The newest complete checkpoint before this one is kept: this one is complete only once
        the other nodes have written their parts.
        """
        path = save_state(node_state_path(self.run_dir, self.updates, self.STATE_NAME),
                          self.STATE_NAME, {'run': self.state(), **self.state_extra,
                                            **(extra or {})})
        self.state_saved_at = self.updates
        previous = self.resume_point(before=self.updates)
        for update in checkpoint_updates(self.run_dir):
            if previous is not None and update < previous:
                shutil.rmtree(update_dir(self.run_dir, update), ignore_errors=True)
        return path

    @property
    def checkpoint_due(self) -> bool:
        """Return True at the updates whose boundary is a checkpoint (0, every C', the end)."""
        return self.updates % self.cfg.checkpoint_every == 0 or self.done

    @property
    def done(self) -> bool:
        """Return True once the budget is spent: max_updates updates or max_env_steps steps."""
        cfg = self.cfg
        return self.updates >= cfg.max_updates or bool(
            cfg.max_env_steps and self.env_steps >= cfg.max_env_steps)

    def contexts(self, count: int | None = None,
                 present: list[Episode] | tuple = ()) -> list[dict] | None:
        """Return the reset options of the episodes a request starts (None: the env's own).

        A whole batch is n_orig reference episodes (tag REFERENCE_TAG, original p) and the
        rest from the sampler's p; given the episodes already `present`, the missing ones.
        """
        cfg = self.cfg
        if self.sampler is None and cfg.episode_len_curriculum == 'off':
            return None
        if self.sampler is None:
            wanted = [{'leader_probs': LAB_LEADER_PROBS, 'tag': 0}] * cfg.batch_size
        else:
            wanted = [{**c, 'tag': REFERENCE_TAG if reference else 0} for c, reference in zip(
                self.sampler.contexts(cfg.batch_size),
                self.sampler.reference_mask(cfg.batch_size))]
        if cfg.episode_len_curriculum == 'cesor':
            length = self.hooks.episode_len(self.episodes, cfg.max_updates * cfg.batch_size)
            wanted = [{**c, 'episode_len': float(length)} for c in wanted]
        have = [e.info.get('context_tag') == REFERENCE_TAG for e in present]
        for reference in (True, False):
            for _ in range(have.count(reference)):
                match = next((c for c in wanted if (c['tag'] == REFERENCE_TAG) == reference),
                             None)
                if match is not None:
                    wanted.remove(match)
        return wanted[:count] if count is not None else wanted

    def risk_batch(self, batch: list[Episode]
                   ) -> tuple[list[Episode], RiskBatch | None, np.ndarray | None]:
        """Return the batch (reference episodes first), its RiskBatch and its leader counts.

        The counts (in the batch's new order) are None without the sampler, the RiskBatch
        None without SoR and the sampler.
        """
        if self.soft_risk is None and self.sampler is None:
            return batch, None, None
        alpha = self.soft_risk.alpha(self.updates) if self.soft_risk else self.cfg.alpha
        if self.sampler is None:
            return batch, RiskBatch(alpha, np.ones(len(batch)), 0), None
        counts = counts_from_infos([e.info for e in batch])     # names a missing count
        if any('context_tag' not in e.info for e in batch):
            raise CoreInputError('an episode of the batch lacks its context tag: the '
                                 'cross-entropy sampler needs the Driving Game')
        reference = np.array([e.info['context_tag'] == REFERENCE_TAG for e in batch])
        order = np.argsort(~reference, kind='stable')
        counts, reference = counts[order], reference[order]
        return ([batch[i] for i in order],
                RiskBatch(alpha, self.sampler.weights(counts, reference), int(reference.sum())),
                counts)

    def update(self, batch: list[Episode], wasted: int = 0) -> dict:
        """Apply one update to a single-version batch; record and return its metrics row."""
        cfg = self.cfg
        batch, risk, counts = self.risk_batch(batch)
        neutral_only = self.pretraining     # the appendix's pre-training: pi_adj, w unchanged
        stats = self.learner.update(batch, risk, apply=not neutral_only)
        self.pretrain_updates += neutral_only
        if self.sampler is not None:
            self.sampler.update([e.total_reward for e in batch], counts,
                                np.arange(len(batch)) < risk.n_reference, cfg.alpha)
        self.updates += 1
        self.episodes += len(batch)
        self.env_steps += sum(e.length for e in batch)
        self.wasted += wasted
        final_x = [e.info['final_x'] for e in batch if 'final_x' in e.info]
        row = {
            'update': self.updates, 'episodes': self.episodes,
            'env_steps': self.env_steps, 'mean_return': stats.mean_return,
            'cvar_return': stats.cvar_return,
            'risk_averse_rate': cfg.domain.risk_averse_rate(batch),
            'grad_norm': stats.grad_norm, 'mean_w': stats.mean_w,
            'wall_time_s': round(time.monotonic() - self.started, 3),
            'q_alpha': stats.q_alpha, 'n_tail': stats.n_tail,
            'n_contributing': stats.n_contributing, 'objective_cvar': stats.objective_cvar,
            'final_x': float(np.mean(final_x)) if final_x else float('nan'),
            'wasted_fraction': self.wasted / max(1, self.wasted + self.episodes),
            'iql_updates': self.iql_updates,
            'lr': self.learner.config.lr, 'alpha': self.learner.config.alpha,
            'policy_version': self.updates, 'w_min': stats.w_min, 'w_max': stats.w_max,
            'adj_share': stats.adj_share, 'entropy_adj': stats.entropy_adj,
            'entropy_neutral': stats.entropy_neutral,
            'risk_alpha': risk.alpha if risk is not None else cfg.alpha,
            'is_weight_mean': float(np.mean(risk.weights)) if risk is not None else 1.0,
            **{f'ce_p_{key.removeprefix("leader_")}': float(p) for key, p in zip(
                LEADER_COUNT_KEYS, self.sampler.probs if self.sampler is not None
                else [float('nan')] * len(LEADER_COUNT_KEYS))},
            'neutral_only': int(neutral_only),
            **{name: getattr(stats, name) for name in EXPLORATION_COLUMNS},
        }
        self.record(row)
        if cfg.lr_decay_every and self.updates % cfg.lr_decay_every == 0:
            self.learner.set_learning_rate(self.learner.config.lr * cfg.lr_decay_factor)
        if self.tensorboard is not None:
            w = self.batch_weights(batch)
            if w is not None:
                self.tensorboard.histogram('w', w, self.updates)
        if cfg.eval_every and self.updates % cfg.eval_every == 0:
            self.evaluate()
        if self.updates % cfg.checkpoint_every == 0:
            self.save_checkpoints()
        return row

    def evaluate(self) -> list[dict]:
        """Roll out the fixed test set with the policy and record the rows in eval.csv.

        The policy sampled and greedy and, for MIX, each component alone (sampled). The test
        set is fixed (TestSet), so evaluations differ only by the policy; its episodes are
        never learned from. keep_best keeps the policy with the best sampled CVaR.
        """
        cfg = self.cfg
        if self.eval_env is None:
            self.eval_env = TestSet(cfg, self.hooks, cfg.eval_episodes)
        main = 'mixture' if cfg.algorithm == 'mix' else 'policy'
        policies: list[tuple[str, Policy, bool]] = [(main, self.policy, False),
                                                    (f'{main}_greedy', self.policy, True)]
        if cfg.algorithm == 'mix':
            policies += [('neutral', ComponentPolicy(self.policy, 'neutral'), False),
                         ('adjustable', ComponentPolicy(self.policy, 'adjustable'), False)]
        rows = []
        for index, (name, policy, greedy) in enumerate(policies):
            batch = self.eval_env.rollout(policy, greedy, seed=cfg.seed * 7 + index)
            returns = np.array([e.total_reward for e in batch])
            final_x = [e.info['final_x'] for e in batch if 'final_x' in e.info]
            rows.append({
                'update': self.updates, 'episodes': self.episodes, 'env_steps': self.env_steps,
                'policy': name, 'eval_episodes': len(batch),
                'mean_return': float(returns.mean()), 'cvar_return': cvar(returns, cfg.alpha),
                'risk_averse_rate': cfg.domain.risk_averse_rate(batch),
                'final_x': float(np.mean(final_x)) if final_x else float('nan'),
                'mean_length': float(np.mean([e.length for e in batch]))})
            self.evaluations.write(rows[-1])
        if cfg.keep_best != 'off' and rows[0]['cvar_return'] > self.best_eval_cvar:
            self.best_eval_cvar = rows[0]['cvar_return']
            save_checkpoint(self.run_dir / 'checkpoints' / BEST_POLICY, self.policy, 'policy',
                            self.updates)
        return rows

    def batch_weights(self, batch: list[Episode]) -> np.ndarray | None:
        """Return w(s) over a batch's states (None for a plain policy)."""
        obs = self.policy.obs_tensor(np.concatenate([e.observations for e in batch]))
        with torch.no_grad():
            w = self.policy.mixture_weight(obs)
        return None if w is None else w.numpy()

    def save_checkpoints(self) -> list[Path]:
        """Write every learnable part as safetensors under run_dir/checkpoints/.

        policy.safetensors is the whole policy (what the policy node deploys); for MIX the
        parts also go separately, as they travel between nodes: pi_adj_w (adjustable policy and
        weight) and pi_neutral (IQL's actor).
        """
        folder = self.run_dir / 'checkpoints'
        paths = [save_checkpoint(folder / 'policy.safetensors', self.policy, 'policy',
                                 self.updates)]
        if self.cfg.algorithm == 'mix':
            paths.append(save_checkpoint(folder / 'pi_adj_w.safetensors', self.policy,
                                         'pi_adj_w', self.updates,
                                         skip=('neutral.', 'neutral_probs')))
            neutral = getattr(self.policy, 'neutral', None)
            if isinstance(neutral, torch.nn.Module):
                paths.append(save_checkpoint(folder / 'pi_neutral.safetensors', neutral,
                                             'pi_neutral', self.iql_updates))
        return paths

    def finish(self) -> Path:
        """Write the final checkpoints and plots, close everything; return the run directory."""
        self.save_checkpoints()
        super().finish()
        if self.evaluations is not None:
            self.evaluations.close()
            if self.eval_env is not None:
                self.eval_env.close()
            plot_evaluations(self.run_dir, self.title, self.cfg.domain.risk_averse_meaning)
        return self.run_dir

    def progress_line(self) -> str:
        """Return the one-line progress report of the latest update."""
        row = self.last_row
        rate = row['env_steps'] / max(row['wall_time_s'], 1e-9)
        return (f'update {row["update"]}/{self.cfg.max_updates}  episodes {row["episodes"]}  '
                f'steps/s {rate:,.0f}  return {row["mean_return"]:.2f}  '
                f'CVaR {row["cvar_return"]:.2f}  risk-averse {row["risk_averse_rate"]:.2f}  '
                f'w {row["mean_w"]:.2f}')
