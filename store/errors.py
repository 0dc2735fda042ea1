"""Errors the store raises for inputs a user can get wrong."""

from __future__ import annotations

from annotator.core.errors import UserError


class StoreError(UserError):
    """An input was invalid or conflicts with what is stored; nothing was changed."""


class MigrationError(StoreError):
    """The database file could not be brought to this code's schema version."""


class JobConflictError(StoreError):
    """A job was refused because another job is queued or running on the same video."""
