"""Encode + decode time of the step topics' messages (state, action, reward) per B.

Run: PYTHONPATH=. .venv/bin/python bench/codec_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from msg_schemas import codec
from msg_schemas.records import ActionBatch, INFO_FIELDS, RewardBatch, StateBatch


def records(batch: int, obs_dim: int = 17, act_dim: int = 6) -> dict[str, tuple]:
    """Return one state/action/reward record of B slots."""
    rng = np.random.default_rng(batch)
    stepped = np.ones(batch, bool)
    return {
        'state': StateBatch(10, stepped, np.arange(batch), np.arange(batch), np.zeros(batch, int),
                            0, rng.normal(size=(batch, obs_dim))),
        'action': ActionBatch(10, np.zeros(batch, int), 0, rng.normal(size=(batch, act_dim))),
        'reward': RewardBatch(10, stepped, rng.normal(size=batch), ~stepped, ~stepped,
                              rng.normal(size=(batch, obs_dim)),
                              rng.normal(size=(batch, len(INFO_FIELDS)))),
    }


def per_call_us(fn, arg, number: int = 2000, repeat: int = 5) -> float:
    """Return the best mean time of fn(arg) in microseconds."""
    best = float('inf')
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            fn(arg)
        best = min(best, (time.perf_counter() - start) / number)
    return best * 1e6


def main() -> None:
    """Print one line per (B, topic)."""
    for batch in (1, 16, 64):
        for topic, record in records(batch).items():
            encode, decode = codec.ENCODERS[topic], codec.DECODERS[topic]
            msg = encode(record)
            print(f'B={batch:2d} {topic:6s} encode {per_call_us(encode, record):6.1f} us  '
                  f'decode {per_call_us(decode, msg):6.1f} us', flush=True)


if __name__ == '__main__':
    main()
