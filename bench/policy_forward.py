"""CPU time of one batched policy step (`Policy.act` as the policy node calls it) per domain.

Builds the domain's policy at its YAML sizes with random weights, acts on B random
observations per call, and prints the CPU microseconds per batch (min over rounds) and, with
--ops, torch's profiler table; --tree runs another source tree's policies for a before/after::

    .venv/bin/python bench/policy_forward.py --domain half_cheetah --batch 15 --rounds 5
    .venv/bin/python bench/policy_forward.py --tree /tmp/old-tree --save /tmp/old.npy
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--domain', default='half_cheetah', help='a domain of the runner')
    parser.add_argument('--batch', type=int, default=15, help='observations per call (B)')
    parser.add_argument('--calls', type=int, default=1000, help='calls per round')
    parser.add_argument('--rounds', type=int, default=5, help='rounds; the minimum is printed')
    parser.add_argument('--tree', type=Path, help='import mixcvar_ros from this source tree')
    parser.add_argument('--save', type=Path, help='save the actions of 200 seeded calls (.npy), '
                        'to compare trees bit for bit')
    parser.add_argument('--ops', action='store_true', help="also print torch's profiler table")
    args = parser.parse_args()
    # This tree's sources (or --tree's), not the copy that `pip install .` left in the venv.
    sys.path.insert(0, str((args.tree or Path(__file__).resolve().parents[1]).resolve()))

    import numpy as np
    import torch

    from mixcvar_ros.core.experiment import load_experiment
    from mixcvar_ros.core.runs.build import build_policy
    from sim_bridge.envs import make
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = load_experiment(args.domain)
    probe = make(cfg.env_id, **cfg.env_kwargs())
    try:
        policy, _ = build_policy(cfg, probe.observation_space, probe.action_space)
    finally:
        probe.close()
    obs_dim = policy.arch['obs_dim']
    rng = np.random.default_rng(0)
    batches = [rng.standard_normal((args.batch, obs_dim)).astype(np.float32)
               for _ in range(200)]
    generator = torch.Generator()

    def act(i: int, obs: np.ndarray) -> np.ndarray:
        generator.manual_seed(i)
        with torch.inference_mode():
            return policy.act(policy.obs_tensor(obs), False, generator).numpy()

    if args.save:
        np.save(args.save, np.stack([act(i, obs) for i, obs in enumerate(batches)]))
    rounds = []
    for _ in range(args.rounds):
        start = time.process_time()
        for i in range(args.calls):
            act(i, batches[i % len(batches)])
        rounds.append((time.process_time() - start) / args.calls * 1e6)
    print(f'{args.domain} {type(policy).__name__} B={args.batch}: {min(rounds):.1f} us CPU per '
          f'batch (min of {args.rounds}; rounds {", ".join(f"{r:.0f}" for r in rounds)})')
    if args.ops:
        from torch.profiler import profile, ProfilerActivity
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for i in range(300):
                act(i, batches[i % len(batches)])
        print(prof.key_averages().table(sort_by='self_cpu_time_total', row_limit=15))


if __name__ == '__main__':
    main()
