"""`python -m mixcvar_ros export --checkpoint DIR --format onnx --out FILE`: a policy elsewhere.

Writes the run's policy (for MIX both components and w, see mixcvar_ros.core.models.export for the
outputs and the action rules) as an ONNX model, then checks it: onnxruntime's outputs against
torch's on --check seeded observations (default 1000, from episodes of the policy in its
environment), printing the largest difference of each output. Fails (exit 1) when the
deterministic actions differ by more than --tolerance (default 1e-5). The policy node serves
the file with `-p checkpoint:=policy.onnx`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from mixcvar_ros.core.errors import CheckpointError, CoreInputError


def observations(cfg, policy, count: int, seed: int) -> np.ndarray:
    """Return `count` observations from seeded episodes of the policy (sampled actions)."""
    from mixcvar_ros.core.data.collect import EpisodeCollector
    from sim_bridge.vector import VectorEnv

    env = VectorEnv(cfg.env_id, 8, seed, cfg.env_kwargs())
    found: list[np.ndarray] = []
    try:
        collector = EpisodeCollector(env, policy, seed)
        while sum(len(o) for o in found) < count:
            found += [e.observations for e in collector.collect(8)]
    finally:
        env.close()
    return np.concatenate(found)[:count]


def main(argv: list[str] | None = None) -> int:
    """Export and check; 0 when the check passes, 1 when it does not, 2 on bad arguments."""
    parser = argparse.ArgumentParser(prog='python -m mixcvar_ros export',
                                     description=__doc__.split('\n\n')[1])
    parser.add_argument('--checkpoint', required=True, type=Path,
                        help='a run directory, its checkpoints/, or a policy.safetensors')
    parser.add_argument('--format', choices=('onnx',), default='onnx',
                        help='the model format (default onnx)')
    parser.add_argument('--out', required=True, type=Path, metavar='FILE',
                        help='the model file to write')
    parser.add_argument('--check', type=int, default=1000, metavar='N',
                        help='observations compared between onnxruntime and torch '
                        '(default 1000)')
    parser.add_argument('--tolerance', type=float, default=1e-5,
                        help='largest difference of the deterministic actions that passes '
                        '(default 1e-5)')
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the episodes the observations come from (default 0)')
    parser.add_argument('--experiment', metavar='DOMAIN',
                        help='the domain, for a checkpoint without a run state beside it')
    parser.add_argument('--algorithm',
                        help='the algorithm that made the checkpoint, with --experiment')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NAME=VALUE', help='replace one of the run\'s settings '
                        '(repeatable)')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from mixcvar_ros.core.models.export import compare, export_onnx
    from mixcvar_ros.experiments.evaluate import load_saved_policy

    try:
        cfg, policy, info, policy_file = load_saved_policy(
            args.checkpoint, args.experiment, args.algorithm, args.overrides)
        if args.check < 1:
            raise CoreInputError('--check must be >= 1')
        args.out.parent.mkdir(parents=True, exist_ok=True)
        export_onnx(policy, args.out, {'version': info.version, 'experiment': cfg.experiment,
                                       'algorithm': cfg.algorithm, 'env': cfg.env_id,
                                       'source': str(policy_file)})
        torch.manual_seed(args.seed)
        obs = observations(cfg, policy, args.check, args.seed)
        differences = compare(args.out, policy, obs)
    except (CoreInputError, CheckpointError, OSError) as exc:
        sys.stderr.write(f'export: {exc}\n')
        return 2
    worst = max(differences.values())
    print(f'wrote {args.out} ({cfg.experiment} / {cfg.algorithm}, version {info.version}); '
          f'onnxruntime against torch on {len(obs)} observations:')
    for name, diff in differences.items():
        print(f'  {name}: largest difference {diff:.3g}')
    print(f'largest difference {worst:.3g} (deterministic actions: '
          f'{differences["action"]:.3g}, tolerance {args.tolerance:g})')
    return 0 if differences['action'] <= args.tolerance else 1


if __name__ == '__main__':
    sys.exit(main())
