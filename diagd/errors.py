"""The root of diagd's exceptions: every error diagd raises on purpose is a ``DiagdError``.

The command line catches ``DiagdError`` once and prints its message as one line (exit 2 for
input errors); anything else is a bug. Modules define their own subclasses next to the code that
raises them (``DbcError`` here because the resource lookup below the CAN layer raises it too).
"""

from __future__ import annotations


class DiagdError(Exception):
    """Base of every error diagd raises on purpose; ``str(exc)`` is a message for the user."""


class DbcError(DiagdError):
    """A DBC file is missing, unreadable or lacks what diagd needs."""
