"""The training device: cuda refused without CUDA, and every learner's update on its device.

There is no GPU on the machines these tests run on. The updates run on torch's 'meta' device
instead: tensors with shapes and no values, where any op that meets a CPU tensor (a constant or
a batch left behind) raises, as it would on cuda. Meta tensors have no values to read, so the
`meta_values` fixture gives the few Python reads of a loss (finiteness checks, logged floats)
placeholders; the CPU numbers are the seeded tests' job (test_sac.py, test_drl.py, ...).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mixcvar_ros.core.algorithms.device import CPU, DEVICES, batch_to, resolve_device
from mixcvar_ros.core.algorithms.dqn import DQN, DQNConfig
from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
from mixcvar_ros.core.algorithms.iql import IQL, IQLConfig, TransitionBatch
from mixcvar_ros.core.algorithms.sac import SAC, SACConfig
from mixcvar_ros.core.data.ring_buffer import ReplayBuffer
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.checkpoint import read_info, to_bytes
from mixcvar_ros.core.runs.runstate import load_state, save_state

META = torch.device('meta')
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason='this machine has CUDA')


@pytest.fixture
def meta_values(monkeypatch):
    """Let Python read placeholder values of meta tensors (bool True, floats 0.0)."""
    def placeholder(name, value):
        real = getattr(torch.Tensor, name)

        def read(self, *args):
            if self.is_meta:
                return value(self)
            return real(self, *args)
        return read
    monkeypatch.setattr(torch.Tensor, '__bool__', placeholder('__bool__', lambda t: True))
    monkeypatch.setattr(torch.Tensor, '__float__', placeholder('__float__', lambda t: 0.0))
    monkeypatch.setattr(torch.Tensor, 'tolist', placeholder(
        'tolist', lambda t: [0.0] * t.numel() if t.dim() else 0.0))


def replay(act_dim: int | None, n: int = 200) -> ReplayBuffer:
    """Return a replay buffer of n random 5-dim transitions (act_dim None: 3 discrete)."""
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(1000, 5, act_dim, seed=0)
    actions = rng.integers(0, 3, n) if act_dim is None else rng.uniform(-1, 1, (n, act_dim))
    buffer.add(rng.normal(size=(n, 5)), actions, rng.normal(size=n), rng.normal(size=(n, 5)),
               (rng.random(n) < 0.1).astype(float), rng.normal(size=n))
    return buffer


def transitions(discrete: bool):
    """Return sample(k): k random transitions as CPU tensors, for IQL and DQN."""
    def sample(k: int) -> TransitionBatch:
        rng = np.random.default_rng(k)
        return TransitionBatch.from_arrays({
            'obs': rng.normal(size=(k, 5)), 'rewards': rng.normal(size=k),
            'actions': rng.integers(0, 3, k) if discrete else rng.uniform(-1, 1, (k, 2)),
            'next_obs': rng.normal(size=(k, 5)), 'terminals': np.zeros(k)}, discrete)
    return sample


def tensors_of(learner) -> dict[str, torch.Tensor]:
    """Return every parameter, buffer and optimiser tensor of a learner, by a readable name."""
    out = {}
    for owner, value in vars(learner).items():
        if isinstance(value, torch.nn.Module):
            out.update({f'{owner}.{k}': t for k, t in value.state_dict(keep_vars=True).items()})
        elif hasattr(value, 'state') and hasattr(value, 'param_groups'):     # an optimizer
            out.update({f'{owner}.{i}.{k}': t for i, s in enumerate(value.state.values())
                        for k, t in s.items() if isinstance(t, torch.Tensor)})
    return out


SAC_SMALL = SACConfig(hidden=(16, 16), batch_size=32)
IQL_SMALL = IQLConfig(hidden=(16, 16), batch_size=32, transitions_per_update=64)
DQN_SMALL = DQNConfig(hidden=(16, 16), batch_size=32, transitions_per_update=64)

LEARNERS = {
    'sac': lambda device: SAC(5, 2, [-1, -1], [1, 1], SAC_SMALL, device=device),
    'sac_fixed_alpha': lambda device: SAC(5, 2, [-1, -1], [1, 1], SACConfig(
        hidden=(16, 16), batch_size=32, autotune=False), device=device),
    **{f'drl_{variant}_{gradient}': (
        lambda device, v=variant, g=gradient: DRLAgent(5, DRLConfig(
            variant=v, hidden=(16, 16), n_quantiles=8, actor_gradient=g), act_dim=2,
            device=device))
       for variant in ('mkv', 'lim') for gradient in ('likelihood', 'dpg')},
    **{f'drl_{variant}_discrete': (
        lambda device, v=variant: DRLAgent(5, DRLConfig(variant=v, hidden=(16, 16),
                                                        n_quantiles=8), n_actions=3,
                                           device=device))
       for variant in ('mkv', 'lim')},
    'iql': lambda device: IQL(5, IQL_SMALL, act_dim=2, action_low=[-1, -1],
                              action_high=[1, 1], device=device),
    'iql_discrete': lambda device: IQL(5, IQL_SMALL, n_actions=3, device=device),
    'dqn': lambda device: DQN(5, 3, DQN_SMALL, device),
    'dqn_double': lambda device: DQN(5, 3, DQNConfig(hidden=(16, 16), batch_size=32,
                                                     transitions_per_update=64,
                                                     target='double'), device),
}


def train_once(name: str, learner) -> None:
    """Apply one update of the learner on CPU data, as its run gives it."""
    if name.startswith(('iql', 'dqn')):
        learner.train(transitions(learner.discrete))
    else:
        learner.update(replay(None if name.endswith('discrete') else 2).sample(32))


@no_cuda
def test_cuda_is_refused_naming_the_parameter_and_why():
    with pytest.raises(CoreInputError, match=r"device is 'cuda' but torch\.cuda\.is_available"
                                             r"\(\) is False .*use device:=cpu"):
        resolve_device('cuda')
    # A config may name cuda where no run starts (a campaign's head): refused when used.
    cfg = ExperimentConfig(device='cuda')
    with pytest.raises(CoreInputError, match='torch.cuda.is_available'):
        cfg.torch_device()


def test_the_parameter_takes_cpu_or_cuda_and_cpu_by_default():
    assert DEVICES == ('cpu', 'cuda') and ExperimentConfig().device == 'cpu'
    assert ExperimentConfig().torch_device() == CPU == resolve_device('cpu')
    with pytest.raises(CoreInputError, match=r"device must be one of \('cpu', 'cuda'\), got "
                                             r"'tpu'"):
        ExperimentConfig(device='tpu')


def test_a_batch_moves_whole_and_stays_itself_where_it_is():
    batch = replay(2).sample(8)
    assert batch_to(batch, CPU) is batch
    moved = batch_to(batch, META)
    assert type(moved) is type(batch) and all(t.is_meta for t in moved)
    assert [t.shape for t in moved] == [t.shape for t in batch]


@pytest.mark.parametrize('name', list(LEARNERS))
def test_every_network_and_optimiser_state_lives_and_updates_on_the_device(name, meta_values):
    learner = LEARNERS[name](META)
    train_once(name, learner)       # an op that met a CPU tensor would have raised
    found = tensors_of(learner)
    assert found and all(t.is_meta for t in found.values()), \
        [k for k, t in found.items() if not t.is_meta]
    assert any('optimizer' in k for k in found)         # the Adam moments and steps too
    generator = getattr(learner, 'generator', None)     # the draws stay on the CPU
    assert generator is None or generator.device == CPU


# Loading values into meta tensors keeps none of them: torch says so for each one.
@pytest.mark.filterwarnings('ignore:for .*copying from a non-meta parameter:UserWarning')
@pytest.mark.parametrize('name', ['sac', 'drl_lim_likelihood', 'iql', 'dqn'])
def test_a_cpu_state_on_disk_loads_onto_the_device(name, tmp_path, meta_values):
    trained = LEARNERS[name](CPU)
    train_once(name, trained)
    path = save_state(tmp_path / 'state.safetensors', 'agent', trained.state())
    state = load_state(path, 'agent')
    assert all(t.device == CPU for t in tensors_of(trained).values())
    elsewhere = LEARNERS[name](META)
    elsewhere.load_state(state)
    assert all(t.is_meta for t in tensors_of(elsewhere).values())
    train_once(name, elsewhere)     # and goes on training there


@pytest.mark.parametrize('name', ['sac', 'drl_mkv_dpg', 'iql', 'dqn'])
def test_the_blob_of_a_cpu_learner_is_its_weights_on_the_cpu(name):
    learner = LEARNERS[name](CPU)
    train_once(name, learner)
    module = getattr(learner, 'acting', None) or learner.actor
    _, tensors = read_info(to_bytes(module, 'weights'))
    own = module.state_dict()
    assert set(tensors) == set(own)
    assert all(t.device == CPU and torch.equal(t, own[k]) for k, t in tensors.items())
