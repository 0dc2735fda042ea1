"""Plain values the store returns: one dataclass per kind of row (no torch, no SQL)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from annotator.core.anchors import Anchor
from annotator.core.verdicts import VERDICT_CODES

VIDEO_KINDS = ("file", "images")
RUN_STATUSES = ("queued", "running", "done", "failed", "cancelled")
ACTIVE_RUN_STATUSES = ("queued", "running")
FINISHED_RUN_STATUSES = ("done", "failed", "cancelled")
# Allowed status changes of a run (and of a job); a status given equal to the current one is
# refused, so that two processes cannot both move one queued run to 'running'.
RUN_TRANSITIONS: dict[str, tuple[str, ...]] = {
    "queued": ("running", "failed", "cancelled"),
    "running": ("done", "failed", "cancelled"),
    "done": (),
    "failed": (),
    "cancelled": (),
}
VERDICTS = VERDICT_CODES  # paper Sec. IV-C: False Negative (wrong) / Arguable (reasonable) mismatch
SUGGESTION_KINDS = ("add", "check")  # a suggested anchor: one to add, or an anchor on no predicted change
EDIT_ACTIONS = ("add", "relabel", "move", "delete", "import")
HISTORY_TARGETS = ("anchor", "typical")


@dataclass(frozen=True)
class Video:
    """A video (or image sequence) known to the store."""

    id: int
    path: str
    name: str
    fingerprint: str
    fps: float
    frame_count: int
    width: int
    height: int
    kind: str  # 'file' | 'images'
    cache_dir: str | None
    created_at: str


@dataclass(frozen=True)
class StoredAnchor:
    """An anchor with its bookkeeping; ``author`` is who last added, moved or relabelled it."""

    video_id: int
    frame: int
    label: str
    author: str
    created_at: str
    updated_at: str


@dataclass(frozen=True)
class HistoryEntry:
    """One change to an anchor (``target='anchor'``) or a typical frame (``target='typical'``).

    ``before``/``after`` are (frame, label) or None (None before = added, None after = removed). For a
    typical frame the label is its category.
    """

    id: int
    group_id: int
    video_id: int
    action: str
    target: str
    frame_before: int | None
    label_before: str | None
    frame_after: int | None
    label_after: str | None
    author: str
    at: str
    undone: bool
    discarded: bool  # undone, then dropped from the redo stack by a new edit
    ref_group: int | None  # for 'undo'/'redo': the group reverted or re-applied

    @property
    def before(self) -> tuple[int, str] | None:
        return None if self.frame_before is None else (self.frame_before, self.label_before or "")

    @property
    def after(self) -> tuple[int, str] | None:
        return None if self.frame_after is None else (self.frame_after, self.label_after or "")


@dataclass(frozen=True)
class UndoStep:
    """What one undo or redo did: the group it reverted/re-applied and the changes it made."""

    action: str  # 'undo' | 'redo'
    group_id: int  # the history group this step wrote
    reverted_group: int
    reverted_action: str  # action of the reverted group, e.g. 'import'
    changes: tuple[HistoryEntry, ...]


@dataclass(frozen=True)
class Run:
    """A training run on one video or several (``training_videos``, ``video_id`` first); its
    predictions may cover other videos too."""

    id: int
    video_id: int
    preset: str
    config: dict[str, Any]
    status: str
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    checkpoint_path: str | None
    embeddings_path: str | None
    anchor_revision: int  # anchor_history id the run's anchors were read at
    metrics: dict[str, Any] | None
    training_videos: tuple[int, ...] = ()  # every video it trains on, in order (video_id first)

    def trains_on(self, video_id: int) -> bool:
        """Whether ``video_id`` is one of the run's training videos."""
        return int(video_id) in (self.training_videos or (self.video_id,))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Vehicle positions in metres for some frames of a video."""

    video_id: int
    frames: np.ndarray  # int64, ascending
    x: np.ndarray  # float64
    y: np.ndarray  # float64
    source: str


@dataclass(frozen=True)
class Clip:
    """One clip of a joined video: frames [start_frame, start_frame + frame_count) came from ``path``."""

    video_id: int
    position: int
    path: str
    name: str
    fingerprint: str
    start_frame: int
    frame_count: int


@dataclass(frozen=True, eq=False)
class Predictions:
    """A run's labels for the frames of one video; ``divergences[:, j]`` belongs to ``codes[j]``."""

    run_id: int
    video_id: int
    codes: tuple[str, ...]
    frames: np.ndarray  # int64, ascending
    labels: np.ndarray  # category codes, str
    label_index: np.ndarray = field(repr=False)  # int64 index into codes
    divergences: np.ndarray = field(repr=False)  # float64, (n, len(codes))
    confidence: np.ndarray | None = field(default=None, repr=False)  # float64 (n,) in [0, 1]; None when not stored


@dataclass(frozen=True)
class Verdict:
    """A driver's judgement of a mismatch span [start_frame, end_frame] of one run on one video."""

    run_id: int
    video_id: int
    start_frame: int
    end_frame: int
    verdict: str  # 'FN' | 'AG'
    note: str
    author: str
    created_at: str
    updated_at: str


@dataclass(frozen=True)
class TrainingSnapshot:
    """Anchors and typical frames of a video read in one transaction, with the revision they are at."""

    video: Video
    anchors: list[Anchor]  # sorted by frame
    typical_frames: dict[str, int]
    anchor_revision: int


JOB_KINDS = ("train", "predict")
ACTIVE_JOB_STATUSES = ACTIVE_RUN_STATUSES  # a job's status is its run's (store.jobs)


@dataclass(frozen=True)
class Job:
    """A background job: train run ``run_id`` (on ``video_id``) or label ``video_id`` with run ``run_id``.

    ``pid``/``host``/``process_start`` name the worker process (``process_start`` is its start time
    in clock ticks after boot, from /proc, so a reused pid is told apart). ``heartbeat_at`` is unix
    seconds. ``step``/``total``/``loss``/``eta_s`` are training progress; ``frames_done``/
    ``frames_total`` the current embedding pass. ``loss_history`` holds (step, loss) points, at most
    a few hundred (decimated), for a live curve.
    """

    id: int
    kind: str  # 'train' | 'predict'
    run_id: int
    video_id: int
    status: str
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    pid: int | None
    host: str | None
    process_start: int | None
    heartbeat_at: float
    cancel_requested: bool
    stage: str | None
    step: int
    total: int
    loss: float | None
    eta_s: float | None
    frames_done: int
    frames_total: int
    loss_history: tuple[tuple[int, float], ...] = field(repr=False)

    @property
    def active(self) -> bool:
        """Queued or running: the job holds its video."""
        return self.status in ACTIVE_JOB_STATUSES


@dataclass(frozen=True)
class User:
    """An annotator who may log in to a shared server; only a hash of their token is stored."""

    name: str
    created_at: str
    token_issued_at: str | None  # when the current token was made; None once revoked
    revoked_at: str | None

    @property
    def active(self) -> bool:
        """True while the user's token lets them log in."""
        return self.revoked_at is None
