"""How an experiment says that its job failed (the command line exits 1 with the message)."""

from __future__ import annotations

__all__ = ["CommandFailed"]


class CommandFailed(RuntimeError):
    """The command ran but its job failed (a failed episode, an empty database, no result)."""
