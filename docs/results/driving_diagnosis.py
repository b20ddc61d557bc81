"""Read the Driving Game diagnosis's kept data (docs/protocol/driving_diagnosis.md).

Per seed: the final policy's evaluation CVaR_0.05, the last test-set CVaR of the mixture and of
each component alone, which component the mixture follows, and w over the last 50 updates.
Usage: python docs/results/driving_diagnosis.py [DATA_DIR]
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parent / 'data' / 'driving_diagnosis'
COLLAPSED_BELOW = -5000.0        # the protocol's collapse threshold on the evaluation CVaR


def table(path: Path) -> list[dict[str, str]]:
    """Return the rows of a kept (gzipped) CSV."""
    return list(csv.DictReader(io.StringIO(gzip.decompress(path.read_bytes()).decode())))


def follows(mixture: float, neutral: float, adjustable: float) -> str:
    """Return which component's CVaR the mixture's is within 10% of (or 'neither')."""
    close = [name for name, value in (('neutral', neutral), ('adjustable', adjustable))
             if abs(mixture - value) <= 0.1 * abs(value)]
    return ' and '.join(close) or 'neither'


def main(data: Path = DATA) -> int:
    print('| seed | evaluation CVaR_0.05 | collapsed | test CVaR: mixture / neutral / adjustable '
          '(last) | follows | mean w, last 50 updates | w min / max, last 50 |')
    print('|---|---|---|---|---|---|---|')
    for run in sorted(data.glob('mix-seed*'), key=lambda p: int(p.name.removeprefix('mix-seed'))):
        evaluation = json.loads((run / 'evaluation.json').read_text())
        cvar = evaluation['cvar_return']
        evals = table(run / 'eval.csv.gz')
        last = max(int(r['update']) for r in evals)
        at = {r['policy']: float(r['cvar_return']) for r in evals if int(r['update']) == last}
        rows = table(run / 'metrics.csv.gz')[-50:]
        w = [float(r['mean_w']) for r in rows]
        low = min(float(r['w_min']) for r in rows)
        high = max(float(r['w_max']) for r in rows)
        print(f'| {run.name.removeprefix("mix-seed")} | {cvar:,.0f} | '
              f'{"yes" if cvar < COLLAPSED_BELOW else "no"} | {at["mixture"]:,.0f} / '
              f'{at["neutral"]:,.0f} / {at["adjustable"]:,.0f} | '
              f'{follows(at["mixture"], at["neutral"], at["adjustable"])} | '
              f'{sum(w) / len(w):.3f} | {low:.3f} / {high:.3f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else DATA))
