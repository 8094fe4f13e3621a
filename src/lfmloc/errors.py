"""Exceptions raised by lfmloc for bad input.

Every error a user can cause (wrong shapes, impossible optics, unreadable
files) is raised as :class:`LfmlocError` with a one-line message that says
what is wrong and what to do. The command-line interface prints that line and
exits with status 2 instead of showing a traceback.
"""

from __future__ import annotations

__all__ = ["LfmlocError", "OpticsError", "InputError"]


class LfmlocError(ValueError):
    """Base class of the errors a user can cause; the message is one line."""


class OpticsError(LfmlocError):
    """An impossible or inconsistent microscope description."""


class InputError(LfmlocError):
    """An array or file that cannot be used as given."""
