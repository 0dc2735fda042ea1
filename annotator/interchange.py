"""Anchor-set files: scenemark JSON and CSV (``frame,label``).

Writers here; readers validate everything before anything is written (see ``parse_*``).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

from .anchors import Anchor, sorted_anchors
from .categories import Category

FORMAT_NAME = "scenemark.anchors"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class VideoInfo:
    """What an anchor file says about the video it belongs to."""

    name: str
    frames: int
    fps: float
    fingerprint: str | None = None


@dataclass
class AnchorSet:
    """A complete anchor file: the video, its categories, anchors and typical frames."""

    video: VideoInfo
    categories: list[Category]
    anchors: list[Anchor]
    typical_frames: dict[str, int] = field(default_factory=dict)


def anchor_set_to_dict(s: AnchorSet) -> dict:
    """The scenemark JSON document (frames 0-based, anchors sorted by frame)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "video": {
            "name": s.video.name,
            "frames": s.video.frames,
            "fps": s.video.fps,
            "fingerprint": s.video.fingerprint,
        },
        "categories": [{"code": c.code, "name": c.name, "color": c.color} for c in s.categories],
        "anchors": [{"frame": a.frame, "label": a.label} for a in sorted_anchors(s.anchors)],
        "typical_frames": dict(s.typical_frames),
    }


def anchor_set_to_json(s: AnchorSet) -> str:
    return json.dumps(anchor_set_to_dict(s), indent=2) + "\n"


def anchors_to_csv(anchors: Iterable[Anchor]) -> str:
    """CSV with header ``frame,label``, sorted by frame."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label"])
    for a in sorted_anchors(anchors):
        w.writerow([a.frame, a.label])
    return buf.getvalue()
