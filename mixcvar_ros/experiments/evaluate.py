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

from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.algorithms.risk import cvar
from mixcvar_ros.experiments.stats import mean_se, mean_se_text, strict_json
from mixcvar_ros.experiments.runner import RunSpec, finished

EVALUATION_FILE = 'evaluation.json'
EVALUATION_SEED = 1_000_003        # far from the seeds 0..N-1 that training runs use


def outcomes(domain: str, episodes: Sequence[Episode]) -> dict[str, float]:
    """Return how the episodes ended, as fractions (and the domain's own facts).

    Every domain: `terminated` (a terminal state) vs `truncated` (the horizon). LunarLander:
    `landed` (both legs touched down at some step), `landed_left` / `landed_right` of all
    episodes, `left_of_landed`, `no_touchdown` (e.g. hovering until the horizon), and the
    mean return split into `return_shaping`, `return_fuel`, `return_terminal`, `return_noise`.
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
        from sim_bridge.envs.lunar_lander import RETURN_PARTS, return_parts
        parts = [return_parts(e.observations, e.final_observation, e.actions, e.rewards,
                              e.terminated, float(e.info.get('reward_noise', 0.0)))
                 for e in episodes]
        for name in RETURN_PARTS:
            out['return_' + name] = float(np.mean([p[name] for p in parts]))
    if any('final_x' in e.info for e in episodes):
        out['final_x'] = float(np.mean([float(e.info.get('final_x', math.nan))
                                        for e in episodes]))
    return out


def evaluate_run(spec: RunSpec, episodes: int, seed: int = EVALUATION_SEED) -> dict:
    """Roll out a finished run's final policy on `episodes` test episodes; return the numbers.

    Episodic policies play the fixed test set (core.runs.episodic.TestSet) sampled and greedy;
    with keep_best the run's best_policy.safetensors is the one evaluated.
    """
    from mixcvar_ros.core.runs.checkpoint import load_checkpoint
    from mixcvar_ros.core.runs.build import build_policy
    from mixcvar_ros.core.runs.episodic import BEST_POLICY, TestSet
    from sim_bridge.hooks import ENV_HOOKS
    from sim_bridge.vector import VectorEnv

    cfg = spec.config()
    folder = spec.run_dir / 'checkpoints'
    checkpoint = folder / (BEST_POLICY if cfg.keep_best != 'off'
                           and (folder / BEST_POLICY).is_file() else 'policy.safetensors')
    greedy: dict = {}
    if cfg.off_policy:
        from mixcvar_ros.core.data.collect import rollout_actor
        from mixcvar_ros.core.models.actor import OffPolicyActor
        env = VectorEnv(cfg.env_id, cfg.slots, seed, cfg.env_kwargs())
        try:
            actor = OffPolicyActor(cfg, env.single_observation_space, env.single_action_space)
            info = actor.load_file(str(checkpoint))
            batch = rollout_actor(actor, env, episodes, info.version, seed)
        finally:
            env.close()
    else:
        test = TestSet(cfg, ENV_HOOKS, episodes, seed=seed)
        try:
            env = test.envs[0]
            policy, _ = build_policy(cfg, env.single_observation_space, env.single_action_space)
            info = load_checkpoint(checkpoint, policy, 'policy')
            batch = test.rollout(policy, seed=seed)
            best = test.rollout(policy, deterministic=True, seed=seed)
        finally:
            test.close()
        returns = [e.total_reward for e in best]
        greedy = {'mean_return': float(np.mean(returns)), 'cvar_return': cvar(returns, cfg.alpha),
                  'risk_averse_rate': cfg.domain.risk_averse_rate(best)}
    returns = [e.total_reward for e in batch]
    return {
        'run': spec.name, 'method': spec.method, 'seed': spec.seed, 'episodes': episodes,
        'evaluation_seed': seed, 'policy_version': info.version, 'checkpoint': checkpoint.name,
        'mean_return': float(np.mean(returns)),
        'cvar_return': cvar(returns, cfg.alpha),
        'risk_averse_rate': cfg.domain.risk_averse_rate(batch),
        'mean_length': float(np.mean([e.length for e in batch])),
        'outcomes': outcomes(spec.domain, batch),
        **({'greedy_' + k: v for k, v in greedy.items()}),
    }


def cached(spec: RunSpec, episodes: int, seed: int) -> dict | None:
    """Return the run's evaluation.json if it is of this many episodes and this seed."""
    try:
        data = json.loads((spec.run_dir / EVALUATION_FILE).read_text())
    except (OSError, ValueError):
        return None
    same = data.get('episodes') == episodes and data.get('evaluation_seed') == seed
    return data if same else None


def evaluate_one(spec: RunSpec, episodes: int, seed: int = EVALUATION_SEED,
                 print_fn=print) -> dict | None:
    """Evaluate a finished run (reusing a matching evaluation.json); None without its weights."""
    result = cached(spec, episodes, seed)
    if result is None and not (spec.run_dir / 'checkpoints' / 'policy.safetensors').is_file():
        # A run restored from kept data has its evaluation.json and no weights.
        print_fn(f'not evaluated {spec.label}: no checkpoints/policy.safetensors and no '
                 f'{EVALUATION_FILE} of {episodes} episodes from seed {seed}')
        return None
    if result is None:
        result = evaluate_run(spec, episodes, seed)
        (spec.run_dir / EVALUATION_FILE).write_text(json.dumps(strict_json(result), indent=1,
                                                               allow_nan=False))
    print_fn(f'evaluated {spec.label}: return {result["mean_return"]:.2f}, '
             f'risk-averse rate {result["risk_averse_rate"]:.3f}')
    return result


def evaluate(specs: Sequence[RunSpec], episodes: int, out_dir: Path,
             seed: int = EVALUATION_SEED, print_fn=print) -> list[dict]:
    """Evaluate every finished run (reusing a matching evaluation.json); write the summary."""
    results = []
    for spec in filter(finished, specs):
        result = evaluate_one(spec, episodes, seed, print_fn)
        if result is not None:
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
        keys = ['mean_return', 'cvar_return', 'risk_averse_rate', 'mean_length',
                'greedy_mean_return', 'greedy_cvar_return', 'greedy_risk_averse_rate']
        row = {'seeds': [r['seed'] for r in runs]}
        for key in keys:
            if any(key in r for r in runs):
                row[key] = mean_se([r.get(key, math.nan) for r in runs])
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
            digits = 1 if key.removeprefix('greedy_') in ('mean_return', 'cvar_return',
                                                          'mean_length') \
                or key.startswith('return_') else 3
            cells.append(mean_se_text(row.get(key, (math.nan, math.nan)), digits))
        lines.append(f'| {method} | {len(row["seeds"])} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


# --- `python -m mixcvar_ros evaluate`: one checkpoint, from the command line ------------------

DESCRIPTION = """\
Roll out a saved policy on K fresh seeded episodes (default 100, from the evaluation seed)
and report the mean return, CVaR_alpha of the returns, the domain's risk-averse rate and how
the episodes ended. DIR is a run directory (or its checkpoints/, or a policy.safetensors;
a MIX run's pi_neutral.safetensors rolls out pi_neutral alone); the run's settings come from
its checkpoints (a learner's or the local engine's run state), else give --experiment and
--algorithm. Without a display, MuJoCo renders through EGL (MUJOCO_GL=egl).
"""


def find_policy(path: Path) -> tuple[Path, Path]:
    """Return (policy.safetensors, run directory) for a run dir, its checkpoints/ or the file."""
    path = Path(path)
    if path.is_file():
        return path, path.parent.parent if path.parent.name == 'checkpoints' else path.parent
    for folder in (path / 'checkpoints', path):
        if (folder / 'policy.safetensors').is_file():
            run_dir = folder.parent if folder.name == 'checkpoints' else folder
            return folder / 'policy.safetensors', run_dir
    raise CoreInputError(f'{path}: no policy.safetensors there or in its checkpoints/')


def run_settings(run_dir: Path) -> dict | None:
    """Return the settings a run's newest run state was made with (None if it has none)."""
    from mixcvar_ros.core.runs.runstate import checkpoint_updates, load_state, node_state_path
    for update in reversed(checkpoint_updates(run_dir)):
        for name in ('learner', 'local'):
            path = node_state_path(run_dir, update, name)
            if path.exists():
                return load_state(path, name)['run'].get('config')
    return None


def saved_config(run_dir: Path, settings: dict | None, experiment: str | None,
                 algorithm: str | None, overrides: Sequence[str]):
    """Return the ExperimentConfig of a saved run: its settings, else the experiment's.

    `experiment` replaces settings of another experiment; `algorithm` and `--set`-style
    overrides go on top. CoreInputError when there is nothing to take them from.
    """
    from mixcvar_ros.core.experiment import ExperimentConfig
    from mixcvar_ros.experiments.grid import parse_overrides

    settings = dict(settings or {})
    if experiment and settings.get('experiment') != experiment:
        settings = dict(load_experiment(experiment).__dict__)
    if not settings:
        raise CoreInputError(f'{run_dir} holds no run state to take the settings from: give '
                             f'--experiment and --algorithm')
    if algorithm:
        settings['algorithm'] = algorithm
    settings.update({name: yaml.safe_load(value) for name, value in parse_overrides(overrides)})
    settings['run_dir'] = ''
    return ExperimentConfig(**settings)


def load_saved_policy(checkpoint: Path, experiment: str | None = None,
                      algorithm: str | None = None, overrides: Sequence[str] = ()):
    """Return (config, policy with its weights, BlobInfo, file) of a saved policy.

    The settings come from the run's newest run state; `experiment` (and `algorithm`,
    `--set`-style overrides) give or replace them.
    """
    from mixcvar_ros.core.runs.checkpoint import load_checkpoint, read_checkpoint_info
    from mixcvar_ros.core.models.policies import ComponentPolicy
    from mixcvar_ros.core.runs.build import build_policy, install_fixed_neutral
    from sim_bridge.hooks import ENV_HOOKS
    from sim_bridge.envs import make

    policy_file, run_dir = find_policy(checkpoint)
    cfg = saved_config(run_dir, run_settings(run_dir), experiment, algorithm, overrides)
    probe = make(cfg.env_id, **cfg.env_kwargs())
    try:
        policy, _ = build_policy(cfg, probe.observation_space, probe.action_space)
    finally:
        probe.close()
    install_fixed_neutral(policy, cfg, ENV_HOOKS)
    if read_checkpoint_info(policy_file).component == 'pi_neutral':
        # A MIX run's pi_neutral (IQL's or DQN's) acts alone: the appendix's pre-trained one.
        if cfg.algorithm != 'mix':
            raise CoreInputError(f'{policy_file} holds a pi_neutral: evaluate it with '
                                 f'--algorithm mix, not {cfg.algorithm}')
        info = load_checkpoint(policy_file, policy.neutral, 'pi_neutral')
        return cfg, ComponentPolicy(policy, 'neutral'), info, policy_file
    info = load_checkpoint(policy_file, policy, 'policy')
    return cfg, policy, info, policy_file


def episode_frames(cfg, policy, episodes: int, seed: int, deterministic: bool) -> list:
    """Return the RGB frames of `episodes` episodes of the policy in a rendering env."""
    import gymnasium
    import torch

    import sim_bridge.envs  # noqa: F401  (registers the ids)
    from mixcvar_ros.core.data.collect import env_action

    env = gymnasium.make(cfg.env_id, render_mode='rgb_array', **cfg.env_kwargs())
    generator = torch.Generator().manual_seed(seed)
    frames = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            frames.append(env.render())
            done = False
            while not done:
                with torch.no_grad():
                    action = policy.act(policy.obs_tensor([obs]), deterministic,
                                        generator).numpy()[0]
                obs, _, terminated, truncated, _ = env.step(
                    env_action(env.action_space, np.asarray(action)))
                frames.append(env.render())
                done = terminated or truncated
    finally:
        env.close()
    return frames


def write_video(frames: list, path: Path, fps: int) -> None:
    """Write frames as a GIF, or an MP4 where imageio's ffmpeg plugin is installed."""
    import imageio.v2 as imageio
    if path.suffix.lower() == '.mp4':
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise CoreInputError('writing .mp4 needs imageio-ffmpeg (pip install '
                                 'imageio-ffmpeg); or write a .gif') from None
        imageio.mimwrite(path, frames, fps=fps)
    else:
        imageio.mimwrite(path, frames, duration=1000 / fps, loop=0)


def main(argv: list[str] | None = None) -> int:
    """Evaluate one checkpoint from the command line; 2 on bad arguments."""
    import argparse
    import os
    import sys

    parser = argparse.ArgumentParser(prog='python -m mixcvar_ros evaluate',
                                     description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--checkpoint', required=True, type=Path, metavar='DIR',
                        help='a run directory, its checkpoints/, or a policy.safetensors '
                        '(pi_neutral.safetensors: pi_neutral alone)')
    parser.add_argument('--episodes', type=int, default=100, metavar='K',
                        help='fresh episodes to roll out (default 100)')
    parser.add_argument('--deterministic', action='store_true',
                        help='act by each policy\'s mode (the mixture\'s most probable action, '
                        'or the mean of its heavier Gaussian component) instead of sampling')
    parser.add_argument('--video', type=Path, metavar='FILE',
                        help='also draw the first episodes to a GIF (.gif) or MP4 (.mp4, with '
                        'imageio-ffmpeg)')
    parser.add_argument('--video-episodes', type=int, default=3, metavar='M',
                        help='episodes drawn to --video (default 3)')
    parser.add_argument('--seed', type=int, default=EVALUATION_SEED,
                        help=f'seed of the first episode (default {EVALUATION_SEED}, the '
                        f'evaluation seed)')
    parser.add_argument('--experiment', metavar='DOMAIN',
                        help='the domain, for a checkpoint without a run state beside it (or '
                        'to replace the run\'s)')
    parser.add_argument('--algorithm',
                        help='the algorithm that made the checkpoint, with --experiment')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NAME=VALUE', help='replace one of the run\'s settings '
                        '(repeatable)')
    parser.add_argument('--json', type=Path, metavar='FILE',
                        help='also write the numbers to FILE as JSON')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.video is not None and 'DISPLAY' not in os.environ:
        os.environ.setdefault('MUJOCO_GL', 'egl')       # before MuJoCo is imported
    from mixcvar_ros.core.data.collect import EpisodeCollector
    from mixcvar_ros.core.errors import CheckpointError
    from sim_bridge.vector import VectorEnv

    try:
        if args.episodes < 1 or args.video_episodes < 1:
            raise CoreInputError('--episodes and --video-episodes must be >= 1')
        cfg, policy, info, policy_file = load_saved_policy(
            args.checkpoint, args.experiment, args.algorithm, args.overrides)
        env = VectorEnv(cfg.env_id, min(cfg.slots, args.episodes), args.seed, cfg.env_kwargs())
        try:
            batch = EpisodeCollector(env, policy, args.seed, args.deterministic).collect(
                args.episodes)
        finally:
            env.close()
        frames = (episode_frames(cfg, policy, args.video_episodes, args.seed,
                                 args.deterministic) if args.video is not None else [])
    except (CoreInputError, CheckpointError) as exc:
        sys.stderr.write(f'evaluate: {exc}\n')
        return 2
    except Exception as exc:       # a renderer that cannot start says what is missing
        if args.video is None or 'gl' not in str(exc).lower():
            raise
        sys.stderr.write(f'evaluate: cannot render ({exc}); MuJoCo needs EGL without a '
                         f'display (Debian: apt install libegl1 libgl1-mesa-dri) or a '
                         f'display (DISPLAY)\n')
        return 2
    returns = [e.total_reward for e in batch]
    result = {'checkpoint': str(policy_file), 'policy_version': info.version,
              'experiment': cfg.experiment, 'algorithm': cfg.algorithm,
              'episodes': args.episodes, 'seed': args.seed,
              'deterministic': args.deterministic, 'alpha': cfg.alpha,
              'mean_return': float(np.mean(returns)),
              'se_return': float(np.std(returns, ddof=1) / math.sqrt(len(returns)))
              if len(returns) > 1 else None,
              'cvar_return': cvar(returns, cfg.alpha),
              'risk_averse_rate': cfg.domain.risk_averse_rate(batch),
              'mean_length': float(np.mean([e.length for e in batch])),
              'outcomes': outcomes(cfg.experiment, batch)}
    mode = 'deterministic' if args.deterministic else 'sampled'
    se = f' ± {result["se_return"]:.2f}' if result['se_return'] is not None else ''
    lines = [f'{policy_file} (version {info.version}), {cfg.experiment} / {cfg.algorithm}, '
             f'{args.episodes} episodes from seed {args.seed}, {mode} actions:',
             f'  return {result["mean_return"]:.2f}{se} (mean ± SE), '
             f'CVaR_{cfg.alpha:g} {result["cvar_return"]:.2f}',
             f'  {cfg.domain.risk_averse_meaning}: {result["risk_averse_rate"]:.3f}',
             f'  mean length {result["mean_length"]:.1f} steps; '
             + ', '.join(f'{k} {v:.3f}' for k, v in result['outcomes'].items())]
    if frames:
        write_video(frames, args.video, 30 if cfg.experiment != 'maze' else 4)
        lines.append(f'  video: {args.video} ({len(frames)} frames of {args.video_episodes} '
                     f'episode(s))')
    sys.stdout.write('\n'.join(lines) + '\n')
    if args.json is not None:
        args.json.write_text(json.dumps(strict_json(result), indent=1, allow_nan=False))
    return 0
