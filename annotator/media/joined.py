"""Several clips as one project video, in a stated order, with the cuts between them kept.

A join manifest is a small JSON file listing the clips::

    {"format": "scenemark.join", "version": 1, "clips": ["drive_a.mp4", "drive_b.mp4"], "fps": null,
     "fingerprints": ["9f3c...", "01ab..."]}

Relative clip paths are resolved against the manifest's folder. ``fingerprints`` (written by
:func:`write_manifest`, optional in a hand-written file) pins each clip's content: a clip changed
on disk since is refused, so the manifest's own fingerprint identifies the joined frames. The joined video is the clips'
frames one after another (each clip decoded sequentially, never seeking); frame numbers run on
across clips, and ``cuts`` says where each clip starts, so a cut is recorded rather than hidden
(clips are separate drives: a cut is an unrelated scene). Rules, checked when the manifest opens:

- every clip must open (video file or image folder); the manifest's ``fps`` (or the first clip's
  rate) is the joined rate, and every video clip's own rate must agree within 0.5 %: mixing 25 and
  30 fps would make the time axis wrong;
- every clip is scaled to the first clip's frame size, so all must have its aspect ratio within 1 %.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .video import I420, DecodeStats, FrameFormat, FrameSource, Size, VideoError, fingerprint, open_source

JOIN_FORMAT = "scenemark.join"
JOIN_SUFFIX = ".join.json"
FPS_TOLERANCE = 0.005
ASPECT_TOLERANCE = 0.01


class JoinError(VideoError):
    """A join manifest that cannot be read, or clips that cannot be joined (names file and clip)."""


@dataclass(frozen=True)
class ClipSpan:
    """Where one clip lies in the joined video: frames [start_frame, start_frame + frame_count)."""

    index: int
    path: Path
    name: str
    fingerprint: str
    start_frame: int
    frame_count: int


def is_join_manifest(path: str | Path) -> bool:
    """True for a file named ``*.join.json`` (the manifest's required suffix)."""
    p = Path(path)
    return p.is_file() and p.name.endswith(JOIN_SUFFIX)


def write_manifest(path: str | Path, clips: Sequence[str | Path], fps: float | None = None) -> Path:
    """Write a join manifest listing ``clips`` in order (paths stored relative to it when possible)."""
    path = Path(path)
    if not path.name.endswith(JOIN_SUFFIX):
        raise JoinError(f"{path}: a join manifest's name must end with {JOIN_SUFFIX}")
    if len(clips) < 2:
        raise JoinError(f"{path}: expected at least two clips to join, got {len(clips)}")
    base = path.resolve().parent
    stored = []
    for clip in clips:
        absolute = Path(clip).resolve()
        try:
            stored.append(str(absolute.relative_to(base)))
        except ValueError:
            stored.append(str(absolute))
    prints = []
    for clip in clips:
        try:
            prints.append(fingerprint(clip))
        except VideoError as exc:
            raise JoinError(f"{path}: {exc}") from None
    doc = {"format": JOIN_FORMAT, "version": 1, "clips": stored, "fps": fps, "fingerprints": prints}
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


def read_manifest(path: str | Path) -> tuple[list[Path], float | None]:
    """The clip paths (resolved) and optional fps of a manifest, validated (see :func:`read_manifest_doc`)."""
    clips, fps, _ = read_manifest_doc(path)
    return clips, fps


def read_manifest_doc(path: str | Path) -> tuple[list[Path], float | None, list[str] | None]:
    """The clip paths (resolved), optional fps and optional clip fingerprints of a manifest."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise JoinError(f"{path}: not a readable join manifest ({exc}); expected JSON with format {JOIN_FORMAT!r}") from None
    if not isinstance(doc, dict) or doc.get("format") != JOIN_FORMAT or doc.get("version") != 1:
        raise JoinError(f"{path}: expected {{\"format\": \"{JOIN_FORMAT}\", \"version\": 1, \"clips\": [...]}}")
    clips = doc.get("clips")
    if not isinstance(clips, list) or len(clips) < 2 or not all(isinstance(c, str) and c for c in clips):
        raise JoinError(f"{path}: clips: expected a list of at least two clip paths")
    fps = doc.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0):
        raise JoinError(f"{path}: fps: expected a positive number or null, got {fps!r}")
    prints = doc.get("fingerprints")
    if prints is not None and (not isinstance(prints, list) or len(prints) != len(clips)
                               or not all(isinstance(p, str) for p in prints)):
        raise JoinError(f"{path}: fingerprints: expected one fingerprint string per clip ({len(clips)}) or none")
    base = path.resolve().parent
    return [(base / c).resolve() for c in clips], (float(fps) if fps is not None else None), prints


@dataclass
class JoinedSource:
    """Clips decoded one after another: the same interface as :class:`annotator.media.video.FrameSource`.

    ``cuts`` fills in as the clips are decoded (a clip's true length is learned by decoding it).
    """

    path: Path
    name: str
    clips: tuple[FrameSource, ...]
    fps: float
    fps_origin: str
    width: int
    height: int
    frame_count_hint: int | None
    fingerprint: str
    kind: str = "video"
    cuts: list[ClipSpan] = field(default_factory=list)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Full-size RGB frames, clip after clip."""
        for (frame,) in self.iter_resized([(self.width, self.height)]):
            yield frame

    def iter_resized(
        self, sizes: Sequence[Size], stats: DecodeStats | None = None, formats: Sequence[FrameFormat] | None = None
    ) -> Iterator[tuple[np.ndarray | I420, ...]]:
        """One tuple per frame at each size in ``sizes`` (as ``formats`` says, see
        ``FrameSource.iter_resized``), clip after clip; ``cuts`` records each clip."""
        stats = stats if stats is not None else DecodeStats()
        self.cuts = []
        start = 0
        offset = 0.0  # each clip's clock starts one frame after the previous clip's last frame
        for index, clip in enumerate(self.clips):
            clip_stats = DecodeStats()
            for item in clip.iter_resized(sizes, clip_stats, formats):
                stats.frames += 1
                stats.times.append(offset + clip_stats.times[-1])
                yield item
            if clip_stats.times:
                offset += clip_stats.times[-1] + 1.0 / self.fps
            stats.skipped_packets += clip_stats.skipped_packets
            self.cuts.append(ClipSpan(index, clip.path, clip.name, clip.fingerprint, start, clip_stats.frames))
            start += clip_stats.frames


def open_joined(path: str | Path, fps: float | None = None) -> JoinedSource:
    """Open a join manifest: every clip opened and checked against the rules in the module docstring."""
    path = Path(path)
    clip_paths, manifest_fps, prints = read_manifest_doc(path)
    sources = []
    for i, clip_path in enumerate(clip_paths):
        try:
            sources.append(open_source(clip_path, fps=fps if fps is not None else manifest_fps))
        except VideoError as exc:
            raise JoinError(f"{path}: clip {i + 1} of {len(clip_paths)}: {exc}") from None
        if prints is not None and sources[-1].fingerprint != prints[i]:
            raise JoinError(
                f"{path}: clip {i + 1} ({clip_path.name}) changed on disk since the manifest was written; "
                "expected the same file: run scenemark join again"
            )
    first = sources[0]
    rate = fps or manifest_fps or first.fps
    for i, s in enumerate(sources):
        if s.fps_origin == "container" and abs(s.fps - rate) > FPS_TOLERANCE * rate:
            raise JoinError(
                f"{path}: clip {i + 1} ({s.name}) runs at {s.fps:g} fps; expected {rate:g} fps like the others "
                "(re-encode it, or join clips of one frame rate)"
            )
        if abs(s.width / s.height - first.width / first.height) > ASPECT_TOLERANCE * first.width / first.height:
            raise JoinError(
                f"{path}: clip {i + 1} ({s.name}) is {s.width}x{s.height}; expected the first clip's aspect ratio "
                f"({first.width}x{first.height}): clips are scaled to the first clip's size, not stretched"
            )
    hints = [s.frame_count_hint for s in sources]
    return JoinedSource(
        path=path,
        name=path.name[: -len(JOIN_SUFFIX)] or path.name,
        clips=tuple(sources),
        fps=float(rate),
        fps_origin="given" if (fps or manifest_fps) else first.fps_origin,
        width=first.width,
        height=first.height,
        frame_count_hint=sum(hints) if all(h is not None for h in hints) else None,
        # The manifest pins the clips (their fingerprints are in it), so its own fingerprint names the
        # joined frames; the frame cache re-checks exactly this after decoding.
        fingerprint=fingerprint(path),
    )


def count_clip_frames(source: JoinedSource) -> list[ClipSpan]:
    """The clip spans, by decoding each clip at a tiny size (when a cache exists but the spans were lost)."""
    spans, start = [], 0
    for index, clip in enumerate(source.clips):
        stats = DecodeStats()
        for _ in clip.iter_resized([(16, 16)], stats):
            pass
        spans.append(ClipSpan(index, clip.path, clip.name, clip.fingerprint, start, stats.frames))
        start += stats.frames
    return spans
