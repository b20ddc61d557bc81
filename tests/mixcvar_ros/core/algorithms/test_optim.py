"""Adam and SGD against torch.optim: the same bits, the same state_dict, and no torch._dynamo."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.algorithms.optim import SGD, Adam, make_optimizer


def _nets(seed: int = 0) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))
    twin = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))
    twin.load_state_dict(net.state_dict())
    return net, twin


def _step(net: torch.nn.Module, opt, k: int) -> None:
    opt.zero_grad()
    x = torch.linspace(-1, 1, 40).reshape(8, 5) * (k + 1)
    net(x).sin().pow(2).sum().backward()
    opt.step()


@pytest.mark.parametrize('kind', ['adam', 'sgd'])
def test_steps_are_torchs_bit_for_bit(kind):
    ours_net, torch_net = _nets()
    ours = make_optimizer(kind, list(ours_net.parameters()), 3e-2)
    reference = (torch.optim.Adam(torch_net.parameters(), lr=3e-2, fused=True) if kind == 'adam'
                 else torch.optim.SGD(torch_net.parameters(), lr=3e-2))
    for k in range(12):
        if k == 6:                                  # a learning-rate change between steps
            for opt in (ours, reference):
                opt.param_groups[0]['lr'] = 1e-2
        _step(ours_net, ours, k)
        _step(torch_net, reference, k)
        assert all(torch.equal(a, b) for a, b in zip(ours_net.parameters(),
                                                     torch_net.parameters())), k
    mine, theirs = ours.state_dict(), reference.state_dict()
    assert mine['param_groups'] == theirs['param_groups']
    assert mine['state'].keys() == theirs['state'].keys()
    for i, state in theirs['state'].items():
        assert mine['state'][i].keys() == state.keys()
        for name, value in state.items():
            assert value.dtype == mine['state'][i][name].dtype
            assert torch.equal(mine['state'][i][name], value), (i, name)


def test_states_load_across_torch_and_ours_and_continue_exactly():
    ours_net, torch_net = _nets(1)
    ours = Adam(ours_net.parameters(), 1e-2)
    reference = torch.optim.Adam(torch_net.parameters(), lr=1e-2, fused=True)
    for k in range(3):
        _step(ours_net, ours, k)
        _step(torch_net, reference, k)
    # torch's state into ours, ours into torch: both continue as the uninterrupted ones do
    from_torch_net, from_ours_net = _nets(2)
    from_torch_net.load_state_dict(torch_net.state_dict())
    from_ours_net.load_state_dict(ours_net.state_dict())
    from_torch = Adam(from_torch_net.parameters(), 1.0)
    from_torch.load_state_dict(reference.state_dict())
    from_ours = torch.optim.Adam(from_ours_net.parameters(), lr=1.0, fused=True)
    from_ours.load_state_dict(copy.deepcopy(ours.state_dict()))    # torch's load shares tensors
    assert from_torch.param_groups[0]['lr'] == 1e-2           # saved hyperparameters win
    for k in range(3, 6):
        for net, opt in ((ours_net, ours), (torch_net, reference),
                         (from_torch_net, from_torch), (from_ours_net, from_ours)):
            _step(net, opt, k)
    for net in (torch_net, from_torch_net, from_ours_net):
        assert all(torch.equal(a, b) for a, b in zip(ours_net.parameters(), net.parameters()))
    # a loaded state is a copy: stepping the loaded optimizer leaves the source untouched
    assert not from_torch.state[next(from_torch_net.parameters())]['exp_avg'] is \
        reference.state[next(torch_net.parameters())]['exp_avg']


def test_bad_arguments_and_mismatched_states_are_refused():
    net, _ = _nets()
    with pytest.raises(CoreInputError, match='optimizer must be one of'):
        make_optimizer('rmsprop', list(net.parameters()), 1e-3)
    with pytest.raises(CoreInputError, match='at least one parameter'):
        Adam([], 1e-3)
    with pytest.raises(CoreInputError, match='lr must be >= 0'):
        SGD(net.parameters(), float('nan'))
    small = torch.nn.Linear(2, 2)
    with pytest.raises(CoreInputError, match=r'\[2\] parameters per group, expected \[4\]'):
        Adam(net.parameters(), 1e-3).load_state_dict(Adam(small.parameters(), 1e-3).state_dict())


def test_zero_grad_forgets_or_zeroes():
    net, _ = _nets()
    opt = SGD(net.parameters(), 0.1)
    net(torch.ones(1, 5)).sum().backward()
    opt.zero_grad(set_to_none=False)
    assert all(p.grad is not None and not p.grad.any() for p in net.parameters())
    opt.zero_grad()
    assert all(p.grad is None for p in net.parameters())


def test_training_never_imports_torch_dynamo():
    code = ('import sys, torch\n'
            'from mixcvar_ros.core.algorithms.optim import make_optimizer\n'
            'net = torch.nn.Linear(3, 2)\n'
            'for kind in ("adam", "sgd"):\n'
            '    opt = make_optimizer(kind, list(net.parameters()), 1e-3)\n'
            '    net(torch.ones(2, 3)).sum().backward(); opt.step(); opt.zero_grad()\n'
            '    opt.load_state_dict(opt.state_dict())\n'
            'print("torch._dynamo" in sys.modules)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == 'False'
