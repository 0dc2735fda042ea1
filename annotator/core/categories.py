"""Scene categories: a code (short, used in files and keys), a name and a colour."""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import UserError


@dataclass(frozen=True)
class Category:
    """One scene category, e.g. ``Category("SR", "straight road", "#3b82f6")``."""

    code: str
    name: str
    color: str  # "#rrggbb"


# The paper's three categories (Sec. IV-A.3).
DEFAULT_CATEGORIES: tuple[Category, ...] = (
    Category("SR", "straight road", "#3b82f6"),
    Category("TR", "turn road", "#f59e0b"),
    Category("AT", "alerting traffic", "#ef4444"),
)

# The colour of frames without a label (before the first anchor, or a label no category has):
# the timeline strips and the trajectory view draw them alike.
NO_LABEL_RGB = (160, 160, 160)


class CategoryError(UserError):
    """A category code, name or colour that is not valid."""


_CODE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,15}$")
_COLOR_RE = re.compile(r"^#[0-9a-fA-F]{6}$")


def validate_category(code: str, name: str, color: str) -> Category:
    """Return a Category, or raise CategoryError saying which field is wrong and what was expected."""
    if not isinstance(code, str) or not _CODE_RE.match(code):
        raise CategoryError(
            f"category code {code!r}: expected 1-16 letters, digits or '_', starting with a letter"
        )
    if not isinstance(name, str) or not name.strip() or len(name) > 80:
        raise CategoryError(f"category {code}: name {name!r}: expected 1-80 characters")
    if not isinstance(color, str) or not _COLOR_RE.match(color):
        raise CategoryError(f"category {code}: colour {color!r}: expected '#rrggbb'")
    return Category(code, name.strip(), color.lower())


def hex_to_rgb(color: str) -> tuple[int, int, int]:
    """'#3b82f6' -> (59, 130, 246)."""
    return int(color[1:3], 16), int(color[3:5], 16), int(color[5:7], 16)
