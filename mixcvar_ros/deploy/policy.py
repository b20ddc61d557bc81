"""An exported policy as a runtime sees it: its layout, its inputs and outputs, and acting.

The graph (mixcvar_ros.core.models.export) maps `obs` (and DRL-lim's `k`) to the deterministic
`action`; exported with sampling it also takes the noise inputs `uniform` and `normal` and gives
`sampled_action`, the policy's own sampling rule applied to that noise. `OnnxPolicy` runs it in
onnxruntime; the torch path (core.models.export.TorchPolicy) runs the module the graph was traced
from, through the same `DeployedPolicy` code. Inputs, outputs and metadata: docs/deploy.md.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mixcvar_ros.core.errors import CheckpointError

PREFIX = 'mixcvar_ros.'
FORMAT = 2          # metadata layout version: 2 adds the layout, noise inputs and docs
KINDS = ('categorical', 'gaussian', 'gaussian_mixture', 'squashed_gaussian',
         'quantile_discrete', 'quantile_continuous')
NOISE_INPUTS = ('uniform', 'normal')


@dataclass(frozen=True)
class Layout:
    """What the policy reads and writes: observation entries, action entries, the action box.

    Names come from the environment (MuJoCo joints and actuators: `hinge.position`, `slide`);
    `n_actions` > 0 marks a discrete action (one entry, an index below n_actions).
    """

    observation: tuple[str, ...]
    action: tuple[str, ...]
    low: tuple[float, ...] | None = None      # the action box (None for discrete actions)
    high: tuple[float, ...] | None = None
    n_actions: int = 0

    @property
    def obs_size(self) -> int:
        """Return the number of observation entries."""
        return len(self.observation)

    @property
    def act_size(self) -> int:
        """Return the number of action entries (1 for a discrete action)."""
        return len(self.action)

    def metadata(self) -> dict[str, str]:
        """Return the layout as metadata values (JSON text)."""
        return {'observation_names': json.dumps(list(self.observation)),
                'action_names': json.dumps(list(self.action)),
                'action_low': json.dumps(None if self.low is None else list(self.low)),
                'action_high': json.dumps(None if self.high is None else list(self.high)),
                'n_actions': str(self.n_actions)}

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str], architecture: Mapping) -> Layout:
        """Read a layout from metadata; a format-1 file gets generic names from its arch."""
        if 'observation_names' in meta:
            low, high = json.loads(meta['action_low']), json.loads(meta['action_high'])
            return cls(tuple(json.loads(meta['observation_names'])),
                       tuple(json.loads(meta['action_names'])),
                       None if low is None else tuple(low), None if high is None else tuple(high),
                       int(meta.get('n_actions', 0)))
        return generic_layout(architecture)


def generic_layout(arch: Mapping) -> Layout:
    """Return a layout with names obs[i] / action[i] from a policy's architecture."""
    if 'n_states' in arch:
        return Layout(('state',), ('action',), n_actions=int(arch['n_actions']))
    obs = int(arch.get('obs_dim', 0))
    observation = tuple(f'obs[{i}]' for i in range(obs))
    if 'n_actions' in arch:
        return Layout(observation, ('action',), n_actions=int(arch['n_actions']))
    act = int(arch['act_dim'])
    low, high = arch.get('action_low'), arch.get('action_high')
    return Layout(observation, tuple(f'action[{i}]' for i in range(act)),
                  None if low is None else tuple(low), None if high is None else tuple(high))


class Decision(NamedTuple):
    """One control step's result: the action, w(s) (mixtures) and pi_neutral's mean."""

    action: np.ndarray                 # (act_size,) in the policy's units, not yet clipped
    w: float | None                    # the mixture weight of pi_adj; None for plain policies
    neutral_mean: np.ndarray | None    # pi_neutral's mean action (Gaussian mixtures)


class DeployedPolicy:
    """What acting needs of an exported policy, whichever runtime computes its graph.

    A subclass sets the attributes below and implements `run(feeds, names)`.
    """

    kind: str
    tabular: bool
    version: int
    layout: Layout
    metadata: dict[str, str]
    input_widths: dict[str, int]     # input name -> columns (1 for obs of a tabular policy, k)
    output_names: tuple[str, ...]

    def run(self, feeds: dict[str, np.ndarray], names: Sequence[str]) -> list[np.ndarray]:
        """Return the named outputs for the inputs."""
        raise NotImplementedError

    @property
    def sampling(self) -> bool:
        """Return True if the graph gives sampled actions (it has noise inputs)."""
        return 'sampled_action' in self.output_names

    @property
    def has_neutral(self) -> bool:
        """Return True if the graph gives pi_neutral's mean (Gaussian mixtures)."""
        return 'neutral_mean' in self.output_names

    @property
    def tracks_k(self) -> bool:
        """Return True for DRL-lim, whose graph takes the tracking variable k."""
        return 'k' in self.input_widths

    def noise(self, batch: int, rng: np.random.Generator | None) -> dict[str, np.ndarray]:
        """Return the noise inputs for a batch: draws from rng, zeros without one."""
        out = {}
        for name in NOISE_INPUTS:
            if name in self.input_widths:
                shape = (batch, self.input_widths[name])
                if rng is None:
                    out[name] = np.zeros(shape, dtype=np.float32)
                elif name == 'uniform':
                    out[name] = rng.random(shape, dtype=np.float32)
                else:
                    out[name] = rng.standard_normal(shape, dtype=np.float32)
        return out

    def outputs(self, obs: np.ndarray, k: np.ndarray | None = None,
                noise: Mapping[str, np.ndarray] | None = None,
                rng: np.random.Generator | None = None,
                names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Return the graph's results, all or the named ones, for a batch of observations.

        Noise inputs are `noise`'s arrays, else draws from rng, else zeros.
        """
        obs = (np.asarray(obs, dtype=np.int64).reshape(-1) if self.tabular
               else np.asarray(obs, dtype=np.float32).reshape(-1, self.layout.obs_size))
        feeds = {'obs': obs, **self.noise(len(obs), rng)}
        feeds.update({n: np.asarray(v, dtype=np.float32) for n, v in (noise or {}).items()})
        if self.tracks_k:
            if k is None:
                raise CheckpointError('this policy (DRL-lim) needs its tracking variable k')
            feeds['k'] = np.asarray(k, dtype=np.float32).reshape(len(obs))
        names = list(self.output_names if names is None else names)
        return dict(zip(names, self.run(feeds, names)))

    def act(self, obs: np.ndarray, deterministic: bool = False,
            rng: np.random.Generator | None = None, k: np.ndarray | None = None) -> np.ndarray:
        """Return one action per row: the deterministic action, or a draw by the graph."""
        if deterministic:
            return self.outputs(obs, k, names=['action'])['action']
        if not self.sampling:
            raise CheckpointError('this file was exported without sampling (no '
                                  'sampled_action output): act deterministically or re-export')
        return self.outputs(obs, k, rng=rng or np.random.default_rng(),
                            names=['sampled_action'])['sampled_action']

    def initial_k(self, obs: np.ndarray) -> np.ndarray:
        """Return DRL-lim's k0 at episode-start observations (the `k0` output)."""
        rows = np.asarray(obs).reshape(-1, self.layout.obs_size)
        return self.outputs(rows, np.zeros(len(rows)), names=['k0'])['k0']

    def decide(self, obs: np.ndarray, deterministic: bool,
               rng: np.random.Generator | None = None, k: float | None = None) -> Decision:
        """Return the decision for one observation (what the controller does every tick)."""
        action = 'action' if deterministic else 'sampled_action'
        names = [action] + [n for n in ('w', 'neutral_mean') if n in self.output_names]
        out = self.outputs(obs, None if k is None else np.array([k]),
                           rng=None if deterministic else rng, names=names)
        w = out.get('w')
        neutral = out.get('neutral_mean')
        return Decision(np.asarray(out[action][0], dtype=np.float64).reshape(-1),
                        None if w is None else float(w[0]),
                        None if neutral is None else neutral[0].astype(np.float64))


def read_metadata(meta: Mapping[str, str], where: str) -> dict[str, str]:
    """Return our metadata (prefix removed), refusing a file that is not a policy export."""
    ours = {k.removeprefix(PREFIX): v for k, v in meta.items() if k.startswith(PREFIX)}
    if ours.get('kind') not in KINDS:
        raise CheckpointError(f'{where}: not a mixcvar_ros policy export (mixcvar_ros.kind is '
                              f'{ours.get("kind")!r}; expected one of {", ".join(KINDS)})')
    return ours


class OnnxPolicy(DeployedPolicy):
    """An exported policy run by onnxruntime (no torch)."""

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
        self.metadata = read_metadata(self.session.get_modelmeta().custom_metadata_map,
                                      str(self.path))
        self.kind = self.metadata['kind']
        self.tabular = self.metadata.get('tabular') == 'true'
        self.architecture = json.loads(self.metadata.get('architecture', '{}'))
        self.version = int(self.metadata.get('version', 0))
        self.layout = Layout.from_metadata(self.metadata, self.architecture)
        self.input_widths = {i.name: int(i.shape[1]) if len(i.shape) > 1 else 1
                             for i in self.session.get_inputs()}
        self.output_names = tuple(o.name for o in self.session.get_outputs())

    def run(self, feeds: dict[str, np.ndarray], names: Sequence[str]) -> list[np.ndarray]:
        """Return the named outputs of one onnxruntime call."""
        return self.session.run(list(names), feeds)
