"""`python -m mixcvar_ros --help` and the tools' own --help: what a new user reads first."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mixcvar_ros.executables import EXECUTABLES, TOOLS

REPO = Path(__file__).resolve().parents[2]


def test_the_top_level_help_names_every_command_and_the_experiments():
    run = subprocess.run([sys.executable, '-m', 'mixcvar_ros', '--help'], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0
    assert run.stdout.count('usage:') == 1
    assert all(name in run.stdout for name in (*EXECUTABLES, *TOOLS))
    assert 'python -m mixcvar_ros.experiments' in run.stdout


@pytest.mark.parametrize('module', ['mixcvar_ros.experiments.evaluate',
                                    'mixcvar_ros.experiments.export',
                                    'mixcvar_ros.experiments.__main__'])
def test_every_option_says_what_it_does(module, capsys, monkeypatch):
    """One `usage:`, and a help text for every option (argparse's own -h aside)."""
    import importlib
    seen = []
    real = argparse.ArgumentParser.parse_args

    def parse_args(parser, *args, **kwargs):
        seen.append(parser)
        return real(parser, *args, **kwargs)
    monkeypatch.setattr(argparse.ArgumentParser, 'parse_args', parse_args)
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).main(['--help'])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert len(re.findall(r'usage:', text)) == 1, text
    (parser,) = seen
    bare = [a.option_strings or a.dest for a in parser._actions
            if not a.help and not isinstance(a, argparse._HelpAction)]
    assert not bare, f'{module}: options without help: {bare}'
