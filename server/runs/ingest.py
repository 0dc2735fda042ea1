"""Ingest: a video file or image folder becomes a stored video with a frame cache.

Wires ``annotator`` (decode, cache, file parsing) to ``store``. Every input file is parsed and
validated before the first database write, so a bad trajectory or anchor file leaves the store
as it was.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from annotator.core.errors import UserError
from annotator.formats.common import FormatImport
from annotator.formats.detection import read_format_file
from annotator.formats.scenemark import AnchorImport
from annotator.formats.trajectory import Trajectory, parse_trajectory_csv
from annotator.media.framecache import FrameCache, build_cache, open_cache
from annotator.media.joined import JoinedSource, count_clip_frames, is_join_manifest, open_joined
from annotator.media.video import open_source
from store import Store, Video

from .paths import DataDir

Progress = Callable[[int, int | None], None]

# annotator.formats.trajectory's source kinds -> the store's trajectory source word
_TRAJECTORY_SOURCE = {"xy": "xy", "latlon": "gps"}


class IngestError(UserError):
    """A file named for ingest that cannot be read, or a stored video whose frame cache is gone."""


class TrajectoryExistsError(IngestError):
    """The video already has an imported track, which wins over an estimate unless replaced."""


@dataclass(frozen=True)
class IngestResult:
    """What ``ingest`` did: the stored video, its cache, and what was imported with it."""

    video: Video
    cache: FrameCache
    cache_built: bool
    trajectory_points: int
    anchors_imported: int
    anchor_notes: tuple[str, ...] = ()  # what the anchor file's reader skipped (FormatImport.notes)


def open_any_source(path: Path, fps: float | None):
    """A video file, image folder, or join manifest (``*.join.json``: clips played one after another)."""
    return open_joined(path, fps=fps) if is_join_manifest(path) else open_source(path, fps=fps)


def cache_for_source(source, data: DataDir, progress: Progress | None) -> tuple[FrameCache, bool]:
    """The source's frame cache: reused when its fingerprint matches, else built by one decode."""
    existed = open_cache(data.cache, source.fingerprint) is not None
    return build_cache(source, data.cache, progress=progress), not existed


def load_or_build_cache(path: Path, data: DataDir, fps: float | None, progress: Progress | None) -> tuple[FrameCache, bool]:
    """The frame cache of ``path``: reused when its fingerprint matches, else built by one decode."""
    return cache_for_source(open_any_source(path, fps), data, progress)


def clip_rows(store: Store, source: JoinedSource, fingerprint: str, built: bool) -> list[tuple]:
    """(path, name, fingerprint, start, count) of each clip of a joined source.

    Learned during the decode that built the cache; for a reused cache taken from the store, or
    counted by a quick decode when the store has lost them.
    """
    if built and source.cuts:
        spans = source.cuts
    else:
        known = next((v for v in store.list_videos() if v.fingerprint == fingerprint), None)
        stored = store.clips(known.id) if known is not None else []
        if stored:
            return [(c.path, c.name, c.fingerprint, c.start_frame, c.frame_count) for c in stored]
        spans = count_clip_frames(source)
    return [(str(c.path), c.name, c.fingerprint, c.start_frame, c.frame_count) for c in spans]


def read_trajectory(path: Path, n_frames: int) -> Trajectory:
    """Parse a trajectory CSV for a video of ``n_frames`` frames (raises TrajectoryFileError, or
    IngestError with the OSError's message when the file cannot be read)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise IngestError(str(exc)) from exc
    return parse_trajectory_csv(data, source=str(path), n_frames=n_frames)


def read_anchor_file(
    path: Path, store: Store, n_frames: int, video_fingerprint: str | None, fps: float, fmt: str | None = None
) -> FormatImport:
    """Parse and validate an anchor file of any supported format for one video (raises AnchorFileError).

    ``fmt`` None detects the format: scenemark JSON or CSV, Label Studio, CVAT, VIA 3 (which
    needs ``fps``: its times are seconds) or [frame, label] pairs JSON.
    """
    return read_format_file(
        Path(path),
        n_frames=n_frames,
        fps=fps,
        known_categories=store.categories(),
        fmt=fmt,
        fingerprint=video_fingerprint,
    )


def import_anchors(store: Store, video: Video, imported: AnchorImport, author: str) -> int:
    """Make the video's anchors those of ``imported``: one transaction, one undo step."""
    store.replace_anchors(
        video.id, imported.anchors, imported.typical_frames, author, new_categories=imported.new_categories
    )
    return len(imported.anchors)


def ingest(
    store: Store,
    data: DataDir,
    path: str | Path,
    *,
    fps: float | None = None,
    trajectory: str | Path | None = None,
    anchors: str | Path | None = None,
    trajectory_source: str | None = None,
    author: str = "ingest",
    progress: Progress | None = None,
) -> IngestResult:
    """Decode ``path`` once into its frame cache, store the video, then its trajectory and anchors."""
    path = Path(path).resolve()
    source = open_any_source(path, fps)
    cache, built = cache_for_source(source, data, progress)
    clips = clip_rows(store, source, cache.fingerprint, built) if isinstance(source, JoinedSource) else None
    traj = read_trajectory(Path(trajectory), cache.n_frames) if trajectory else None
    read = read_anchor_file(Path(anchors), store, cache.n_frames, cache.fingerprint, cache.fps) if anchors else None
    imported = read.imported if read is not None else None

    video = store.add_video(
        str(path),
        source.name if clips is not None else path.name,
        cache.fingerprint,
        cache.fps,
        cache.n_frames,
        cache.width,
        cache.height,
        kind="images" if path.is_dir() else "file",
        cache_dir=str(cache.path),
    )
    if clips is not None:
        store.set_clips(video.id, clips)
    points = 0
    if traj is not None:
        points = store.set_trajectory(
            video.id, traj.frames, traj.xy[:, 0], traj.xy[:, 1], trajectory_source or _TRAJECTORY_SOURCE[traj.source_kind]
        )
    n_anchors = import_anchors(store, video, imported, author) if imported is not None else 0
    return IngestResult(video, cache, built, points, n_anchors, tuple(read.notes) if read is not None else ())


def estimate_trajectory_for(
    store: Store, data: DataDir, video: Video, *, step: int = 1, replace: bool = False, progress: Progress | None = None
) -> tuple[int, list[str]]:
    """Estimate the video's track by monocular visual odometry and store it with source 'vo'.

    The scale is unknown (units are camera heights, not metres). An imported track (GPS, x/y,
    synthetic) is kept unless ``replace``; an earlier estimate is simply replaced. Returns the
    stored point count and the estimator's notes.
    """
    from annotator.odometry.visual import estimate_trajectory

    existing = store.trajectory(video.id)
    if existing is not None and existing.source != "vo" and not replace:
        raise TrajectoryExistsError(
            f"video {video.id} ({video.name}) already has a {existing.source} trajectory, which wins over an "
            "estimate; pass --replace to overwrite it"
        )
    cache = open_cache(data.cache, video.fingerprint)
    if cache is None:
        raise IngestError(f"video {video.id} ({video.name}): its frame cache is missing; run: scenemark ingest {video.path}")
    result = estimate_trajectory(cache, cache.fps, step=step, progress=progress)
    frames = np.arange(result.n_frames)
    points = store.set_trajectory(video.id, frames, result.xy[:, 0], result.xy[:, 1], "vo")
    return points, list(result.notes)
