"""Error classes of the core: each names the argument or file that was wrong."""

from __future__ import annotations


class CoreInputError(ValueError):
    """An argument given to a core function is invalid (the message names it)."""


class NonFiniteUpdateError(FloatingPointError):
    """An update produced a NaN/inf loss or gradient; the parameters were left unchanged."""


class CheckpointError(ValueError):
    """A checkpoint cannot be loaded into a module (names, shapes or architecture differ)."""
