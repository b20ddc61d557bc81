"""Aggregate an experiment's runs: curves (mean and standard error over seeds) and a summary.

All runs of one method share N, so update k of every seed is at the same number of training
episodes and the curves align by update without interpolation. Per-update rates are noisy
(N episodes each), so each seed's curve is smoothed with a trailing moving average of
`smooth` updates before the mean over seeds is taken; the summary's "final" values are the
mean of each seed's last `final_window` updates, then mean +- SE over seeds.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.experiments.grid import point_label
from mixcvar_ros.experiments.stats import mean_se, mean_se_text, strict_json
from mixcvar_ros.experiments.runner import RunSpec, finished, read_record

CURVE_KEYS = ('mean_return', 'cvar_return', 'risk_averse_rate', 'grad_norm', 'mean_w',
              'final_x')
THRESHOLDS = (0.5, 0.9)


@dataclass
class MethodSummary:
    """One method's numbers over its finished seeds."""

    method: str
    seeds: list[int]
    updates: int
    episodes: int
    final_return: tuple[float, float]         # mean, SE over seeds
    final_cvar: tuple[float, float]
    final_risk_averse_rate: tuple[float, float]
    final_x: tuple[float, float]
    zero_grad_fraction: tuple[float, float]    # updates whose policy gradient was exactly 0
    episodes_to_rate: dict[str, list[float | None]]   # threshold -> per seed (None: never)
    wall_time_s: list[float]
    env_steps: list[float]


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Return the trailing moving average (shorter windows at the start; nan-aware)."""
    if window <= 1:
        return values.astype(float)
    out = np.empty(len(values))
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1):i + 1]
        finite = chunk[np.isfinite(chunk)]
        out[i] = finite.mean() if len(finite) else math.nan
    return out


def finished_runs(specs: Sequence[RunSpec]) -> dict[str, list[tuple[RunSpec, list[dict]]]]:
    """Return each method's finished runs with their metric rows (unfinished ones left out)."""
    out: dict[str, list[tuple[RunSpec, list[dict]]]] = {}
    for spec in specs:
        if not finished(spec):
            continue
        try:
            rows = read_metrics(spec.run_dir / 'metrics.csv')
        except (OSError, ValueError) as exc:
            sys.stderr.write(f'aggregate: {spec.name} left out: cannot read its metrics.csv '
                             f'({exc})\n')
            continue
        if not rows:
            sys.stderr.write(f'aggregate: {spec.name} left out: its metrics.csv has no rows\n')
            continue
        out.setdefault(spec.method, []).append((spec, rows))
    return out


def curves(runs: list[tuple[RunSpec, list[dict]]], window: int) -> dict[str, np.ndarray]:
    """Return episodes and, per key, the (seeds, updates) matrix of smoothed curves."""
    length = min(len(rows) for _, rows in runs)
    out = {x: np.asarray([r[x] for r in runs[0][1][:length]]) for x in ('episodes', 'env_steps')}
    for key in CURVE_KEYS:
        raw = np.asarray([[r[key] for r in rows[:length]] for _, rows in runs], dtype=float)
        out[key] = raw if key == 'grad_norm' else np.stack([smooth(c, window) for c in raw])
    return out


def episodes_to_pass(episodes: np.ndarray, rate: np.ndarray, threshold: float) -> float | None:
    """Return the training episodes at which a smoothed rate first reaches the threshold."""
    hits = np.flatnonzero(rate >= threshold)
    return float(episodes[hits[0]]) if len(hits) else None


def summarize(method: str, runs: list[tuple[RunSpec, list[dict]]], c: dict[str, np.ndarray],
              final_window: int) -> MethodSummary:
    """Return a method's summary over its finished runs and their curves()."""
    episodes = c['episodes']

    def final(key: str) -> tuple[float, float]:
        raw = np.asarray([[r[key] for r in rows[-final_window:]] for _, rows in runs],
                         dtype=float)
        return mean_se([np.nanmean(row) if np.isfinite(row).any() else math.nan
                        for row in raw])

    records = [read_record(spec.run_dir) for spec, _ in runs]
    return MethodSummary(
        method=method, seeds=[spec.seed for spec, _ in runs], updates=len(episodes),
        episodes=int(episodes[-1]) if len(episodes) else 0,
        final_return=final('mean_return'), final_cvar=final('cvar_return'),
        final_risk_averse_rate=final('risk_averse_rate'), final_x=final('final_x'),
        zero_grad_fraction=mean_se([float(np.mean(row == 0.0)) if np.isfinite(row).any()
                                    else math.nan for row in c['grad_norm']]),
        episodes_to_rate={str(t): [episodes_to_pass(episodes, rate, t)
                                   for rate in c['risk_averse_rate']] for t in THRESHOLDS},
        wall_time_s=[r.wall_time_s for r in records],
        env_steps=[rows[-1]['env_steps'] for _, rows in runs])


def write_curves(path: Path, by_method: dict[str, dict[str, np.ndarray]]) -> None:
    """Write curves.csv: method, update, episodes, then mean and SE of every curve key."""
    header = ['method', 'update', 'episodes', 'env_steps']
    for key in CURVE_KEYS:
        header += [f'{key}_mean', f'{key}_se']
    with path.open('w', newline='') as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for method, c in by_method.items():
            n = c['mean_return'].shape[0]
            for i, (ep, steps) in enumerate(zip(c['episodes'], c['env_steps'])):
                row = [method, i + 1, int(ep), int(steps)]
                for key in CURVE_KEYS:
                    col = c[key][:, i]
                    m, se = mean_se(col.tolist())
                    row += [f'{m:.6g}', f'{se:.6g}' if n > 1 else '']
                writer.writerow(row)


def _fmt_episodes(values: list[float | None]) -> str:
    reached = sorted(v for v in values if v is not None)
    if not reached:
        return f'never (0/{len(values)})'
    median = float(np.median(reached))
    return (f'{median:,.0f} median, {reached[0]:,.0f}–{reached[-1]:,.0f} '
            f'({len(reached)}/{len(values)} seeds)')


def summary_table(summaries: Sequence[MethodSummary], risk_meaning: str) -> str:
    """Return the summary as a markdown table."""
    lines = [f'| method | seeds | episodes | final return | final CVaR | final {risk_meaning} '
             '| final X | updates with zero gradient | episodes to rate >= 0.5 '
             '| episodes to rate >= 0.9 | wall time per run (s) |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for s in summaries:
        wall = (f'{np.median(s.wall_time_s):,.0f} median '
                f'({min(s.wall_time_s):,.0f}–{max(s.wall_time_s):,.0f})')
        lines.append(
            f'| {s.method} | {len(s.seeds)} | {s.episodes:,} | {mean_se_text(s.final_return)} '
            f'| {mean_se_text(s.final_cvar)} | {mean_se_text(s.final_risk_averse_rate, 3)} '
            f'| {mean_se_text(s.final_x)} | {mean_se_text(s.zero_grad_fraction, 3)} '
            f'| {_fmt_episodes(s.episodes_to_rate["0.5"])} '
            f'| {_fmt_episodes(s.episodes_to_rate["0.9"])} | {wall} |')
    return '\n'.join(lines) + '\n'


def aggregate(specs: Sequence[RunSpec], out: Path, window: int = 10,
              final_window: int = 10, x_axis: str = 'split') -> list[MethodSummary]:
    """Write curves.csv, summary.json and summary.md under out; return the summaries.

    x_axis 'split' draws episodic methods on training episodes and off-policy ones on env
    steps (the paper's two panels); 'env_steps' puts every method on env steps.
    """
    from mixcvar_ros.core.experiment import DOMAINS

    out.mkdir(parents=True, exist_ok=True)
    runs = finished_runs(specs)
    by_method = {m: curves(r, window) for m, r in runs.items()}
    summaries = [summarize(m, r, by_method[m], final_window) for m, r in runs.items()]
    write_curves(out / 'curves.csv', by_method)
    (out / 'summary.json').write_text(json.dumps(strict_json(
        {'smooth_updates': window, 'final_updates': final_window,
         'methods': [asdict(s) for s in summaries]}), indent=1, allow_nan=False))
    meaning = DOMAINS[specs[0].domain].risk_averse_meaning if specs else ''
    (out / 'summary.md').write_text(summary_table(summaries, 'risk-averse rate') +
                                    f'\nrisk-averse rate: {meaning}; curves smoothed over '
                                    f'{window} updates; final = last {final_window} updates, '
                                    'mean ± SE over seeds (the mean alone for one '
                                    'seed).\n')
    from mixcvar_ros.experiments.figures import draw_figures
    draw_figures(specs, by_method, out, x_axis)
    return summaries


def aggregate_campaign(specs: Sequence[RunSpec], out: Path, window: int = 10,
                       final_window: int = 10, x_axis: str = 'split',
                       selections: dict | None = None,
                       final_specs: Sequence[RunSpec] = ()) -> list[MethodSummary]:
    """Aggregate a campaign; without a grid this is aggregate() itself.

    With a grid: one aggregate per grid point in out/<point label>/ (its seeds of the grid),
    the selection with the numbers that decided it (selection.md, selection.json), and the
    runs at each method's chosen point on the further seeds in out/selected/; summary.md
    holds every table.
    """
    if all(not spec.point for spec in specs) and not final_specs and not selections:
        return aggregate(specs, out, window, final_window, x_axis)
    from mixcvar_ros.experiments.selection import selection_json, selection_table

    out.mkdir(parents=True, exist_ok=True)
    points: dict[str, list[RunSpec]] = {}
    for spec in specs:
        points.setdefault(point_label(spec.point), []).append(spec)
    summaries, sections = [], []
    for label, point_specs in points.items():
        found = aggregate(point_specs, out / label, window, final_window, x_axis)
        summaries += found
        seeds = sorted({s.seed for s in point_specs})
        sections.append(f'## Grid point {label} (seeds {", ".join(map(str, seeds))})\n\n'
                        + ((out / label / 'summary.md').read_text() if found
                           else 'no finished runs\n'))
    if selections:
        (out / 'selection.json').write_text(selection_json(selections))
        (out / 'selection.md').write_text(selection_table(selections))
        sections.append('## Selection\n\n' + selection_table(selections))
    if final_specs:
        found = aggregate(final_specs, out / 'selected', window, final_window, x_axis)
        summaries += found
        seeds = sorted({s.seed for s in final_specs})
        sections.append(f'## Each method at its chosen point (seeds '
                        f'{", ".join(map(str, seeds))})\n\n'
                        + ((out / 'selected' / 'summary.md').read_text() if found
                           else 'no finished runs\n'))
    (out / 'summary.md').write_text('\n'.join(sections))
    return summaries
