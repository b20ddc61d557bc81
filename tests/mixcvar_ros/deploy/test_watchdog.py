"""The watchdog's verdicts and the loop statistics."""

from __future__ import annotations

import numpy as np

from mixcvar_ros.deploy.watchdog import RateMeter, Watchdog, Window


def test_never_arrived_stale_faulty_and_recovered():
    dog = Watchdog(['joints', 'odom'], max_age_s=0.1)
    assert dog.check(0.0) == ['joints: no message has arrived yet',
                              'odom: no message has arrived yet']
    dog.received('joints', 0.0, np.ones(2), None)
    dog.received('odom', 0.05, np.zeros(1), None)
    assert dog.check(0.1) == []
    assert dog.check(0.125) == ['joints: observation is 0.125 s old (max_obs_age_s 0.1)']
    dog.received('joints', 0.13, None, 'joints: wrong-length JointState')
    assert dog.check(0.14) == ['joints: wrong-length JointState']
    assert dog.sources['joints'].rejected == 1 and dog.sources['joints'].messages == 2
    dog.received('joints', 0.15, np.full(2, 3.0), None)
    dog.received('odom', 0.15, np.zeros(1), None)
    assert dog.check(0.16) == []
    assert dog.values()['joints'].tolist() == [3.0, 3.0]
    assert dog.age('joints', 0.16) == np.float64(0.16) - 0.15


def test_window_percentiles_and_rate():
    window = Window(100)
    assert np.isnan(window.percentile(50))
    for v in range(1000):
        window.add(v)
    assert len(window) == 100 and window.percentile(50) == 949.5
    rate = RateMeter(11)
    for i in range(50):
        rate.tick(i * 0.01)
    assert abs(rate.rate() - 100.0) < 1e-9
    rate.reset()
    assert np.isnan(rate.rate())
