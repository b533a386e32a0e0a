"""Every error that ctflow reports to a user.

Each message is one line that names where the problem is (the workflow file,
the stage, the key) and what would be accepted. Only the CLI prints them.
"""

from __future__ import annotations


class CtflowError(Exception):
    """Base class: a problem that the user can fix, reported as one line."""

    exit_code = 2


class WorkflowError(CtflowError):
    """The workflow file (or an override) is invalid."""


class RegistryError(CtflowError):
    """A task could not be found or loaded."""


class StoreError(CtflowError):
    """The artifact store is missing, unreadable or inconsistent."""


class ArtifactError(CtflowError):
    """An artifact is missing or cannot be opened or exported."""


class StageError(CtflowError):
    """A stage failed while it ran; the message names the stage."""

    exit_code = 1


class PreflightError(CtflowError):
    """Work that cannot fit (the store's free space, a worker's memory), refused before it starts."""


class LockTimeout(CtflowError):
    """A lock on a store entry could not be taken in time."""

    exit_code = 1


class CorrectionError(WorkflowError):
    """A correction from the dashboard that cannot be written into the workflow file."""


class ModelError(CtflowError, ValueError):
    """A stage's input that cannot be processed as given (an unsolvable model, say): one line, before work."""
