"""Learning-curve plots of a run directory (PNG, matplotlib without a display)."""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

from mixcvar_ros.core.runs.metrics import read_metrics

# (metrics column, panel title, y label); steps/s comes from env_steps and wall_time_s.
PANELS = (('mean_return', 'return', 'mean return of the batch'),
          ('cvar_return', 'CVaR of the return', 'CVaR_alpha of the batch returns'),
          ('risk_averse_rate', 'risk measure', 'risk-averse rate'),
          ('mean_w', 'mixture weight', 'mean w(s) over the batch states'),
          ('grad_norm', 'policy-gradient norm', '||gradient|| (symlog)'),
          ('steps_per_s', 'throughput', 'env steps per second'))
SMOOTH_FRACTION = 0.02      # the smoothing window: 2% of the updates, at least 5 (or a 5th)


def preload() -> None:
    """Import matplotlib's figure and Agg backend now (a second of CPU), not when drawing.

    A learner calls it in a thread while it trains, so that a run stopped by a signal only
    draws its plots.
    """
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401


def smoothed(values: np.ndarray, window: int) -> np.ndarray:
    """Return the trailing moving average of the finite values (NaN where none)."""
    out = np.full(len(values), math.nan)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1):i + 1]
        finite = chunk[np.isfinite(chunk)]
        if len(finite):
            out[i] = finite.mean()
    return out


def plot_run(run_dir: str | Path, title: str = '', risk_meaning: str = '',
             x: str = 'episodes') -> Path:
    """Draw plots/learning_curves.png from metrics.csv: 2x3 labelled panels; return its path.

    Each panel has the raw per-update curve, faint, and its moving average. A panel with no
    values for this run (w for a plain policy) says so instead of drawing an empty axis.
    x is the metrics column of the horizontal axis: episodes, or env_steps (off-policy).
    """
    from matplotlib.figure import Figure     # no pyplot: no backend, no GUI state, faster

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir / 'metrics.csv')
    out = run_dir / 'plots' / 'learning_curves.png'
    out.parent.mkdir(parents=True, exist_ok=True)
    xs = np.array([r[x] for r in rows])
    columns = {key: np.array([r.get(key, math.nan) for r in rows], dtype=float)
               for key, _, _ in PANELS if key != 'steps_per_s'}
    wall = np.array([r['wall_time_s'] for r in rows], dtype=float)
    steps = np.array([r['env_steps'] for r in rows], dtype=float)
    rate = np.full(len(rows), math.nan)
    if len(rows) > 1:
        rate[1:] = np.diff(steps) / np.maximum(np.diff(wall), 1e-9)
    columns['steps_per_s'] = rate
    window = max(min(5, len(rows) // 5), int(SMOOTH_FRACTION * len(rows)), 1)
    fig = Figure(figsize=(13, 7))
    axes = fig.subplots(2, 3)
    for ax, (key, name, label) in zip(axes.flat, PANELS):
        values = columns[key]
        ax.set_title(name, fontsize=10)
        ax.set_xlabel('training episodes' if x == 'episodes' else 'env steps')
        ax.set_ylabel(textwrap.fill(risk_meaning, 40) if key == 'risk_averse_rate'
                      and risk_meaning else label, fontsize=8)
        ax.grid(alpha=0.3)
        if not np.isfinite(values).any():
            ax.text(0.5, 0.5, 'not recorded for this run' if key != 'mean_w'
                    else 'no mixture weight\n(not a MIX run)', ha='center', va='center',
                    transform=ax.transAxes, color='0.4')
            continue
        if window > 1:
            ax.plot(xs, values, color='tab:blue', lw=0.6, alpha=0.3, label='per update')
        ax.plot(xs, smoothed(values, window), color='tab:blue', lw=1.5,
                label=f'moving average of {window}' if window > 1 else 'per update')
        if key == 'mean_w':         # the batch's range of w(s) around its mean
            low, high = (np.array([r.get(name, math.nan) for r in rows], dtype=float)
                         for name in ('w_min', 'w_max'))
            if np.isfinite(low).any():
                ax.fill_between(xs, smoothed(low, window), smoothed(high, window),
                                color='tab:blue', alpha=0.15, lw=0, label='min-max over states')
        if key == 'grad_norm':
            ax.set_yscale('symlog', linthresh=1e-3)
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    # Fixed margins: tight_layout would lay all the text out once more (half the time).
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.075, top=0.9 if title else 0.95,
                        wspace=0.3, hspace=0.38)
    fig.savefig(out, dpi=100)
    return out


# (eval.csv column, panel title, y label) of plots/evaluation.png.
EVAL_PANELS = (('mean_return', 'return', 'mean return of the test set'),
               ('cvar_return', 'CVaR of the return', 'CVaR_alpha of the test-set returns'),
               ('risk_averse_rate', 'risk measure', 'risk-averse rate'),
               ('final_x', 'final X', 'final X (mean over the test set)'))


def plot_evaluations(run_dir: str | Path, title: str = '', risk_meaning: str = '') -> Path | None:
    """Draw plots/evaluation.png from eval.csv: each policy evaluated, one line each."""
    from matplotlib.figure import Figure

    run_dir = Path(run_dir)
    path = run_dir / 'eval.csv'
    if not path.exists():
        return None
    with path.open() as fh:
        table = list(csv.DictReader(fh))
    if not table:
        return None
    names = [r['policy'] for r in table]
    rows = [{k: float(v) if v else math.nan for k, v in r.items() if k != 'policy'}
            for r in table]
    panels = [p for p in EVAL_PANELS if np.isfinite([r[p[0]] for r in rows]).any()]
    fig = Figure(figsize=(4.2 * len(panels), 3.4))
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, (key, name, label) in zip(axes, panels):
        for policy in dict.fromkeys(names):
            chosen = [r for r, n in zip(rows, names) if n == policy]
            ax.plot([r['episodes'] for r in chosen], [r[key] for r in chosen], marker='.',
                    label=policy)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel('training episodes')
        ax.set_ylabel(textwrap.fill(risk_meaning, 40) if key == 'risk_averse_rate'
                      and risk_meaning else label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(f'{title}: evaluation episodes (never learned from)', fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.16, top=0.83, wspace=0.35)
    out = run_dir / 'plots' / 'evaluation.png'
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out
