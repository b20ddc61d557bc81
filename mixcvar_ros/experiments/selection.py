"""Choose each method's grid point by a declared criterion over its seeds (`--select`).

The criterion is one metrics column, higher is better, reduced per seed: `final` is the mean
of the seed's last `final_window` updates (the summary's "final" value), `auc` the mean over
every update (the area under its learning curve per update). The point's score is the mean
over its seeds; the highest wins, a tie goes to the point listed first. A method is selected
only once every run of every point has finished, and a point whose score is not finite (a run
that diverged) is never chosen: the choice is then a function of the grid's finished runs,
the same on every re-run. docs/algorithms.md, "Choosing a grid point", gives the reading of
the paper's appendix behind it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.experiments.grid import point_label
from mixcvar_ros.experiments.runner import RunSpec, finished

SELECTABLE = ('cvar_return', 'mean_return', 'risk_averse_rate', 'final_x')
REDUCTIONS = ('final', 'auc')


class SelectionError(CoreInputError):
    """A selection criterion that cannot be applied."""


@dataclass(frozen=True)
class Criterion:
    """What --select declares: a metric (higher is better) and how each seed's curve counts."""

    metric: str
    reduction: str = 'final'      # final: the last final_window updates; auc: every update
    final_window: int = 10

    @property
    def text(self) -> str:
        """Return the criterion as written on the command line."""
        return f'{self.metric}:{self.reduction}'

    def score(self, rows: Sequence[dict]) -> float:
        """Return one seed's score from its metrics rows (nan if none is finite)."""
        values = np.asarray([r[self.metric] for r in rows], dtype=float)
        if self.reduction == 'final':
            values = values[-self.final_window:]
        finite = values[np.isfinite(values)]
        return float(finite.mean()) if len(finite) else math.nan


def parse_criterion(text: str, final_window: int = 10) -> Criterion:
    """Parse `METRIC[:final|:auc]`."""
    metric, _, reduction = text.partition(':')
    reduction = reduction or 'final'
    if metric not in SELECTABLE:
        raise SelectionError(f'--select {text}: the metric must be one of {SELECTABLE}')
    if reduction not in REDUCTIONS:
        raise SelectionError(f'--select {text}: after the colon comes one of {REDUCTIONS}')
    return Criterion(metric, reduction, final_window)


@dataclass
class PointScore:
    """One grid point of one method: its seeds' scores."""

    point: str                       # its label
    values: dict[str, str]           # its parameter values
    seeds: list[int]
    scores: list[float]              # per seed, in seeds' order (nan: not finite)
    mean: float
    se: float                        # standard error over seeds (nan for one seed)
    unfinished: list[int] = field(default_factory=list)    # seeds without a finished run


@dataclass
class Selection:
    """A method's choice and the numbers that decided it."""

    method: str
    criterion: str
    chosen: str | None               # the chosen point's label; None: no choice (see reason)
    chosen_values: dict[str, str]
    points: list[PointScore]
    reason: str


def score_point(criterion: Criterion, specs: Sequence[RunSpec]) -> PointScore:
    """Return a point's scores over its runs (all of one method and one point)."""
    seeds, scores, unfinished = [], [], []
    for spec in specs:
        if not finished(spec):
            unfinished.append(spec.seed)
            continue
        seeds.append(spec.seed)
        scores.append(criterion.score(read_metrics(spec.run_dir / 'metrics.csv')))
    values = np.asarray(scores, dtype=float)
    complete = len(values) > 0 and bool(np.isfinite(values).all())
    mean = float(values.mean()) if complete else math.nan
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if complete and len(values) > 1 \
        else math.nan
    return PointScore(point_label(specs[0].point), dict(specs[0].point), seeds, scores, mean, se,
                      unfinished)


def select(specs: Sequence[RunSpec], criterion: Criterion) -> dict[str, Selection]:
    """Return each method's selection over the grid's runs (specs of every point)."""
    by_method: dict[str, dict[str, list[RunSpec]]] = {}
    for spec in specs:
        by_method.setdefault(spec.method, {}).setdefault(point_label(spec.point), []).append(spec)
    out = {}
    for method, points in by_method.items():
        scored = [score_point(criterion, runs) for runs in points.values()]
        waiting = [f'{p.point} seeds {p.unfinished}' for p in scored if p.unfinished]
        candidates = [p for p in scored if math.isfinite(p.mean)]
        if waiting:
            chosen, reason = None, 'not every run finished: ' + '; '.join(waiting)
        elif not candidates:
            chosen, reason = None, 'no point has a finite score on every seed'
        else:
            best = max(candidates, key=lambda p: p.mean)       # max keeps the first of a tie
            chosen = best
            reason = (f'highest mean {criterion.text} over {len(best.seeds)} seeds '
                      f'({best.mean:.4g}; first listed wins a tie)')
        out[method] = Selection(method, criterion.text, chosen.point if chosen else None,
                                chosen.values if chosen else {}, scored, reason)
    return out


def selection_table(selections: dict[str, Selection]) -> str:
    """Return the selection as markdown: every point's score per method, the choice marked."""
    lines = ['| method | grid point | seeds | score per seed | mean ± SE | chosen |',
             '|---|---|---|---|---|---|']
    for method, sel in selections.items():
        for p in sel.points:
            per_seed = ', '.join(f'{v:.4g}' for v in p.scores) or '-'
            pair = (f'{p.mean:.4g}' + (f' ± {p.se:.2g}' if math.isfinite(p.se) else '')
                    if math.isfinite(p.mean) else 'n/a')
            lines.append(f'| {method} | {p.point} | {len(p.seeds)} | {per_seed} | {pair} | '
                         f'{"**yes**" if p.point == sel.chosen else ""} |')
    notes = [f'- {m}: {s.reason}' for m, s in selections.items()]
    criterion = next(iter(selections.values())).criterion if selections else ''
    return '\n'.join(lines + ['', f'criterion: {criterion} (higher is better)', *notes]) + '\n'


def selection_json(selections: dict[str, Selection]) -> str:
    """Return the selections as JSON (NaN as null)."""
    from mixcvar_ros.experiments.stats import strict_json

    return json.dumps(strict_json({m: asdict(s) for m, s in selections.items()}), indent=1,
                      allow_nan=False)
