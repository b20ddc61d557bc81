"""Registers the mixcvar/* ids whenever gymnasium is imported, without importing sim_bridge first.

gymnasium 1.4 has no plugin entry points: an id is known only once some module registered it.
`pip install` puts `mixcvar_gymnasium.pth` into site-packages; at interpreter start it runs
install(), which adds an import hook (a few microseconds, nothing imported). When a program
imports gymnasium, the hook lets gymnasium load as usual and then imports sim_bridge.envs, whose
import registers the ids, so `gymnasium.make('mixcvar/RiskyHalfCheetah-v0')` works at once.
`MIXCVAR_GYMNASIUM_PLUGIN=0` turns it off; `gymnasium.make('sim_bridge.envs:mixcvar/...')` works
everywhere (a colcon workspace, which processes no .pth files).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import sys
import warnings
from types import ModuleType

PTH_NAME = 'mixcvar_gymnasium.pth'
# The .pth's one line: a broken or half-removed install must not break interpreter start.
PTH_LINE = ('import sys; exec("try:\\n import mixcvar_ros.gymnasium_plugin as p\\n p.install()'
            '\\nexcept ImportError:\\n pass")\n')


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps gymnasium's own loader to register the ids after it ran."""

    def find_spec(self, name, path, target=None):
        """Return gymnasium's spec with its exec_module followed by the registration."""
        if name != 'gymnasium':
            return None
        sys.meta_path.remove(self)          # once: find the real spec without this finder
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        load = spec.loader.exec_module

        def exec_module(module: ModuleType) -> None:
            load(module)
            register()
        spec.loader.exec_module = exec_module
        return spec


def register() -> None:
    """Import sim_bridge.envs (it registers the ids), unless it is being imported already."""
    if 'sim_bridge.envs' in sys.modules:        # it imported gymnasium: it registers itself
        return
    try:
        importlib.import_module('sim_bridge.envs')
    except Exception as exc:       # gymnasium must still import; say why the ids are missing
        warnings.warn(f'mixcvar_ros: the mixcvar/* gymnasium ids are not registered: {exc}',
                      RuntimeWarning, stacklevel=2)


def install() -> None:
    """Add the hook (at interpreter start, from the .pth), or register now if gymnasium is in."""
    if os.environ.get('MIXCVAR_GYMNASIUM_PLUGIN', '1') == '0':
        return
    if 'gymnasium' in sys.modules:
        register()
    elif not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())
