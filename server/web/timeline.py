"""The timeline strip under the player: an RGB array, pure numpy, exact pixel for pixel.

Geometry (one definition, shared with the slider so the strip lines up with it): the strip shows
the frames of a ``view`` ``(first, last)`` (the whole video, 0..n-1, unless zoomed) in ``width``
columns; with ``span = last - first``, column ``c`` shows frame ``first + c * span // (width - 1)``
(floor), and frame ``k`` of the view is drawn at column ``round((k - first) * (width - 1) / span)``
(ticks, cursor). A slider over ``first..last`` puts its thumb at the same fraction of its track,
so when the strip is zoomed the Frame slider under it is zoomed too.

Layers, bottom to top: reference segments in their category's colour (grey before the first
anchor), a dark tick at every anchor, a white mark at the foot of an anchor whose label repeats
the previous anchor's (allowed but flagged), suggested anchors (a dotted magenta tick where the run
suggests one; a magenta cap over an anchor it sees no change at), and the current-frame cursor (black with white
sides, visible on any colour). The static part (everything but the cursor) is cached by
``TimelineRenderer`` so a frame change costs one array copy.
"""

from __future__ import annotations

import functools

import threading
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from annotator.core.anchors import Anchor, repeated_labels, sorted_anchors
from annotator.core.categories import NO_LABEL_RGB, hex_to_rgb
from annotator.core.errors import ScenemarkError

DEFAULT_WIDTH = 1000
DEFAULT_HEIGHT = 28

TICK_RGB = (20, 20, 20)
CUT_RGB = (255, 255, 255)  # a joined video's clip boundary, dashed
FLAG_RGB = (255, 255, 255)
FLAG_HALF_WIDTH = 2  # the flag mark spans columns x-2..x+2
FLAG_HEIGHT = 6  # ... and the bottom 6 rows
CURSOR_CORE_RGB = (0, 0, 0)
CURSOR_EDGE_RGB = (255, 255, 255)
SEPARATOR_ROWS = 3
SEPARATOR_RGB = (30, 30, 30)
GHOST_RGB = (255, 0, 255)  # a suggested anchor: dotted tick ("add") or a cap on an anchor ("check")
GHOST_CAP_ROWS = 6  # the "check" cap spans the top rows, FLAG_HALF_WIDTH either side

View = tuple[int, int]  # (first, last): the frames the strip shows, both included


class TimelineError(ScenemarkError, ValueError):
    """A timeline size or frame that cannot be drawn."""


def _check_geometry(n_frames: int, width: int, height: int) -> None:
    if n_frames < 1:
        raise TimelineError(f"n_frames {n_frames}: expected a video of at least 1 frame")
    if width < 2 or height < FLAG_HEIGHT:
        raise TimelineError(f"timeline size {width}x{height}: expected width >= 2 and height >= {FLAG_HEIGHT}")


def whole_view(n_frames: int) -> View:
    """The view of the whole video: (0, n - 1)."""
    return (0, max(int(n_frames) - 1, 0))


def check_view(view: View | None, n_frames: int) -> View:
    """``view`` as ints, or the whole video for None; TimelineError unless 0 <= first <= last < n."""
    if view is None:
        return whole_view(n_frames)
    first, last = int(view[0]), int(view[1])
    if not 0 <= first <= last < n_frames:
        raise TimelineError(f"view {first}..{last}: expected frames 0 <= first <= last <= {n_frames - 1}")
    return first, last


def in_view(frame: int, view: View) -> bool:
    """Whether ``frame`` lies in ``view``."""
    return view[0] <= frame <= view[1]


def column_frames(n_frames: int, width: int = DEFAULT_WIDTH, view: View | None = None) -> np.ndarray:
    """The frame each column shows: int64 (width,), ``first + c * span // (width - 1)``."""
    _check_geometry(n_frames, width, DEFAULT_HEIGHT)
    first, last = check_view(view, n_frames)
    return first + np.arange(width, dtype=np.int64) * (last - first) // (width - 1)


def frame_column(frame: int, n_frames: int, width: int = DEFAULT_WIDTH, view: View | None = None) -> int:
    """The column where frame ``frame`` is marked: ``round((frame - first) * (width - 1) / span)``."""
    _check_geometry(n_frames, width, DEFAULT_HEIGHT)
    first, last = check_view(view, n_frames)
    if not 0 <= frame < n_frames:
        raise TimelineError(f"frame {frame}: expected 0..{n_frames - 1}")
    if not first <= frame <= last:
        raise TimelineError(f"frame {frame}: outside the view {first}..{last}")
    if last == first:
        return 0
    # Integer round-half-up, so the result does not depend on float rounding.
    span = last - first
    return (2 * (frame - first) * (width - 1) + span) // (2 * span)


def render_static(
    anchors: Sequence[Anchor],
    n_frames: int,
    colors: Mapping[str, str],
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    cuts: Sequence[int] = (),
    view: View | None = None,
    ghosts: Sequence[tuple[int, str]] = (),
) -> np.ndarray:
    """Segments, anchor ticks, same-label flags, clip cuts and suggested anchors as uint8 RGB
    (height, width, 3) for the frames of ``view`` (None: the whole video); no cursor.

    ``colors`` maps a category code to '#rrggbb'; a label missing from it is drawn grey. ``cuts``
    are the first frames of the second and later clips of a joined video: a dashed white line
    over the full height, so a cut without an anchor is easy to see. ``ghosts`` are suggested
    anchors as (frame, kind): "add" a dotted magenta tick, "check" a magenta cap on the anchor.
    Marks outside the view are not drawn.
    """
    _check_geometry(n_frames, width, height)
    view = check_view(view, n_frames)
    ordered = sorted_anchors(anchors)
    for a in ordered:
        if not 0 <= a.frame < n_frames:
            raise TimelineError(f"anchor at frame {a.frame}: expected 0..{n_frames - 1}")
    strip = np.empty((height, width, 3), np.uint8)
    strip[:] = NO_LABEL_RGB
    shown = column_frames(n_frames, width, view)
    if ordered:
        starts = np.asarray([a.frame for a in ordered], np.int64)
        palette = np.asarray([hex_to_rgb(colors[a.label]) if a.label in colors else NO_LABEL_RGB for a in ordered], np.uint8)
        # The segment of each column's frame: the last anchor at or before it (-1: before the first).
        segment = np.searchsorted(starts, shown, side="right") - 1
        labelled = segment >= 0
        strip[:, labelled] = palette[segment[labelled]]
    flagged = set(repeated_labels(ordered))
    for a in ordered:
        if not in_view(a.frame, view):
            continue
        x = frame_column(a.frame, n_frames, width, view)
        strip[:, x] = TICK_RGB
        if a.frame in flagged:
            strip[height - FLAG_HEIGHT :, max(0, x - FLAG_HALF_WIDTH) : x + FLAG_HALF_WIDTH + 1] = FLAG_RGB
    for cut in cuts:
        if not 0 <= cut < n_frames:
            raise TimelineError(f"cut at frame {cut}: expected 0..{n_frames - 1}")
        if not in_view(cut, view):
            continue
        x = frame_column(cut, n_frames, width, view)
        strip[0::4, x] = CUT_RGB  # dashed: every other pair of rows
        strip[1::4, x] = CUT_RGB
    for frame, kind in ghosts:
        if not 0 <= frame < n_frames:
            raise TimelineError(f"suggested anchor at frame {frame}: expected 0..{n_frames - 1}")
        if kind not in ("add", "check"):
            raise TimelineError(f"suggested anchor kind {kind!r}: expected 'add' or 'check'")
        if not in_view(frame, view):
            continue
        x = frame_column(frame, n_frames, width, view)
        if kind == "add":
            strip[0::2, x] = GHOST_RGB  # dotted: every other row, so it never reads as an anchor
        else:
            strip[:GHOST_CAP_ROWS, max(0, x - FLAG_HALF_WIDTH) : x + FLAG_HALF_WIDTH + 1] = GHOST_RGB
    return strip


def draw_cursor(static: np.ndarray, frame: int, n_frames: int, view: View | None = None) -> np.ndarray:
    """A copy of ``static`` with the current-frame cursor at ``frame`` (no cursor when ``frame``
    lies outside ``view``)."""
    height, width = static.shape[:2]
    view = check_view(view, n_frames)
    if not in_view(frame, view):
        return static.copy()
    x = frame_column(frame, n_frames, width, view)
    out = static.copy()
    out[:, max(0, x - 1) : x + 2] = CURSOR_EDGE_RGB
    out[:, x] = CURSOR_CORE_RGB
    return out


@functools.lru_cache(maxsize=32)
def shared_static(anchors: tuple[Anchor, ...], n_frames: int, colors: tuple[tuple[str, str], ...], width: int,
                  height: int, cuts: tuple[int, ...], view: View, ghosts: tuple[tuple[int, str], ...]) -> np.ndarray:
    """``render_static`` computed once for all browsers showing the same anchors (read-only result)."""
    found = render_static(anchors, n_frames, dict(colors), width, height, cuts, view, ghosts)
    found.setflags(write=False)
    return found


@dataclass
class TimelineRenderer:
    """Renders the strip for a video, re-drawing the static layers only when anchors, colours, the
    view or the suggested anchors change."""

    n_frames: int
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    cuts: tuple[int, ...] = ()  # clip boundaries of a joined video
    _anchors: tuple[Anchor, ...] = field(default=(), init=False, repr=False)
    _colors: tuple[tuple[str, str], ...] = field(default=(), init=False, repr=False)
    _view: View | None = field(default=None, init=False, repr=False)
    _ghosts: tuple[tuple[int, str], ...] = field(default=(), init=False, repr=False)
    _static: np.ndarray | None = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    @property
    def view(self) -> View:
        """The frames the strip shows (first, last)."""
        return self._view if self._view is not None else whole_view(self.n_frames)

    def _replace(self, **changes: Any) -> bool:
        with self._lock:
            if all(getattr(self, f"_{name}") == value for name, value in changes.items()) and self._static is not None:
                return False
            for name, value in changes.items():
                setattr(self, f"_{name}", value)
            self._static = None
            return True

    def set_anchors(self, anchors: Sequence[Anchor], colors: Mapping[str, str]) -> bool:
        """Use these anchors and colours from now on; True when the static layers changed."""
        return self._replace(anchors=tuple(sorted_anchors(anchors)), colors=tuple(sorted(colors.items())))

    def set_view(self, view: View | None) -> bool:
        """Show the frames of ``view`` (None: the whole video); True when it changed."""
        return self._replace(view=check_view(view, self.n_frames))

    def set_ghosts(self, ghosts: Sequence[tuple[int, str]]) -> bool:
        """Mark these suggested anchors, (frame, "add" | "check"); True when they changed."""
        return self._replace(ghosts=tuple(sorted((int(f), str(k)) for f, k in ghosts)))

    def static(self) -> np.ndarray:
        """The strip without the cursor (read-only, shared by browsers that show the same)."""
        with self._lock:
            if self._static is None:
                self._static = shared_static(self._anchors, self.n_frames, self._colors, self.width, self.height,
                                             self.cuts, self.view, self._ghosts)
            return self._static

    def render(self, frame: int) -> np.ndarray:
        """The strip with the cursor at ``frame``."""
        static = self.static()
        return draw_cursor(static, frame, self.n_frames, self.view)


def stack_strips(reference: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Reference strip on top, a dark separator, the prediction strip below (same width)."""
    separator = np.empty((SEPARATOR_ROWS, reference.shape[1], 3), np.uint8)
    separator[:] = SEPARATOR_RGB
    return np.concatenate([reference, separator, lower], axis=0)
