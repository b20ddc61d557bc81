"""Policies out of Python: an ONNX graph of a trained policy, and its torch twin.

`ExportedPolicy` is the module the graph is traced from: observations (DRL-lim: and k) to the
deterministic `action` (Policy.mode, the actors' mean) and the distribution's parameters (for
MIX both components and w); with sampling, noise inputs `uniform` / `normal` to
`sampled_action`, the policy's own sampling rule applied to that noise. Episodic policies, SAC's
actor and the DRL acting modules export. `OnnxPolicy` (mixcvar_ros.deploy.policy) runs the file
without torch; `TorchPolicy` runs this module through the same code. Docs: docs/deploy.md.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.models.networks import LOG_STD_MAX, LOG_STD_MIN
from mixcvar_ros.core.models.policies import (CategoricalMixturePolicy, CategoricalMLPPolicy,
                                              GaussianMixturePolicy, GaussianMLPPolicy, Policy,
                                              TabularMixturePolicy, TabularSoftmaxPolicy)
from mixcvar_ros.deploy.policy import (FORMAT, PREFIX, DeployedPolicy, Layout, OnnxPolicy,
                                       generic_layout)

__all__ = ['ExportedPolicy', 'OnnxPolicy', 'TorchPolicy', 'compare', 'export_onnx',
           'policy_kind']

# The outputs besides `action` and `sampled_action`, per kind.
PARAMETERS = {'categorical': ('probs',), 'gaussian': ('mean', 'log_std'),
              'gaussian_mixture': ('w', 'adj_mean', 'adj_log_std', 'neutral_mean',
                                   'neutral_log_std'),
              'squashed_gaussian': ('mean', 'log_std'), 'quantile_discrete': ('score',),
              'quantile_continuous': ()}
INPUT_DOCS = {
    'obs': 'observations in the layout order, float32 (B, obs_size); a tabular policy takes '
           'int64 (B,) state indices',
    'k': "DRL-lim's tracking variable, float32 (B,): the k0 output at an episode's first "
         "observation, then k' = (k - r) / gamma after each reward r (gamma in the metadata)",
    'uniform': 'uniform [0, 1) draws, float32 (B, n): column 0 picks the mixture component '
               '(pi_adj where u < w) or the categorical action (inverse CDF); DRL with '
               'discrete actions: column 0 < epsilon explores, column 1 picks the action',
    'normal': 'standard normal draws, float32 (B, act_size): the Gaussian noise of the action',
}
OUTPUT_DOCS = {
    'action': 'the deterministic action: the most probable action (discrete), the mean of the '
              "mixture's heavier Gaussian, a Gaussian's mean, SAC's squashed mean, DRL's greedy "
              'action or actor mean',
    'sampled_action': "a draw of the policy's own sampling rule from the noise inputs "
                      '(Gaussian draws are unclipped, as in training: clip to the action box)',
    'probs': 'action probabilities (B, n_actions)',
    'mean': 'the Gaussian mean (SAC: before the tanh squash)',
    'log_std': 'the Gaussian log-std (SAC: before the squash)',
    'w': 'w(s), the mixture weight of pi_adj (B,)',
    'adj_mean': "pi_adj's mean", 'adj_log_std': "pi_adj's log-std",
    'neutral_mean': "pi_neutral's mean", 'neutral_log_std': "pi_neutral's log-std",
    'score': "what DRL maximises per action (B, n_actions): CVaR_alpha (mkv) or W(s, k, a) (lim)",
    'k0': "DRL-lim's initial k at these observations (B,); independent of the k input",
}


def _is_agent(source: object) -> bool:
    """Return True for a DRL agent (the DRL acting module with its config)."""
    return hasattr(source, 'acting') and hasattr(source, 'initial_k')


def policy_kind(policy: object) -> str:
    """Return which output layout a policy (or SAC actor, or DRL agent) exports to."""
    from mixcvar_ros.core.algorithms.sac import SquashedGaussianActor

    if isinstance(policy, GaussianMixturePolicy):
        return 'gaussian_mixture'
    if isinstance(policy, GaussianMLPPolicy):
        return 'gaussian'
    if isinstance(policy, (TabularSoftmaxPolicy, TabularMixturePolicy, CategoricalMLPPolicy,
                           CategoricalMixturePolicy)):
        return 'categorical'
    if isinstance(policy, SquashedGaussianActor):
        return 'squashed_gaussian'
    if _is_agent(policy):
        return 'quantile_discrete' if policy.discrete else 'quantile_continuous'
    raise CheckpointError(f'no ONNX export for {type(policy).__name__}')


class ExportedPolicy(nn.Module):
    """A policy as the exported graph computes it: named inputs to named outputs.

    `source` is an episodic Policy, SAC's SquashedGaussianActor or a DRLAgent; `epsilon` is
    the exploration rate of a discrete DRL agent's sampled action (its rate at the version).
    """

    def __init__(self, source: Any, sampling: bool = True, epsilon: float = 0.0):
        super().__init__()
        self.kind = policy_kind(source)
        self.sampling = bool(sampling)
        self.epsilon = float(epsilon)
        if _is_agent(source):
            self.agent = source
            self.policy = source.acting        # the registered module (eval(), parameters)
        else:
            self.agent = None
            self.policy = source
        self.tabular = bool(getattr(source, 'tabular', False))
        arch = self.architecture()
        if self.kind.startswith('quantile'):
            critic = arch['critic']
            self.obs_size = int(critic['obs_dim'])
            self.n_actions = int(critic.get('n_actions', 0))
            self.act_size = 1 if self.n_actions else int(critic['act_dim'])
            self.tracks_k = arch['variant'] == 'lim'
        else:
            self.obs_size = 1 if self.tabular else int(arch['obs_dim'])
            self.n_actions = int(arch.get('n_actions', 0))
            self.act_size = 1 if self.n_actions else int(arch['act_dim'])
            self.tracks_k = False
        self.noise_widths = self._noise_widths() if self.sampling else {}
        self.input_names = ['obs'] + (['k'] if self.tracks_k else []) + list(self.noise_widths)
        self.output_names = (['action'] + (['sampled_action'] if self.sampling else [])
                             + list(PARAMETERS[self.kind])
                             + (['k0'] if self.tracks_k else []))

    def architecture(self) -> dict:
        """Return what checkpoints record of the exported module: its arch."""
        return self.policy.architecture()

    def _noise_widths(self) -> dict[str, int]:
        """Return the columns of each noise input this kind's sampling rule reads."""
        if self.kind == 'categorical':
            return {'uniform': 1}
        if self.kind == 'gaussian_mixture':
            return {'uniform': 1, 'normal': self.act_size}
        if self.kind == 'quantile_discrete':
            return {'uniform': 2}
        return {'normal': self.act_size}

    def example_inputs(self) -> tuple[torch.Tensor, ...]:
        """Return one-row inputs of the right types, in input_names order."""
        obs = (torch.zeros(1, dtype=torch.long) if self.tabular
               else torch.zeros(1, self.obs_size, dtype=torch.float32))
        rest = [torch.zeros(1)] if self.tracks_k else []
        return (obs, *rest, *[torch.zeros(1, w) for w in self.noise_widths.values()])

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Return the outputs named by output_names for inputs in input_names order."""
        named = dict(zip(self.input_names, inputs))
        out = self.named_outputs(named)
        return tuple(out[n] for n in self.output_names)

    def named_outputs(self, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Return every output of this kind as a dict."""
        if self.kind == 'categorical':
            return self._categorical(x)
        if self.kind in ('gaussian', 'gaussian_mixture'):
            return self._gaussian(x)
        if self.kind == 'squashed_gaussian':
            mean, log_std = self.policy(x['obs'])
            scale, bias = self.policy.action_scale, self.policy.action_bias
            out = {'action': torch.tanh(mean) * scale + bias, 'mean': mean, 'log_std': log_std}
            if self.sampling:
                out['sampled_action'] = torch.tanh(mean + log_std.exp() * x['normal']) * scale \
                    + bias
            return out
        return self._quantile(x)

    def _categorical(self, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        policy, obs = self.policy, x['obs']
        if isinstance(policy, TabularSoftmaxPolicy):
            probs = policy.log_probs(obs).exp()
        elif isinstance(policy, TabularMixturePolicy):
            probs = policy.probs(obs)
        elif isinstance(policy, CategoricalMLPPolicy):
            probs = policy.actor.log_probs(obs).exp()
        else:       # the mixture in probability space (ONNX has no logaddexp)
            logits, w_logit = policy.adjustable(obs)
            w = torch.sigmoid(w_logit).unsqueeze(-1)
            probs = (w * torch.softmax(logits, dim=-1)
                     + (1.0 - w) * policy.neutral.log_probs(obs).exp())
        out = {'action': probs.argmax(-1), 'probs': probs}
        if self.sampling:       # the inverse CDF at u times the total (rounding-safe)
            cumulative = torch.cumsum(probs, dim=-1)
            draw = x['uniform'][:, :1].to(probs.dtype) * cumulative[:, -1:]
            out['sampled_action'] = (draw > cumulative).sum(-1).clamp(max=probs.shape[-1] - 1)
        return out

    def _gaussian(self, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        policy, obs = self.policy, x['obs']
        if self.kind == 'gaussian':
            mean = policy.actor.mean(obs)
            log_std = policy.actor.clamped_log_std().expand_as(mean)
            out = {'action': mean, 'mean': mean, 'log_std': log_std}
            if self.sampling:
                out['sampled_action'] = mean + x['normal'] * log_std.exp()
            return out
        mean, w_logit = policy._adjustable(obs)
        neutral_mean = policy.neutral.mean(obs)
        adj_log_std = policy.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).expand_as(mean)
        neutral_log_std = policy.neutral.clamped_log_std().expand_as(neutral_mean)
        w = torch.sigmoid(w_logit)
        out = {'action': torch.where((w_logit >= 0).unsqueeze(-1), mean, neutral_mean),
               'w': w, 'adj_mean': mean, 'adj_log_std': adj_log_std,
               'neutral_mean': neutral_mean, 'neutral_log_std': neutral_log_std}
        if self.sampling:       # GaussianMixturePolicy.sample's rule, on the given noise
            pick = (x['uniform'][:, 0] < w).unsqueeze(-1)
            chosen = torch.where(pick, mean, neutral_mean)
            log_std = torch.where(pick, adj_log_std, neutral_log_std)
            out['sampled_action'] = chosen + x['normal'] * log_std.exp()
        return out

    def _quantile(self, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        agent, acting, obs = self.agent, self.policy, x['obs']
        k = x['k'] if self.tracks_k else torch.zeros(obs.shape[0])
        out: dict[str, torch.Tensor] = {}
        if self.tracks_k:
            out['k0'] = agent.initial_k(obs)
        if self.kind == 'quantile_discrete':    # DRLAgent.act's greedy and epsilon rules
            score = acting.score(acting.critic.unsorted(obs), k.unsqueeze(-1), is_sorted=False)
            out.update(action=score.argmax(-1), score=score)
            if self.sampling:
                random = (x['uniform'][:, 1] * self.n_actions).long().clamp(
                    max=self.n_actions - 1)
                out['sampled_action'] = torch.where(x['uniform'][:, 0] < self.epsilon, random,
                                                    out['action'])
            return out
        actor = acting.actor
        mean = actor.mean(acting.actor_input(obs, k))
        out['action'] = mean
        if self.sampling:
            if agent.config.actor_gradient == 'likelihood':
                std = actor.clamped_log_std().exp()
            else:
                std = agent.config.explore_std * actor.action_scale
            low, high = actor.action_bias - actor.action_scale, \
                actor.action_bias + actor.action_scale
            out['sampled_action'] = torch.maximum(torch.minimum(mean + std * x['normal'], high),
                                                  low)
        return out

    def default_layout(self) -> Layout:
        """Return a layout with generic names (when the environment gives none)."""
        arch = self.architecture()
        if self.kind.startswith('quantile'):
            inner = dict(arch['critic'])
            if arch['actor'] is not None:
                inner.update(act_dim=arch['actor']['act_dim'],
                             action_low=arch['actor']['action_low'],
                             action_high=arch['actor']['action_high'])
            arch = inner
        return generic_layout(arch)

    def docs(self) -> dict[str, str]:
        """Return the metadata describing inputs and outputs (JSON text)."""
        inputs = {name: INPUT_DOCS[name] for name in self.input_names}
        return {'inputs': json.dumps(inputs), 'outputs': json.dumps(
            {name: OUTPUT_DOCS[name] for name in self.output_names})}


def as_exported(policy: Policy | ExportedPolicy) -> ExportedPolicy:
    """Return the ExportedPolicy of a policy (itself if it is one)."""
    return policy if isinstance(policy, ExportedPolicy) else ExportedPolicy(policy)


def export_onnx(policy: Policy | ExportedPolicy, path: str | Path, metadata: dict[str, Any],
                layout: Layout | None = None) -> Path:
    """Write the policy as an ONNX model (dynamic batch) with its metadata; return the path.

    `metadata` adds entries (version, experiment, algorithm, run, ...); `layout` names the
    observation and action entries (default: generic names from the architecture).
    """
    import onnx

    path = Path(path)
    module = as_exported(policy).eval()
    names = module.output_names
    with warnings.catch_warnings():       # torch's notice that this exporter is the older one
        warnings.simplefilter('ignore')
        torch.onnx.export(module, module.example_inputs(), str(path),
                          input_names=module.input_names, output_names=list(names),
                          dynamo=False, dynamic_axes={n: {0: 'batch'} for n in (
                              *module.input_names, *names)})
    model = onnx.load(str(path))
    missing = set(module.input_names) - {i.name for i in model.graph.input}
    if missing:
        raise CheckpointError(f'the traced graph lost its inputs {sorted(missing)}')
    info = {'kind': module.kind, 'tabular': str(module.tabular).lower(), 'format': str(FORMAT),
            'architecture': json.dumps(module.architecture(), sort_keys=True),
            **(layout or module.default_layout()).metadata(), **module.docs(),
            **({'epsilon': str(module.epsilon)} if module.kind == 'quantile_discrete' else {}),
            **{k: str(v) for k, v in metadata.items()}}
    for key, value in info.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = PREFIX + key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


class TorchPolicy(DeployedPolicy):
    """An ExportedPolicy run by torch, through the runtime code the ONNX file goes through."""

    def __init__(self, module: Policy | ExportedPolicy, layout: Layout | None = None,
                 metadata: dict[str, Any] | None = None):
        self.module = as_exported(module).eval()
        m = self.module
        self.kind, self.tabular = m.kind, m.tabular
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.version = int(self.metadata.get('version', 0))
        self.layout = layout or m.default_layout()
        self.input_widths = {'obs': m.obs_size, **({'k': 1} if m.tracks_k else {}),
                             **m.noise_widths}
        self.output_names = tuple(m.output_names)
        self.architecture = m.architecture()

    def run(self, feeds: dict[str, np.ndarray], names: Sequence[str]) -> list[np.ndarray]:
        """Return the named outputs of one forward pass."""
        inputs = [torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in
                  self.module.input_names]
        with torch.inference_mode():
            out = self.module.named_outputs(dict(zip(self.module.input_names, inputs)))
        return [out[n].numpy() for n in names]


def compare(path: str | Path, policy: Policy | ExportedPolicy, obs: np.ndarray,
            k: np.ndarray | None = None, seed: int = 0) -> dict[str, float]:
    """Return the largest |onnxruntime - torch| of each output, both fed the same noise."""
    exported, twin = OnnxPolicy(path), TorchPolicy(policy)
    batch = len(np.asarray(obs).reshape(len(obs), -1))
    noise = twin.noise(batch, np.random.default_rng(seed))
    if twin.tracks_k and k is None:
        k = np.asarray(twin.initial_k(obs))
    got = exported.outputs(obs, k, noise)
    want = twin.outputs(obs, k, noise)
    return {name: float(np.max(np.abs(got[name].astype(np.float64)
                                      - want[name].astype(np.float64)), initial=0.0))
            for name in twin.output_names}
