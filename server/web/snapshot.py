"""What every browser shows about the video, read from the store in one go: a ``VideoSnapshot``."""

from __future__ import annotations

from dataclasses import dataclass

from annotator.core.anchors import Anchor
from annotator.core.categories import Category
from store import Store


@dataclass(frozen=True)
class VideoSnapshot:
    """The video's anchors, typical frames, categories and undo counts at one anchor revision."""

    revision: int
    anchors: tuple[Anchor, ...]
    typical_frames: dict[str, int]
    categories: tuple[Category, ...]
    undo_count: int
    redo_count: int
    seq: int = 0  # the app's publish counter: a browser never shows an older snapshot after a newer one

    @property
    def colors(self) -> dict[str, str]:
        """Category code -> '#rrggbb'."""
        return {c.code: c.color for c in self.categories}

    @property
    def codes(self) -> list[str]:
        """Category codes in the store's order (digit key i is codes[i - 1])."""
        return [c.code for c in self.categories]


def read_snapshot(store: Store, video_id: int, seq: int = 0) -> VideoSnapshot:
    """The video's anchors, typical frames, categories and undo counts, with the revision read first
    (a write landing in between only makes the next poll refresh once more)."""
    revision = store.anchor_revision(video_id)
    undo, redo = store.undo_counts(video_id)
    return VideoSnapshot(
        revision,
        tuple(store.anchors(video_id)),
        store.typical_frames(video_id),
        tuple(store.categories()),
        undo,
        redo,
        seq,
    )
