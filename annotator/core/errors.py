"""scenemark's errors: one base, and one class for what a user can get wrong.

``UserError`` is an input the user can fix (a bad file, an unknown label, a frame out of range,
too few anchors): its message names the input and what was expected, and whatever raised it
changed nothing. The page and the CLI show a ``UserError`` as a message; anything else is a bug
and shows its traceback. ``UserError`` is also a ``ValueError``, so callers that validate input
the ordinary Python way keep working.
"""

from __future__ import annotations


class ScenemarkError(Exception):
    """The base of every error scenemark raises on purpose."""


class UserError(ScenemarkError, ValueError):
    """An input a user can get wrong; the message names it and what was expected; nothing was changed."""
