"""How a node's process ends: the Stop a node sets, the exit codes, and what means "cannot start".

A node asks its process to stop by setting its `stop` attribute to a Stop; the process then
exits with the Stop's code. Exit 2 means the node could not start (an invalid parameter, a
run directory it must not use); its message starts with "<executable>: cannot start: ".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from mixcvar_ros.core.errors import CheckpointError, CoreInputError

# The errors that a node's construction raises for what it was given: exit EXIT_CANNOT_START.
SETUP_ERRORS = (CoreInputError, CheckpointError, InvalidParameterValueException,
                InvalidParameterTypeException, ValueError, OSError)
# Exit codes besides 0: the node could not start; a run stopped by an error it cannot get past
# (a full disk); and one stopped because a peer node stayed away longer than peer_timeout.
EXIT_CANNOT_START, EXIT_FAILED, EXIT_PEER_MISSING = 2, 1, 3


class Stop(NamedTuple):
    """Why a node asks its process to stop, and the exit code that says so."""

    reason: str
    code: int


def stop_requested(nodes: Sequence[Node]) -> Stop | None:
    """Return the first Stop a node has set (its `stop` attribute), None if none has."""
    return next((n.stop for n in nodes if getattr(n, 'stop', None) is not None), None)
