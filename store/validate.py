"""Checks of user-supplied values; each raises StoreError naming the input and what was expected."""

from __future__ import annotations

import json
import math
import re
from typing import Any, Mapping

import numpy as np

from .errors import StoreError

_SOURCE_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")


def as_int(value: Any, what: str) -> int:
    """``value`` as a Python int; bools, floats and strings are rejected (they hide mistakes)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise StoreError(f"{what} {value!r}: expected an integer")
    return int(value)


def frame_in_video(value: Any, frame_count: int, video_name: str, what: str = "frame") -> int:
    """A frame index checked against 0..frame_count-1."""
    frame = as_int(value, what)
    if not 0 <= frame < frame_count:
        raise StoreError(
            f"{what} {frame} is outside video {video_name!r}: expected 0..{frame_count - 1}"
        )
    return frame


def text(value: Any, what: str, max_len: int = 200, allow_empty: bool = False) -> str:
    """A stripped string of at most ``max_len`` characters (non-empty unless ``allow_empty``)."""
    if not isinstance(value, str):
        raise StoreError(f"{what} {value!r}: expected a string")
    stripped = value.strip()
    if (not stripped and not allow_empty) or len(stripped) > max_len:
        lower = 0 if allow_empty else 1
        raise StoreError(f"{what} {value!r}: expected {lower}-{max_len} characters")
    return stripped


def author(value: Any) -> str:
    """Who made an edit: 1-80 characters."""
    return text(value, "author", max_len=80)


def one_of(value: Any, allowed: tuple[str, ...], what: str) -> str:
    """``value`` if it is one of ``allowed``."""
    if value not in allowed:
        raise StoreError(f"{what} {value!r}: expected one of {list(allowed)}")
    return str(value)


def trajectory_source(value: Any) -> str:
    """A short lowercase word such as 'gps', 'synthetic' or 'vo'."""
    if not isinstance(value, str) or not _SOURCE_RE.match(value):
        raise StoreError(
            f"trajectory source {value!r}: expected a short lowercase word such as 'gps', 'synthetic' or 'vo'"
        )
    return value


def json_object(value: Any, what: str) -> str | None:
    """A mapping encoded as JSON (sorted keys, no NaN), or None for None."""
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise StoreError(f"{what} {value!r}: expected a mapping (dict) or None")
    try:
        return json.dumps(dict(value), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what}: expected JSON-serialisable values without NaN ({exc})") from exc


def positive_number(value: Any, what: str) -> float:
    """A finite number > 0."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise StoreError(f"{what} {value!r}: expected a number > 0")
    number = float(value)
    if not math.isfinite(number) or number <= 0:
        raise StoreError(f"{what} {value!r}: expected a finite number > 0")
    return number


def frame_array(values: Any, frame_count: int, video_name: str, what: str) -> np.ndarray:
    """Unique frame indices (int64, in the video) from a sequence or array."""
    frames = np.asarray(values)
    if frames.ndim != 1:
        raise StoreError(f"{what}: expected a 1-D sequence of frame indices, got shape {frames.shape}")
    if frames.size == 0:
        return frames.astype(np.int64)
    if not np.issubdtype(frames.dtype, np.integer):
        raise StoreError(f"{what}: expected integer frame indices, got dtype {frames.dtype}")
    frames = frames.astype(np.int64)
    low, high = int(frames.min()), int(frames.max())
    if low < 0 or high >= frame_count:
        bad = low if low < 0 else high
        raise StoreError(f"{what}: frame {bad} is outside video {video_name!r}: expected 0..{frame_count - 1}")
    if np.unique(frames).size != frames.size:
        raise StoreError(f"{what}: expected each frame at most once")
    return frames


def finite_floats(values: Any, what: str, shape: tuple[int, ...]) -> np.ndarray:
    """A float64 array of exactly ``shape`` with no NaN or infinity."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what}: expected numbers ({exc})") from exc
    if array.shape != shape:
        raise StoreError(f"{what}: expected shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise StoreError(f"{what}: expected finite numbers (found NaN or infinity)")
    return array


_USER_NAME_RE = re.compile(r"^\w[\w .@'-]{0,79}$")


def user_name(value: Any) -> str:
    """An annotator's name: 1-80 characters, letters, digits, spaces and . @ ' - (it is the author of
    their edits, so it must fit ``author`` and read the same in every log and table)."""
    if not isinstance(value, str) or not _USER_NAME_RE.match(value) or value != value.strip():
        raise StoreError(
            f"user name {value!r}: expected 1-80 characters, starting with a letter or digit, of letters, digits, "
            "spaces and . @ ' -"
        )
    return value
