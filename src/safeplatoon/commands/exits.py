"""Exit codes of ``safeplatoon`` and the error that carries one (README "Commands").

- ``0`` (:data:`EXIT_OK`): done.
- ``2`` (:data:`EXIT_BAD_INPUT`): bad input, refused before any work with one line naming the
  field and what is allowed; no output folder is created or changed.
- ``3`` (:data:`EXIT_DIVERGED`): training diverged (a non-finite action, loss, gradient or
  parameter); one line; the last good checkpoint is kept.
- ``130`` (:data:`EXIT_INTERRUPTED`): interrupted by Ctrl-C (SIGINT) or SIGTERM; the one line
  ``safeplatoon: interrupted``; an output folder holds the earlier result or nothing.

Nothing heavy is imported here: :mod:`safeplatoon.cli` reads it at start-up.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130


class CommandError(Exception):
    """A failure with its own exit code (e.g. :data:`EXIT_DIVERGED`); ``str(err)`` is one line."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code
