"""The project's own error types for mistakes a user can act on.

``rae-nwm`` exits with code 2 and a one-line message for an ``InputError`` (a missing file, a bad
flag or config value, an unreadable or mismatched checkpoint); every other exception is a bug and
shows its traceback. Each subclass also derives from the matching built-in, so callers that catch
``ValueError``, ``FileNotFoundError`` or ``KeyError`` keep working.
"""

from __future__ import annotations


class InputError(Exception):
    """Something the user supplied is wrong; the message says what, where and what to do."""


class InvalidInputError(InputError, ValueError):
    """A value, file content or shape that cannot be used."""


class InputFileNotFoundError(InputError, FileNotFoundError):
    """A path the user named does not exist."""


class UnknownKeyError(InputError, KeyError):
    """A name (config key, dataset, preset, checkpoint entry) that is not known."""

    def __str__(self) -> str:  # KeyError would print the message with quotes around it
        return str(self.args[0]) if self.args else ""


class ConfigError(InvalidInputError):
    """A config value or ``--set`` override that is out of range or of the wrong type."""
