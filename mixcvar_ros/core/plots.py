"""Learning-curve plots of a run directory (PNG, matplotlib without a display)."""

from __future__ import annotations

from pathlib import Path

from mixcvar_ros.core.metrics import read_metrics

PANELS = (('mean_return', 'mean return'), ('cvar_return', 'CVaR_alpha of returns'),
          ('risk_averse_rate', 'risk-averse rate'), ('grad_norm', 'policy-gradient norm'),
          ('mean_w', 'mean w(s)'))


def plot_run(run_dir: str | Path, title: str = '') -> Path:
    """Draw plots/learning_curves.png from metrics.csv; return its path."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir / 'metrics.csv')
    out = run_dir / 'plots' / 'learning_curves.png'
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4 * len(PANELS), 3.2))
    x = [r['episodes'] for r in rows]
    for ax, (key, label) in zip(axes, PANELS):
        ax.plot(x, [r[key] for r in rows], lw=1.2)
        ax.set_xlabel('training episodes')
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
