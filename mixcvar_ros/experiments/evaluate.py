"""Evaluate each finished run's final policy on fresh episodes, and break down how they end.

Training metrics describe the batches the policy was trained on. To ask *how* a final policy
behaves (does a LunarLander policy touch down left, touch down right, or hover until the
500-step horizon?) the runner's `--evaluate K` rolls out every finished run's
`checkpoints/policy.safetensors`, as deployed (stochastic, as trained), on K episodes from the
evaluation seed, and writes `<run>/evaluation.json` and `<out>/aggregate/evaluation.{md,json}`
(mean +- SE over seeds). The evaluation seed differs from every training seed's env stream.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from mixcvar_ros.core.episodes import Episode
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.risk import cvar
from mixcvar_ros.experiments.aggregate import mean_se, mean_se_text, strict_json
from mixcvar_ros.experiments.runner import RunSpec, finished

EVALUATION_FILE = 'evaluation.json'
EVALUATION_SEED = 1_000_003        # far from the seeds 0..N-1 that training runs use


def outcomes(domain: str, episodes: Sequence[Episode]) -> dict[str, float]:
    """Return how the episodes ended, as fractions (and the domain's own facts).

    Every domain: `terminated` (a terminal state) vs `truncated` (the horizon). LunarLander:
    `landed` (both legs touched down at some step), `landed_left` / `landed_right` of all
    episodes, `left_of_landed`, and `no_touchdown` (e.g. hovering until the horizon).
    MuJoCo domains: the mean final X.
    """
    n = len(episodes)
    if n == 0:
        return {}
    out = {'terminated': sum(e.terminated for e in episodes) / n}
    out['truncated'] = 1.0 - out['terminated']
    if domain == 'lunar_lander':
        sides = [e.info.get('landing_side') for e in episodes]
        landed = sum(s is not None for s in sides)
        out['landed'] = landed / n
        out['landed_left'] = sides.count('left') / n
        out['landed_right'] = sides.count('right') / n
        out['left_of_landed'] = sides.count('left') / landed if landed else math.nan
        out['no_touchdown'] = 1.0 - out['landed']
    if any('final_x' in e.info for e in episodes):
        out['final_x'] = float(np.mean([float(e.info.get('final_x', math.nan))
                                        for e in episodes]))
    return out


def evaluate_run(spec: RunSpec, episodes: int, seed: int = EVALUATION_SEED) -> dict:
    """Roll out a finished run's final policy on `episodes` episodes; return the numbers."""
    from mixcvar_ros.core.checkpoint import load_checkpoint
    from mixcvar_ros.core.collect import EpisodeCollector
    from mixcvar_ros.core.trainer import build_policy
    from sim_bridge.vector import VectorEnv

    overrides = {name: yaml.safe_load(value) for name, value in spec.overrides}
    cfg = load_experiment(spec.domain, {'algorithm': spec.method, 'seed': spec.seed,
                                        **overrides})
    env = VectorEnv(cfg.env_id, cfg.slots, seed, cfg.env_kwargs())
    try:
        policy, _ = build_policy(cfg, env.single_observation_space, env.single_action_space)
        info = load_checkpoint(spec.run_dir / 'checkpoints' / 'policy.safetensors', policy,
                               'policy')
        batch = EpisodeCollector(env, policy, seed).collect(episodes)
    finally:
        env.close()
    returns = [e.total_reward for e in batch]
    return {
        'run': spec.name, 'method': spec.method, 'seed': spec.seed, 'episodes': episodes,
        'evaluation_seed': seed, 'policy_version': info.version,
        'mean_return': float(np.mean(returns)),
        'cvar_return': cvar(returns, cfg.alpha),
        'risk_averse_rate': cfg.domain.risk_averse_rate(batch),
        'mean_length': float(np.mean([e.length for e in batch])),
        'outcomes': outcomes(spec.domain, batch),
    }


def cached(spec: RunSpec, episodes: int, seed: int) -> dict | None:
    """Return the run's evaluation.json if it is of this many episodes and this seed."""
    try:
        data = json.loads((spec.run_dir / EVALUATION_FILE).read_text())
    except (OSError, ValueError):
        return None
    same = data.get('episodes') == episodes and data.get('evaluation_seed') == seed
    return data if same else None


def evaluate(specs: Sequence[RunSpec], episodes: int, out_dir: Path,
             seed: int = EVALUATION_SEED, print_fn=print) -> list[dict]:
    """Evaluate every finished run (reusing a matching evaluation.json); write the summary."""
    results = []
    for spec in specs:
        if not finished(spec):
            continue
        result = cached(spec, episodes, seed)
        if result is None:
            result = evaluate_run(spec, episodes, seed)
            (spec.run_dir / EVALUATION_FILE).write_text(json.dumps(strict_json(result), indent=1,
                                                                   allow_nan=False))
        print_fn(f'evaluated {spec.name}: return {result["mean_return"]:.2f}, '
                 f'risk-averse rate {result["risk_averse_rate"]:.3f}')
        results.append(result)
    if results:
        out_dir.mkdir(parents=True, exist_ok=True)
        table = summary_by_method(results)
        (out_dir / 'evaluation.json').write_text(json.dumps(strict_json(table), indent=1,
                                                            allow_nan=False))
        (out_dir / 'evaluation.md').write_text(render(table, episodes, seed))
    return results


def summary_by_method(results: Sequence[dict]) -> dict[str, dict]:
    """Return, per method, its seeds and mean +- SE over seeds of every evaluated number."""
    table: dict[str, dict] = {}
    for method in dict.fromkeys(r['method'] for r in results):
        runs = [r for r in results if r['method'] == method]
        keys = ['mean_return', 'cvar_return', 'risk_averse_rate', 'mean_length']
        row = {'seeds': [r['seed'] for r in runs]}
        for key in keys:
            row[key] = mean_se([r[key] for r in runs])
        for key in dict.fromkeys(k for r in runs for k in r['outcomes']):
            row[key] = mean_se([r['outcomes'].get(key, math.nan) for r in runs])
        table[method] = row
    return table


def render(table: dict[str, dict], episodes: int, seed: int) -> str:
    """Return the markdown table of summary_by_method()."""
    keys = list(dict.fromkeys(k for row in table.values() for k in row if k != 'seeds'))
    lines = [f'Final policies, {episodes} episodes each from evaluation seed {seed}; '
             'mean ± SE over seeds.', '',
             '| method | seeds | ' + ' | '.join(keys) + ' |',
             '|---|---|' + '---|' * len(keys)]
    for method, row in table.items():
        cells = []
        for key in keys:
            digits = 1 if key in ('mean_return', 'cvar_return', 'mean_length') else 3
            cells.append(mean_se_text(row.get(key, (math.nan, math.nan)), digits))
        lines.append(f'| {method} | {len(row["seeds"])} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'
