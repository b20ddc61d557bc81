"""The parameters a campaign sets: `--set NAME=VALUE` and `--grid NAME=V1,V2,...` axes.

A grid point is a tuple of (parameter, value) pairs, values as the runner passes them on the
command line (checked like `--set`); its label (`lr=0.01,iql_lr=0.0001`) names the folder
that holds its runs, `<out>/<label>/<method>-seed<k>/`. A campaign without a grid has the one
empty point and keeps the flat layout `<out>/<method>-seed<k>/`.
"""

from __future__ import annotations

import difflib
import itertools
import re
from collections.abc import Sequence
from dataclasses import fields

import yaml

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import ExperimentConfig, check_value, parse_value

Point = tuple[tuple[str, str], ...]
EMPTY_POINT: Point = ()
_WHITESPACE = re.compile(r'\s')


class ExperimentError(CoreInputError):
    """An experiment invocation that cannot run as given."""


class GridError(CoreInputError):
    """A grid axis that cannot be run as given."""


RUNNER_SETS = ('experiment', 'algorithm', 'seed', 'run_dir', 'resume')


def parse_overrides(items: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """Parse and check `NAME=VALUE` strings (the runner's --set) into override pairs.

    Each value is read as YAML (as ROS reads `-p NAME:=VALUE`) and checked against the
    parameter's type, range and choices, so a bad one is refused before any run starts; the
    pairs hold the values as both engines then receive them (an integer given for a
    floating-point parameter becomes 1.0).
    """
    known = {f.name for f in fields(ExperimentConfig)}
    pairs = []
    for item in items:
        name, sep, text = item.partition('=')
        if not sep or not name or not text:
            raise ExperimentError(f'--set expects NAME=VALUE, got {item!r}')
        if name in RUNNER_SETS:
            raise ExperimentError(f'--set {name}: the runner sets {", ".join(RUNNER_SETS)} '
                                  f'itself (use --methods, --seeds, --out)')
        if name not in known:
            close = difflib.get_close_matches(name, sorted(known), n=1)
            hint = f'; did you mean {close[0]}?' if close else ''
            raise ExperimentError(f'--set {name}: no such parameter{hint}')
        try:
            value = check_value(name, parse_value(text))
        except (yaml.YAMLError, CoreInputError) as exc:
            raise ExperimentError(f'--set {item}: {exc}') from None
        pairs.append((name, yaml.safe_dump(value, default_flow_style=True).strip()
                      .removesuffix('...').strip() if not isinstance(value, str) else text))
    return tuple(pairs)


def split_values(text: str) -> list[str]:
    """Split `V1,V2,...` at the commas outside brackets (a list value keeps its commas)."""
    values, depth, current = [], 0, ''
    for char in text:
        depth += char in '[{'
        depth -= char in ']}'
        if char == ',' and depth == 0:
            values.append(current.strip())
            current = ''
        else:
            current += char
    values.append(current.strip())
    return values


Axis = tuple[str, tuple[str, ...]]


def parse_grid(items: Sequence[str], fixed: Sequence[str] = ()) -> tuple[Axis, ...]:
    """Parse `NAME=V1,V2,...` strings into axes of checked values, in the order given.

    fixed: the parameters that `--set` gives every run; an axis may not also be one of them.
    """
    axes: list[Axis] = []
    for item in items:
        name, sep, text = item.partition('=')
        values = split_values(text) if sep else []
        if not sep or not name or not text or '' in values:
            raise GridError(f'--grid expects NAME=V1,V2,..., got {item!r}')
        if name in fixed:
            raise GridError(f'--grid {name}: also given with --set; give it one way')
        if name in (axis for axis, _ in axes):
            raise GridError(f'--grid {name}: given twice; list all its values in one --grid')
        try:
            checked = tuple(value for _, value in parse_overrides([f'{name}={v}'
                                                                   for v in values]))
        except CoreInputError as exc:
            raise GridError(str(exc).replace('--set', '--grid', 1)) from None
        if len(set(checked)) != len(checked):
            raise GridError(f'--grid {name}: a value is listed twice ({", ".join(checked)})')
        axes.append((name, checked))
    return tuple(axes)


def grid_points(axes: Sequence[tuple[str, Sequence[str]]]) -> list[Point]:
    """Return the cross product of the axes (the first axis slowest), or [EMPTY_POINT]."""
    names = [name for name, _ in axes]
    return [tuple(zip(names, values))
            for values in itertools.product(*(values for _, values in axes))]


def point_label(point: Point) -> str:
    """Return the point's folder name, `name=value,...` ('' for the empty point)."""
    return ','.join(f'{name}={_WHITESPACE.sub("", value).replace("/", "_")}'
                    for name, value in point)
