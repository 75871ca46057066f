"""The one exception type users see: its message says what input was wrong and how to fix it."""

__all__ = ["DepthbenchError"]


class DepthbenchError(Exception):
    """A bad input or configuration. The runner prints the message alone, marks the run FAILED, exits non-zero."""
