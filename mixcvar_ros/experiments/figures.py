"""An experiment's figures: learning curves (mean +- SE), gradient norms, and the maze's extras.

- learning_curves.png: return, its CVaR (the objective) and the domain's risk-averse measure
  vs training episodes (HalfCheetah / Ant add the final X position, which is what their paper
  figures show); each method has its colour and its line style.
- grad_norm.png: the policy-gradient norm per update (appendix Fig. 6); exactly-zero gradients
  are drawn at the bottom of the symlog axis and counted in the legend.
- test_set.png (runs with eval_every): mean return and CVaR_alpha on the fixed test set vs
  training episodes, sampled and greedy (the Driving Game's figure); eval_curves.csv its data.
- maze only: w_map.png, w(s) of the trained MIX policies averaged over seeds (Fig. 2b), and
  quantile_function.png, the empirical quantile function of G_0 for the initial (random)
  policy vs the initial mixture policy (Fig. 2c), sampled here without ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mixcvar_ros.core.experiment import DOMAINS, OFF_POLICY
from mixcvar_ros.core.runs.metrics import open_table, table_path
from mixcvar_ros.experiments.runner import RunSpec, finished

COLOURS = {'mix': 'tab:red', 'cvar_pg': 'tab:blue', 'reinforce': 'tab:green',
           'sac': 'tab:purple', 'drl_mkv': 'tab:orange', 'drl_lim': 'tab:brown',
           'cesor': 'tab:cyan', 'mix_sor': 'tab:pink', 'mix_cesor': 'tab:olive'}
# Line styles too: curves that overlap (two methods at 0) stay told apart.
STYLES = {'mix': '-', 'cvar_pg': '--', 'reinforce': ':', 'sac': ':', 'drl_mkv': '-',
          'drl_lim': '--', 'cesor': '-.', 'mix_sor': '--', 'mix_cesor': '-.'}
LABELS = {'mix': 'MIX', 'cvar_pg': 'CVaR-PG', 'reinforce': 'REINFORCE', 'sac': 'SAC',
          'drl_mkv': 'DRL-mkv', 'drl_lim': 'DRL-lim', 'cesor': 'CeSoR', 'mix_sor': 'MIX+SoR',
          'mix_cesor': 'MIX+CeSoR'}


def _figure(rows: int = 1, cols: int = 1, **kwargs):
    """Return (figure, axes) without pyplot: no backend or GUI state to import or keep."""
    from matplotlib.figure import Figure

    squeeze = kwargs.pop('squeeze', True)
    fig = Figure(**kwargs)
    return fig, fig.subplots(rows, cols, squeeze=squeeze)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def _band(ax, x, matrix, method: str) -> None:
    mean = np.nanmean(matrix, axis=0)
    se = np.zeros_like(mean)
    if matrix.shape[0] > 1:                    # one seed has no spread to draw
        n = np.sum(np.isfinite(matrix), axis=0)
        se = np.nanstd(matrix, axis=0, ddof=1) / np.sqrt(np.maximum(n, 1))
    ax.plot(x, mean, color=COLOURS.get(method), ls=STYLES.get(method, '-'), lw=1.6,
            label=f'{LABELS.get(method, method)} ({matrix.shape[0]} seeds)')
    ax.fill_between(x, mean - se, mean + se, color=COLOURS.get(method), alpha=0.25, lw=0)


def learning_curves(domain: str, by_method: dict[str, dict[str, np.ndarray]],
                    path: Path, x_axis: str = 'split') -> Path:
    """Draw return, its CVaR (the objective) and the risk-averse measure (and final X).

    A row of panels per x axis: episodic methods against training episodes, off-policy ones
    against env steps (x_axis 'split', the paper's two panels), or all on env steps.
    """
    # (metrics column, panel title, y-axis label)
    panels = [('mean_return', 'return (batch mean)', 'mean return of the batch'),
              ('cvar_return', 'CVaR_alpha of the batch returns (the objective)',
               'CVaR_alpha of the batch returns'),
              ('risk_averse_rate', DOMAINS[domain].risk_averse_meaning, 'risk-averse rate')]
    if domain in ('half_cheetah', 'ant'):
        panels.append(('final_x', 'final X position', 'final X (mean of the batch)'))
    if x_axis == 'env_steps':
        groups = [('env_steps', 'env steps', list(by_method))]
    else:
        groups = [(x, label, [m for m in by_method if (m in OFF_POLICY) == off])
                  for x, label, off in (('episodes', 'training episodes', False),
                                        ('env_steps', 'env steps', True))]
        groups = [g for g in groups if g[2]]
    fig, axes = _figure(len(groups), len(panels), squeeze=False,
                        figsize=(5.2 * len(panels), 3.6 * len(groups)))
    for row, (x, label, methods) in zip(axes, groups):
        for ax, (key, title, y_label) in zip(row, panels):
            for method in methods:
                _band(ax, by_method[method][x], by_method[method][key], method)
            ax.set_xlabel(label)
            ax.set_ylabel(y_label)
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=8)
    fig.suptitle(f'{domain}: mean ± standard error over seeds', fontsize=11)
    return _save(fig, path)


def grad_norm(domain: str, by_method: dict[str, dict[str, np.ndarray]],
              path: Path) -> Path | None:
    """Draw the policy-gradient norm per update, mean over seeds, on a symlog axis.

    None when no method has one (off-policy learners only): an empty figure says nothing.
    """
    with_gradient = {m: c for m, c in by_method.items() if np.isfinite(c['grad_norm']).any()}
    if not with_gradient:
        return None
    fig, ax = _figure(figsize=(6.4, 3.8))
    for method, c in with_gradient.items():
        g = c['grad_norm']
        zero = float(np.mean(g == 0.0))
        ax.plot(c['episodes'], np.nanmean(g, axis=0), color=COLOURS.get(method),
                ls=STYLES.get(method, '-'), lw=1.0,
                label=f'{LABELS.get(method, method)}: {zero:.0%} of updates exactly 0')
    ax.set_yscale('symlog', linthresh=1e-3)
    ax.set_xlabel('training episodes')
    ax.set_ylabel('||policy gradient||, mean over seeds')
    ax.set_title(f'{domain}: policy-gradient norm', fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def maze_w_map(specs: Sequence[RunSpec], path: Path) -> Path | None:
    """Draw w(s) of the trained MIX maze policies, averaged over seeds (Fig. 2b)."""
    import torch

    from mixcvar_ros.core.runs.checkpoint import load_checkpoint
    from mixcvar_ros.core.models.policies import TabularMixturePolicy
    from sim_bridge.envs.maze import MAZE_LAYOUT, MazeGrid

    grid = MazeGrid.parse(MAZE_LAYOUT)
    maps = []
    for spec in specs:
        ckpt = spec.run_dir / 'checkpoints' / 'policy.safetensors'
        if spec.method != 'mix' or not finished(spec) or not ckpt.is_file():
            continue
        policy = TabularMixturePolicy(grid.num_cells, 4)
        load_checkpoint(ckpt, policy, 'policy')
        with torch.no_grad():
            maps.append(torch.sigmoid(policy.theta2).numpy().reshape(grid.rows, grid.cols))
    if not maps:
        return None
    w = np.mean(maps, axis=0)
    masked = np.ma.masked_array(w, mask=np.zeros_like(w, dtype=bool))
    for cell in grid.walls:
        masked.mask[divmod(cell, grid.cols)] = True
    from matplotlib import colormaps

    fig, ax = _figure(figsize=(4.6, 4.2))
    cmap = colormaps['viridis'].copy()
    cmap.set_bad('0.6')
    image = ax.imshow(masked, cmap=cmap, vmin=0.0, vmax=1.0)
    marks = {grid.start: 'S', grid.goal: 'G', **{c: 'R' for c in grid.red}}
    for r in range(grid.rows):
        for c in range(grid.cols):
            cell = r * grid.cols + c
            if cell in grid.walls:
                continue
            text = f'{w[r, c]:.2f}' + (f'\n{marks[cell]}' if cell in marks else '')
            ax.text(c, r, text, ha='center', va='center', fontsize=7,
                    color='white' if w[r, c] < 0.5 else 'black')
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(image, ax=ax, label="w(s): probability of acting with pi'")
    ax.set_title(f'maze: w(s) after training (MIX, mean of {len(maps)} seeds)', fontsize=9)
    return _save(fig, path)


def initial_returns(method: str, episodes: int, seed: int,
                    temperature: float | None) -> np.ndarray:
    """Return the sorted discounted returns of the initial maze policy of a method."""
    import torch

    from mixcvar_ros.core.data.collect import EpisodeCollector
    from mixcvar_ros.core.data.episodes import discounted_return
    from mixcvar_ros.core.experiment import load_experiment
    from mixcvar_ros.core.runs.build import build_policy, install_fixed_neutral
    from sim_bridge.hooks import ENV_HOOKS
    from sim_bridge.vector import VectorEnv

    overrides = {'algorithm': method, 'seed': seed}
    if temperature is not None:
        overrides['neutral_temperature'] = temperature
    cfg = load_experiment('maze', overrides)
    torch.manual_seed(seed)
    env = VectorEnv(cfg.env_id, 50, seed)
    try:
        policy, _ = build_policy(cfg, env.single_observation_space, env.single_action_space)
        install_fixed_neutral(policy, cfg, ENV_HOOKS)
        batch = EpisodeCollector(env, policy, seed).collect(episodes)
    finally:
        env.close()
    return np.sort([discounted_return(e.rewards, cfg.gamma) for e in batch])


def maze_quantile_function(path: Path, episodes: int = 2000, seed: int = 0,
                           temperature: float | None = None) -> Path:
    """Draw the quantile function of G_0 at initialisation: random vs mixture policy (Fig. 2c).

    The returns do not depend on the runs: they are kept in <figure>.json with what they were
    sampled with (and the maze layout), and sampled again only when that changes.
    """
    import json

    from mixcvar_ros.core.experiment import load_experiment
    from sim_bridge.envs.maze import MAZE_LAYOUT

    methods = (('cvar_pg', 'random initial policy'), ('mix', 'initial mixture policy'))
    key = {'episodes': episodes, 'seed': seed, 'temperature': temperature,
           'layout': list(MAZE_LAYOUT),
           'configs': [repr(load_experiment('maze', {'algorithm': m})) for m, _ in methods]}
    cache = path.with_suffix('.json')
    try:
        kept = json.loads(cache.read_text())
    except (OSError, ValueError):
        kept = {}
    if kept.get('key') != key:
        kept = {'key': key, 'returns': {m: initial_returns(m, episodes, seed, temperature)
                                        .tolist() for m, _ in methods}}
        cache.write_text(json.dumps(kept))
    fig, ax = _figure(figsize=(5.4, 3.8))
    for method, label in methods:
        returns = np.asarray(kept['returns'][method])
        levels = (np.arange(len(returns)) + 0.5) / len(returns)
        ax.step(levels, returns, where='mid', color=COLOURS[method], label=label)
    ax.axvline(0.1, color='0.4', ls='--', lw=0.8, label='alpha = 0.1')
    ax.set_xlabel('quantile level')
    ax.set_ylabel('G_0 (discounted return)')
    ax.set_title(f'maze: quantile function of the return at initialisation '
                 f'({episodes} episodes each)', fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def evaluation_curves(specs: Sequence[RunSpec]) -> dict[str, dict[str, np.ndarray]]:
    """Return per method the test-set curves of its finished runs' eval.csv, by update.

    Keys: episodes, and (seeds, evaluations) matrices of mean_return / cvar_return of the
    policy sampled ('sampled_') and greedy ('greedy_'); runs cut to the shortest.
    """
    import csv

    by_method: dict[str, list[dict[str, list[float]]]] = {}
    for spec in specs:
        path = spec.run_dir / 'eval.csv'
        if not finished(spec) or table_path(path) is None:
            continue
        with open_table(path) as fh:
            rows = [r for r in csv.DictReader(fh)
                    if r['policy'] in ('policy', 'mixture', 'policy_greedy', 'mixture_greedy')]
        run: dict[str, list[float]] = {}
        for r in rows:
            kind = 'greedy_' if r['policy'].endswith('_greedy') else 'sampled_'
            if kind == 'sampled_':
                run.setdefault('episodes', []).append(float(r['episodes']))
            for key in ('mean_return', 'cvar_return'):
                run.setdefault(kind + key, []).append(float(r[key]))
        if run:
            by_method.setdefault(spec.method, []).append(run)
    out: dict[str, dict[str, np.ndarray]] = {}
    for method, runs in by_method.items():
        n = min(len(r['episodes']) for r in runs)
        out[method] = {key: np.array([r[key][:n] for r in runs]) for key in runs[0]}
        out[method]['episodes'] = out[method]['episodes'][0]
    return out


def test_set_figure(domain: str, by_method: dict[str, dict[str, np.ndarray]],
                    path: Path) -> Path:
    """Draw mean return and CVaR_alpha on the fixed test set, sampled and greedy policies."""
    panels = [('sampled_mean_return', 'mean return, sampled policy'),
              ('sampled_cvar_return', 'CVaR_alpha of the returns, sampled policy'),
              ('greedy_mean_return', 'mean return, greedy policy'),
              ('greedy_cvar_return', 'CVaR_alpha of the returns, greedy policy')]
    fig, axes = _figure(1, len(panels), figsize=(5.0 * len(panels), 3.8), squeeze=False)
    for ax, (key, title) in zip(axes[0], panels):
        for method, c in by_method.items():
            _band(ax, c['episodes'], c[key], method)
        ax.set_xlabel('training episodes')
        ax.set_ylabel('CVaR_alpha of the test-set returns' if 'cvar' in key
                      else 'mean return on the test set')
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f'{domain}: the fixed test set, mean ± standard error over seeds', fontsize=11)
    return _save(fig, path)


def write_evaluation_curves(path: Path, by_method: dict[str, dict[str, np.ndarray]]) -> None:
    """Write eval_curves.csv: method, episodes, then mean and SE over seeds of every curve."""
    keys = ('sampled_mean_return', 'sampled_cvar_return', 'greedy_mean_return',
            'greedy_cvar_return')
    lines = ['method,seeds,episodes,' + ','.join(f'{k},{k}_se' for k in keys)]
    for method, c in by_method.items():
        seeds = c[keys[0]].shape[0]
        for j, episodes in enumerate(c['episodes']):
            cells = []
            for key in keys:
                column = c[key][:, j]
                se = column.std(ddof=1) / np.sqrt(seeds) if seeds > 1 else 0.0
                cells += [repr(float(column.mean())), repr(float(se))]
            lines.append(f'{method},{seeds},{int(episodes)},' + ','.join(cells))
    path.write_text('\n'.join(lines) + '\n')


def draw_figures(specs: Sequence[RunSpec], by_method: dict[str, dict[str, np.ndarray]],
                 out: Path, x_axis: str = 'split') -> list[Path]:
    """Draw every figure of the experiment under out; return their paths."""
    if not by_method:
        return []
    domain = specs[0].domain
    paths = [learning_curves(domain, by_method, out / 'learning_curves.png', x_axis)]
    gradient = grad_norm(domain, by_method, out / 'grad_norm.png')
    if gradient is not None:
        paths.append(gradient)
    tested = evaluation_curves(specs)
    if tested:
        write_evaluation_curves(out / 'eval_curves.csv', tested)
        paths.append(test_set_figure(domain, tested, out / 'test_set.png'))
    if domain == 'maze':
        w_map = maze_w_map(specs, out / 'w_map.png')
        if w_map is not None:
            paths.append(w_map)
        temperature = None
        for name, value in specs[0].overrides:
            if name == 'neutral_temperature':
                temperature = float(value)
        paths.append(maze_quantile_function(out / 'quantile_function.png',
                                            temperature=temperature))
    return paths
