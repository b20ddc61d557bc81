"""The campaign view's counts and ETA."""

from __future__ import annotations

import pytest

from mixcvar_ros.experiments import progress
from mixcvar_ros.experiments.progress import CampaignProgress, RunProgress, eta_text


def test_the_eta_is_the_rows_left_at_the_rate_so_far(monkeypatch):
    clock = iter([0.0, 100.0])
    monkeypatch.setattr(progress.time, 'monotonic', lambda: next(clock))
    view = CampaignProgress([RunProgress('a', 1000, state='running'),
                             RunProgress('b', 1000)], live=False)
    view.runs['a'].rows = 200                        # 200 rows in 100 s; 1800 rows left
    assert view.eta_s() == pytest.approx(900.0)
    assert eta_text(900.0) == '15m00s' and eta_text(-3) == '0s' and eta_text(3725) == '1h02m'


def test_a_resumed_run_s_rows_count_from_its_checkpoint(monkeypatch):
    # The run had written 946 rows; its newest checkpoint holds 900, so the resume starts there.
    clock = iter([0.0, 60.0, 120.0])
    monkeypatch.setattr(progress.time, 'monotonic', lambda: next(clock))
    view = CampaignProgress([RunProgress('a', 1000, rows=946, state='running')], live=False)
    view.runs['a'].rows = 900
    assert view.eta_s() is None                       # nothing made yet since the resume
    view.runs['a'].rows = 960                         # 60 rows in 120 s; 40 left
    assert view.eta_s() == pytest.approx(80.0)
    assert view.counts() == {'done': 0, 'running': 1, 'failed': 0, 'pending': 0,
                             'interrupted': 0, 'skipped': 0}
