"""Error and warning classes of the MCAP store: each names the file and the problem."""

from __future__ import annotations

from dataclasses import dataclass


class StoreError(ValueError):
    """A store file or directory cannot be used; the message names the file and the problem."""

    def __init__(self, file: str, problem: str) -> None:
        """Record which file failed and why."""
        super().__init__(f'{file}: {problem}')
        self.file = file
        self.problem = problem


class StoreConfigError(ValueError):
    """An argument given to a store writer or reader is invalid (the message names it)."""


class BagExistsError(StoreError):
    """The bag directory given to a writer already holds a bag (rosbag2 refuses it too)."""


class UnknownTopicError(StoreError):
    """A message was written to a topic that was never added with ``add_topic``."""


class DefinitionNotFoundError(StoreError):
    """A message type's ``.msg`` definition (or one of its dependencies) cannot be found."""


class StoreClosedError(StoreError):
    """A writer or reader was used after ``close()``."""


class StoreFullError(StoreError):
    """The disk filled up: the writer took its reserve to close the bag, and takes no more."""


@dataclass(eq=False)
class StoreWarning(UserWarning):
    """A problem found in one store file; the readable part of the file was kept.

    ``file`` is the path, ``problem`` says what is wrong, ``messages_kept`` how many of the
    file's messages the reader still delivers. Collected in ``BagReader.problems`` and also
    issued with ``warnings.warn``.
    """

    file: str
    problem: str
    messages_kept: int | None      # None: a problem of no file's messages (metadata.yaml)

    def __str__(self) -> str:
        """Say file, problem and what was kept in one line."""
        kept = '' if self.messages_kept is None else f' ({self.messages_kept} messages kept)'
        return f'{self.file}: {self.problem}{kept}'
