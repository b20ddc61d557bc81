"""Actions per second of an exported policy in onnxruntime against the torch policy.

    python bench/onnx_speed.py [--seconds 2] [--batches 1 30]

For the maze's tabular mixture and InvertedPendulum's / HalfCheetah's Gaussian mixtures (the
domains' hidden sizes, random weights), times the deterministic and the sampled action of a
batch of observations: torch (`Policy.act` under inference_mode, one thread, as the policy node
runs it) and onnxruntime (`OnnxPolicy.act`, one thread). Prints actions per second (batch x
calls per second) and the ratio.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mixcvar_ros.core.models.export import OnnxPolicy, export_onnx  # noqa: E402
from mixcvar_ros.core.models.policies import (  # noqa: E402
    GaussianMixturePolicy, TabularMixturePolicy)

CASES = {
    'maze (tabular mixture)': lambda: TabularMixturePolicy(36, 4),
    'inverted_pendulum (mixture, 128x128)': lambda: GaussianMixturePolicy(
        5, 1, (128, 128), [-3.0], [3.0]),
    'half_cheetah (mixture, 256x256)': lambda: GaussianMixturePolicy(
        18, 6, (256, 256), [-1.0] * 6, [1.0] * 6),
}


def rate(call, seconds: float) -> float:
    """Return calls per second of call() over about `seconds`."""
    call()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        call()
        n += 1
    return n / (time.perf_counter() - start)


def main() -> int:
    """Time every case and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=2.0)
    parser.add_argument('--batches', type=int, nargs='+', default=[1, 30])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print('| policy | batch | mode | torch actions/s | onnxruntime actions/s | ratio |')
    print('|---|---|---|---|---|---|')
    with tempfile.TemporaryDirectory() as folder:
        for name, make in CASES.items():
            policy = make()
            path = export_onnx(policy, Path(folder) / 'p.onnx', {'version': 0})
            runtime = OnnxPolicy(path)
            rng = np.random.default_rng(0)
            generator = torch.Generator()
            for batch in args.batches:
                obs = (rng.integers(0, 36, batch) if policy.tabular else
                       rng.normal(size=(batch, policy.arch['obs_dim'])).astype(np.float32))
                for deterministic in (True, False):
                    def with_torch():
                        with torch.inference_mode():
                            policy.act(policy.obs_tensor(obs), deterministic,
                                       generator).numpy()
                    torch_rate = batch * rate(with_torch, args.seconds)
                    onnx_rate = batch * rate(lambda: runtime.act(obs, deterministic, rng),
                                             args.seconds)
                    mode = 'deterministic' if deterministic else 'sampled'
                    print(f'| {name} | {batch} | {mode} | {torch_rate:,.0f} | {onnx_rate:,.0f} '
                          f'| {onnx_rate / torch_rate:.2f} |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
