"""The timeline strip under the player: an RGB array, pure numpy, exact pixel for pixel.

Geometry (one definition, shared with the slider so the strip lines up with it): the strip is
``width`` columns; column ``c`` shows frame ``c * (n - 1) // (width - 1)`` (floor), and frame
``k`` is drawn at column ``round(k * (width - 1) / (n - 1))`` (ticks, cursor). A slider over
0..n-1 puts its thumb at the same fraction ``k / (n - 1)`` of its track.

Layers, bottom to top: reference segments in their category's colour (grey before the first
anchor), a dark tick at every anchor, a white mark at the foot of an anchor whose label repeats
the previous anchor's (allowed but flagged), and the current-frame cursor (black with white
sides, visible on any colour). The static part (everything but the cursor) is cached by
``TimelineRenderer`` so a frame change costs one array copy.
"""

from __future__ import annotations

import functools

import threading
from dataclasses import dataclass, field
from typing import Mapping, Sequence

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


class TimelineError(ScenemarkError, ValueError):
    """A timeline size or frame that cannot be drawn."""


def _check_geometry(n_frames: int, width: int, height: int) -> None:
    if n_frames < 1:
        raise TimelineError(f"n_frames {n_frames}: expected a video of at least 1 frame")
    if width < 2 or height < FLAG_HEIGHT:
        raise TimelineError(f"timeline size {width}x{height}: expected width >= 2 and height >= {FLAG_HEIGHT}")


def column_frames(n_frames: int, width: int = DEFAULT_WIDTH) -> np.ndarray:
    """The frame each column shows: int64 (width,), ``c * (n - 1) // (width - 1)``."""
    _check_geometry(n_frames, width, DEFAULT_HEIGHT)
    return np.arange(width, dtype=np.int64) * (n_frames - 1) // (width - 1)


def frame_column(frame: int, n_frames: int, width: int = DEFAULT_WIDTH) -> int:
    """The column where frame ``frame`` is marked: ``round(frame * (width - 1) / (n - 1))``."""
    _check_geometry(n_frames, width, DEFAULT_HEIGHT)
    if not 0 <= frame < n_frames:
        raise TimelineError(f"frame {frame}: expected 0..{n_frames - 1}")
    if n_frames == 1:
        return 0
    # Integer round-half-up, so the result does not depend on float rounding.
    return (2 * frame * (width - 1) + (n_frames - 1)) // (2 * (n_frames - 1))


def render_static(
    anchors: Sequence[Anchor],
    n_frames: int,
    colors: Mapping[str, str],
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    cuts: Sequence[int] = (),
) -> np.ndarray:
    """Segments, anchor ticks, same-label flags and clip cuts as uint8 RGB (height, width, 3); no cursor.

    ``colors`` maps a category code to '#rrggbb'; a label missing from it is drawn grey. ``cuts``
    are the first frames of the second and later clips of a joined video: a dashed white line
    over the full height, so a cut without an anchor is easy to see.
    """
    _check_geometry(n_frames, width, height)
    ordered = sorted_anchors(anchors)
    for a in ordered:
        if not 0 <= a.frame < n_frames:
            raise TimelineError(f"anchor at frame {a.frame}: expected 0..{n_frames - 1}")
    strip = np.empty((height, width, 3), np.uint8)
    strip[:] = NO_LABEL_RGB
    shown = column_frames(n_frames, width)
    if ordered:
        starts = np.asarray([a.frame for a in ordered], np.int64)
        palette = np.asarray([hex_to_rgb(colors[a.label]) if a.label in colors else NO_LABEL_RGB for a in ordered], np.uint8)
        # The segment of each column's frame: the last anchor at or before it (-1: before the first).
        segment = np.searchsorted(starts, shown, side="right") - 1
        labelled = segment >= 0
        strip[:, labelled] = palette[segment[labelled]]
    flagged = set(repeated_labels(ordered))
    for a in ordered:
        x = frame_column(a.frame, n_frames, width)
        strip[:, x] = TICK_RGB
        if a.frame in flagged:
            strip[height - FLAG_HEIGHT :, max(0, x - FLAG_HALF_WIDTH) : x + FLAG_HALF_WIDTH + 1] = FLAG_RGB
    for cut in cuts:
        if not 0 <= cut < n_frames:
            raise TimelineError(f"cut at frame {cut}: expected 0..{n_frames - 1}")
        x = frame_column(cut, n_frames, width)
        strip[0::4, x] = CUT_RGB  # dashed: every other pair of rows
        strip[1::4, x] = CUT_RGB
    return strip


def draw_cursor(static: np.ndarray, frame: int, n_frames: int) -> np.ndarray:
    """A copy of ``static`` with the current-frame cursor at ``frame``."""
    height, width = static.shape[:2]
    x = frame_column(frame, n_frames, width)
    out = static.copy()
    out[:, max(0, x - 1) : x + 2] = CURSOR_EDGE_RGB
    out[:, x] = CURSOR_CORE_RGB
    return out


@functools.lru_cache(maxsize=8)
def shared_static(anchors: tuple[Anchor, ...], n_frames: int, colors: tuple[tuple[str, str], ...], width: int,
                  height: int, cuts: tuple[int, ...]) -> np.ndarray:
    """``render_static`` computed once for all browsers showing the same anchors (read-only result)."""
    found = render_static(anchors, n_frames, dict(colors), width, height, cuts)
    found.setflags(write=False)
    return found


@dataclass
class TimelineRenderer:
    """Renders the strip for a video, re-drawing the static layers only when anchors or colours change."""

    n_frames: int
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    cuts: tuple[int, ...] = ()  # clip boundaries of a joined video
    _key: tuple | None = field(default=None, init=False, repr=False)
    _static: np.ndarray | None = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def set_anchors(self, anchors: Sequence[Anchor], colors: Mapping[str, str]) -> bool:
        """Use these anchors and colours from now on; True when the static layers changed."""
        key = (tuple(sorted_anchors(anchors)), tuple(sorted(colors.items())))
        with self._lock:
            if key == self._key:
                return False
            static = shared_static(key[0], self.n_frames, key[1], self.width, self.height, self.cuts)
            self._key, self._static = key, static
            return True

    def render(self, frame: int) -> np.ndarray:
        """The strip with the cursor at ``frame`` (no anchors until ``set_anchors`` is called)."""
        with self._lock:
            if self._static is None:
                self._key = ((), ())
                self._static = render_static([], self.n_frames, {}, self.width, self.height, self.cuts)
            static = self._static
        return draw_cursor(static, frame, self.n_frames)


def stack_strips(reference: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Reference strip on top, a dark separator, the prediction strip below (same width)."""
    separator = np.empty((SEPARATOR_ROWS, reference.shape[1], 3), np.uint8)
    separator[:] = SEPARATOR_RGB
    return np.concatenate([reference, separator, lower], axis=0)
