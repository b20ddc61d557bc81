"""Parameter grids of a campaign: `--grid NAME=V1,V2,...` axes and their cross product.

A grid point is a tuple of (parameter, value) pairs, values as the runner passes them on the
command line (checked like `--set`); its label (`lr=0.01,iql_lr=0.0001`) names the folder
that holds its runs, `<out>/<label>/<method>-seed<k>/`. A campaign without a grid has the one
empty point and keeps the flat layout `<out>/<method>-seed<k>/`.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence

from mixcvar_ros.core.errors import CoreInputError

Point = tuple[tuple[str, str], ...]
EMPTY_POINT: Point = ()
_WHITESPACE = re.compile(r'\s')


class GridError(CoreInputError):
    """A grid axis that cannot be run as given."""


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
    from mixcvar_ros.experiments.runner import parse_overrides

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
