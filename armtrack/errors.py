"""The project's exceptions: every error a user can cause is an :class:`InputError`.

The CLI turns an :class:`ArmtrackError` into one line on stderr and exit status 2; anything else
is a bug and keeps its traceback. Library code raises these (or subclasses, such as
:class:`armtrack.config.ConfigError`), never ``SystemExit``.
"""

from __future__ import annotations

__all__ = ["ArmtrackError", "InputError"]


class ArmtrackError(Exception):
    """Base of every exception armtrack raises on purpose."""


class InputError(ArmtrackError, ValueError):
    """Bad input (a file, a config, an argument); the message names the problem and the fix."""
