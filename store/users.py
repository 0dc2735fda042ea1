"""Annotators of a shared server (schema version 4): names and hashed login tokens, mixed into Store.

A token is 32 random bytes from ``secrets`` (URL-safe text); the store keeps only its SHA-256, so
a copy of the database logs nobody in. ``add_user`` returns the token once and it is never readable
again; ``revoke_user`` clears the hash (the name stays, as the author of past edits), and adding a
revoked name again issues a fresh token. ``user_for_token`` compares digests with
``hmac.compare_digest`` so a wrong guess takes as long however close it came.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets

from . import validate as check
from .errors import StoreError
from .records import User

TOKEN_BYTES = 32
# What secrets.token_urlsafe(32) produces (43 characters); anything else is refused before hashing,
# so a megabyte "token" costs nothing.
_TOKEN_RE = re.compile(r"^[A-Za-z0-9_-]{43}$")
_USER_COLUMNS = "name, created_at, token_issued_at, revoked_at"


def new_token() -> str:
    """A fresh login token: 32 random bytes as URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def token_digest(token: str) -> str:
    """The SHA-256 hex digest of a token: what the store keeps instead of the token."""
    return hashlib.sha256(token.encode("ascii")).hexdigest()


def looks_like_token(value: object) -> bool:
    """True if ``value`` has the form of a token this store issues (not whether it is valid)."""
    return isinstance(value, str) and _TOKEN_RE.match(value) is not None


class UserTable:
    """User methods of :class:`store.Store` (which provides ``_read``, ``_write``, ``_row``, ``_rows``
    and ``_clock``)."""

    def add_user(self, name: str) -> tuple[User, str]:
        """Add an annotator (or give a revoked one a new token); returns the user and their token,
        which is shown to nobody else and never stored. StoreError for a bad or active name."""
        name = check.user_name(name)
        token = new_token()
        now = self._clock()
        with self._write() as conn:
            row = self._row(conn, f"SELECT {_USER_COLUMNS} FROM users WHERE name = ?", (name,))
            if row is not None and row["revoked_at"] is None:
                raise StoreError(
                    f"user {row['name']!r} already exists: expected a new name "
                    f"(to give {row['name']!r} a new token, revoke the old one first: scenemark users revoke {row['name']})"
                )
            if row is None:
                conn.execute(
                    "INSERT INTO users (name, token_sha256, created_at, token_issued_at) VALUES (?, ?, ?, ?)",
                    (name, token_digest(token), now, now),
                )
            else:
                conn.execute(
                    "UPDATE users SET token_sha256 = ?, token_issued_at = ?, revoked_at = NULL WHERE name = ?",
                    (token_digest(token), now, name),
                )
            user = User(**dict(self._row(conn, f"SELECT {_USER_COLUMNS} FROM users WHERE name = ?", (name,))))
        return user, token

    def users(self) -> list[User]:
        """Every annotator, active and revoked, by name."""
        with self._read() as conn:
            rows = self._rows(conn, f"SELECT {_USER_COLUMNS} FROM users ORDER BY name COLLATE NOCASE")
        return [User(**dict(r)) for r in rows]

    def revoke_user(self, name: str) -> User:
        """Stop ``name``'s token from logging in (at once, for new requests and open pages alike: the
        proxy re-checks). StoreError for an unknown or already revoked name; nothing changes then."""
        if not isinstance(name, str):
            raise StoreError(f"user {name!r}: expected a user name")
        with self._write() as conn:
            row = self._row(conn, f"SELECT {_USER_COLUMNS} FROM users WHERE name = ?", (name,))
            if row is None:
                known = [r["name"] for r in self._rows(conn, "SELECT name FROM users ORDER BY name COLLATE NOCASE")]
                raise StoreError(f"user {name!r} is unknown: expected one of {known} (scenemark users list)")
            if row["revoked_at"] is not None:
                raise StoreError(f"user {row['name']!r} was already revoked at {row['revoked_at']}: expected an active user")
            conn.execute(
                "UPDATE users SET token_sha256 = NULL, token_issued_at = NULL, revoked_at = ? WHERE name = ?",
                (self._clock(), row["name"]),
            )
            user = User(**dict(self._row(conn, f"SELECT {_USER_COLUMNS} FROM users WHERE name = ?", (row["name"],))))
        return user

    def user_for_token(self, token: object) -> User | None:
        """The active user whose token this is, or None (malformed, unknown or revoked)."""
        if not looks_like_token(token):
            return None
        digest = token_digest(token)  # type: ignore[arg-type]
        with self._read() as conn:
            rows = self._rows(conn, f"SELECT {_USER_COLUMNS}, token_sha256 FROM users WHERE token_sha256 IS NOT NULL")
        found = None
        for row in rows:  # every row compared, in constant time each: no early exit to time
            if hmac.compare_digest(row["token_sha256"], digest):
                found = row
        if found is None:
            return None
        values = dict(found)
        del values["token_sha256"]
        return User(**values)
