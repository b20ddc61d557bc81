"""Adam and plain SGD with torch.optim's update and state layout, without torch._dynamo.

Every `torch.optim.Optimizer` imports `torch._dynamo` on construction and on each step (1.2-1.5 s
of a run's start-up, docs/performance.md), though no command here compiles anything. These two
call the same kernels (`torch._fused_adam_`, an in-place add), so a run's numbers are the same
bits, and their `state_dict()` is torch's: checkpoints written with either load into the other.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Sequence
from typing import Any

import torch
from torch import nn

from mixcvar_ros.core.errors import CoreInputError

OPTIMIZERS = ('adam', 'sgd')


class _Optimizer:
    """Param groups, per-parameter state and torch's state_dict format; subclasses step."""

    defaults: dict[str, Any] = {}

    def __init__(self, params: Iterable[nn.Parameter], lr: float):
        params = list(params)
        if not params:
            raise CoreInputError('an optimizer needs at least one parameter')
        if not lr >= 0:
            raise CoreInputError(f'lr must be >= 0, got {lr}')
        kinds = {(p.dtype, p.device) for p in params}
        if len(kinds) > 1 or not params[0].is_floating_point():
            raise CoreInputError(f'parameters must share one float dtype and device, got {kinds}')
        self.param_groups: list[dict[str, Any]] = [{**self.defaults, 'lr': lr, 'params': params}]
        self.state: dict[nn.Parameter, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Forget the gradients (or zero them in place)."""
        for group in self.param_groups:
            for p in group['params']:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    def state_dict(self) -> dict[str, Any]:
        """Return the state as torch.optim does: parameters by index, hyperparameters per group."""
        index = {id(p): i for i, p in enumerate(self._params())}
        groups = [{**{k: v for k, v in g.items() if k != 'params'},
                   'params': [index[id(p)] for p in g['params']]} for g in self.param_groups]
        return {'state': {index[id(p)]: dict(s) for p, s in self.state.items()},
                'param_groups': groups}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Take a state from `state_dict()` here or from the torch.optim class of the same name."""
        groups = state_dict['param_groups']
        own_groups = self.param_groups
        if len(groups) != len(own_groups) or any(
                len(g['params']) != len(own['params']) for g, own in zip(groups, own_groups)):
            raise CoreInputError('optimizer state does not match the parameters: '
                                 f'{[len(g["params"]) for g in groups]} parameters per group, '
                                 f'expected {[len(g["params"]) for g in self.param_groups]}')
        by_index = {i: p for g, own in zip(groups, self.param_groups)
                    for i, p in zip(g['params'], own['params'])}
        self.state = {}
        for key, saved in state_dict['state'].items():
            p = by_index[int(key)]
            self.state[p] = {name: self._cast(name, value, p) for name, value in saved.items()}
        self.param_groups = [{**copy.deepcopy({k: v for k, v in g.items() if k != 'params'}),
                              'params': own['params']}
                             for g, own in zip(groups, self.param_groups)]

    def _params(self) -> list[nn.Parameter]:
        return [p for g in self.param_groups for p in g['params']]

    @staticmethod
    def _cast(name: str, value: Any, p: nn.Parameter) -> Any:
        if not isinstance(value, torch.Tensor):
            return value
        if name == 'step':      # fused kernels keep the step count as float32 beside the param
            return value.detach().to(dtype=torch.float32, device=p.device).clone()
        return value.detach().to(dtype=p.dtype, device=p.device).clone()


class Adam(_Optimizer):
    """torch.optim.Adam(params, lr, fused=True): betas (0.9, 0.999), eps 1e-8, no weight decay."""

    defaults = {'betas': (0.9, 0.999), 'eps': 1e-08, 'weight_decay': 0, 'amsgrad': False,
                'maximize': False, 'foreach': None, 'capturable': False,
                'differentiable': False, 'fused': True, 'decoupled_weight_decay': False}

    @torch.no_grad()
    def step(self) -> None:
        """Apply one Adam step to every parameter that has a gradient."""
        for group in self.param_groups:
            params = [p for p in group['params'] if p.grad is not None]
            if not params:
                continue
            for p in params:
                if p not in self.state:
                    self.state[p] = {'step': torch.zeros((), dtype=torch.float32, device=p.device),
                                     'exp_avg': torch.zeros_like(p),
                                     'exp_avg_sq': torch.zeros_like(p)}
            states = [self.state[p] for p in params]
            steps = [s['step'] for s in states]
            torch._foreach_add_(steps, 1)
            beta1, beta2 = group['betas']
            torch._fused_adam_(params, [p.grad for p in params], [s['exp_avg'] for s in states],
                               [s['exp_avg_sq'] for s in states], [], steps,
                               amsgrad=False, lr=float(group['lr']), beta1=beta1, beta2=beta2,
                               weight_decay=group['weight_decay'], eps=group['eps'],
                               maximize=False, grad_scale=None, found_inf=None)


class SGD(_Optimizer):
    """torch.optim.SGD(params, lr): no momentum, no weight decay, so no state."""

    defaults = {'momentum': 0, 'dampening': 0, 'weight_decay': 0, 'nesterov': False,
                'maximize': False, 'foreach': None, 'differentiable': False, 'fused': None}

    @torch.no_grad()
    def step(self) -> None:
        """Move every parameter that has a gradient by -lr times it."""
        for group in self.param_groups:
            for p in group['params']:
                if p.grad is not None:
                    p.add_(p.grad, alpha=-group['lr'])


Optimizer = Adam | SGD


def make_optimizer(kind: str, params: Sequence[nn.Parameter], lr: float) -> Optimizer:
    """Return Adam (torch's fused kernel, CPU or CUDA) or plain SGD over params."""
    if kind == 'sgd':
        return SGD(params, lr)
    if kind == 'adam':
        return Adam(params, lr)
    raise CoreInputError(f'optimizer must be one of {OPTIMIZERS}, got {kind!r}')
