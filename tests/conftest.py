"""Suite-wide setup: DDS on loopback in a per-run domain, and known third-party warnings."""

import os
import random

# Before anything imports rclpy: keep DDS discovery on loopback and give this run its own
# domain, so parallel runs (CI, a developer's shell) never see each other's nodes.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))

# Third-party DeprecationWarnings of the ROS wheels and Box2D (lark via rclpy's first Node(),
# Box2D's SWIG types); they are not ours and would fail a -W error run.
KNOWN_WARNINGS = (
    'ignore:module .sre_parse. is deprecated:DeprecationWarning',
    'ignore:module .sre_constants. is deprecated:DeprecationWarning',
    'ignore:builtin type:DeprecationWarning',
)


def pytest_configure(config):
    """Register the known-warning filters and our markers."""
    config.addinivalue_line('markers', 'linter: an ament linter run over the sources')
    for line in KNOWN_WARNINGS:
        config.addinivalue_line('filterwarnings', line)
