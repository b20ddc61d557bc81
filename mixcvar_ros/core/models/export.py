"""Policies out of Python: an ONNX graph of a trained policy, and running it without torch.

The graph maps a batch of observations to the deterministic action (Policy.mode) and to the
parameters of the action distribution (probabilities, or means and log-stds; for MIX both
components and w), so a runtime can act either way. `OnnxPolicy` runs it in onnxruntime and
samples as the torch policies do, with a numpy generator. Inputs, outputs and the two rules
per policy kind: docs/watching.md.
"""

from __future__ import annotations

import json
import warnings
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

OUTPUTS = {'categorical': ('action', 'probs'), 'gaussian': ('action', 'mean', 'log_std'),
           'gaussian_mixture': ('action', 'w', 'adj_mean', 'adj_log_std', 'neutral_mean',
                                'neutral_log_std')}


def policy_kind(policy: Policy) -> str:
    """Return which output layout a policy exports to."""
    if isinstance(policy, GaussianMixturePolicy):
        return 'gaussian_mixture'
    if isinstance(policy, GaussianMLPPolicy):
        return 'gaussian'
    if isinstance(policy, (TabularSoftmaxPolicy, TabularMixturePolicy, CategoricalMLPPolicy,
                           CategoricalMixturePolicy)):
        return 'categorical'
    raise CheckpointError(f'no ONNX export for {type(policy).__name__}')


class ExportedPolicy(nn.Module):
    """A policy as the exported graph computes it: obs -> (action, distribution parameters)."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy
        self.kind = policy_kind(policy)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Return the outputs of OUTPUTS[kind] for a batch of observations."""
        policy = self.policy
        if self.kind == 'categorical':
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
            return probs.argmax(-1), probs
        if self.kind == 'gaussian':
            mean = policy.actor.mean(obs)
            return mean, mean, policy.actor.clamped_log_std().expand_as(mean)
        mean, w_logit = policy._adjustable(obs)
        neutral_mean = policy.neutral.mean(obs)
        action = torch.where((w_logit >= 0).unsqueeze(-1), mean, neutral_mean)
        return (action, torch.sigmoid(w_logit), mean,
                policy.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).expand_as(mean), neutral_mean,
                policy.neutral.clamped_log_std().expand_as(neutral_mean))


def example_input(policy: Policy) -> torch.Tensor:
    """Return a one-row input of the policy's observation type."""
    if policy.tabular:
        return torch.zeros(1, dtype=torch.long)
    return torch.zeros(1, policy.arch['obs_dim'], dtype=torch.float32)


def export_onnx(policy: Policy, path: str | Path, metadata: dict[str, Any]) -> Path:
    """Write the policy as an ONNX model (dynamic batch) with metadata; return the path."""
    import onnx

    path = Path(path)
    module = ExportedPolicy(policy).eval()
    names = OUTPUTS[module.kind]
    with warnings.catch_warnings():       # torch's notice that this exporter is the older one
        warnings.simplefilter('ignore')
        torch.onnx.export(module, (example_input(policy),), str(path), input_names=['obs'],
                          output_names=list(names), dynamo=False,
                          dynamic_axes={'obs': {0: 'batch'},
                                        **{n: {0: 'batch'} for n in names}})
    model = onnx.load(str(path))
    info = {'kind': module.kind, 'tabular': str(policy.tabular).lower(),
            'architecture': json.dumps(policy.architecture(), sort_keys=True), **{
                k: str(v) for k, v in metadata.items()}}
    for key, value in info.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = f'mixcvar_ros.{key}', value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


class OnnxPolicy:
    """An exported policy run by onnxruntime: deterministic or sampled actions, no torch."""

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime

        self.path = Path(path)
        options = onnxruntime.SessionOptions()
        # One thread, as torch in the graph's processes: small forward passes, shared cores.
        options.intra_op_num_threads = options.inter_op_num_threads = threads
        try:
            self.session = onnxruntime.InferenceSession(str(self.path), options,
                                                        providers=['CPUExecutionProvider'])
        except Exception as exc:          # onnxruntime raises its own error types
            raise CheckpointError(f'{self.path}: not an ONNX model onnxruntime can load '
                                  f'({exc})') from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = {k.removeprefix('mixcvar_ros.'): v for k, v in meta.items()
                         if k.startswith('mixcvar_ros.')}
        if self.metadata.get('kind') not in OUTPUTS:
            raise CheckpointError(f'{self.path}: not a mixcvar_ros policy export (no '
                                  f'mixcvar_ros.kind metadata)')
        self.kind = self.metadata['kind']
        self.tabular = self.metadata.get('tabular') == 'true'
        self.architecture = json.loads(self.metadata.get('architecture', '{}'))
        self.version = int(self.metadata.get('version', 0))

    def outputs(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Return the graph's outputs for a batch of observations."""
        obs = (np.asarray(obs, dtype=np.int64).reshape(-1) if self.tabular
               else np.asarray(obs, dtype=np.float32))
        values = self.session.run(None, {'obs': obs})
        return dict(zip(OUTPUTS[self.kind], values))

    def act(self, obs: np.ndarray, deterministic: bool = False,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Return one action per row: the mode, or a draw by the module doc's rules."""
        out = self.outputs(obs)
        if deterministic:
            return out['action']
        rng = rng or np.random.default_rng()
        if self.kind == 'categorical':
            cumulative = np.cumsum(out['probs'], axis=1)
            draws = rng.random((len(cumulative), 1)) * cumulative[:, -1:]
            return np.minimum((draws > cumulative).sum(axis=1), cumulative.shape[1] - 1)
        if self.kind == 'gaussian':
            mean, std = out['mean'], np.exp(out['log_std'])
            return mean + std * rng.standard_normal(mean.shape)
        pick = rng.random(len(out['w'])) < out['w']
        mean = np.where(pick[:, None], out['adj_mean'], out['neutral_mean'])
        std = np.exp(np.where(pick[:, None], out['adj_log_std'], out['neutral_log_std']))
        return mean + std * rng.standard_normal(mean.shape)


def compare(path: str | Path, policy: Policy, obs: np.ndarray) -> dict[str, float]:
    """Return the largest |onnxruntime - torch| of each output over the observations."""
    exported = OnnxPolicy(path)
    module = ExportedPolicy(policy).eval()
    with torch.no_grad():
        expected = [t.numpy() for t in module(policy.obs_tensor(obs))]
    got = exported.outputs(obs)
    return {name: float(np.max(np.abs(got[name].astype(np.float64)
                                      - want.astype(np.float64)), initial=0.0))
            for name, want in zip(OUTPUTS[module.kind], expected)}
