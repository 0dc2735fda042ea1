"""Contrastive sampling from anchors alone (paper Sec. III-C.1).

Each anchor k_i owns a *window* [k_i, k_i + delta]: by the neighbourhood-consistent assumption every
frame in it shares the anchor's scene attribute. A query q is drawn from one window, its positive q+
from the same window, and its n negatives from the windows of the two neighbouring anchors
(k_{i-1} and k_{i+1}; only the one that exists at either end). Labels are never used: anchors only
delimit windows, and successive anchors are assumed to differ in meaning.

A window is clipped to the video end and to the frame before the next anchor, so it never crosses
into another segment (a positive from the next segment would teach the opposite of the truth).

Several training videos (``video_windows``) are laid end to end: every window stays inside its own
video, and the neighbours that give a query its negatives are the neighbouring anchors *of the same
video*, as eq. (1) has them in one video. Beyond the paper, which trains on one drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..core.anchors import window_bounds
from ..core.errors import UserError

MIN_ANCHORS = 3  # with fewer there is no anchor with two neighbours and training collapses to one contrast
DEFAULT_WINDOW_SECONDS = 0.5  # delta = round(0.5 s x fps); see default_delta for why
# A driver marks a change 0.2-0.6 s late, so the last ~0.6 s before an anchor may show the next scene.
DEFAULT_GUARD_SECONDS = 0.6
DEFAULT_NEGATIVES = 16  # paper Sec. IV-B.1: "one positive and n=16 negative samples"


class SamplingError(UserError):
    """Anchors or sampling parameters that cannot produce a contrastive batch."""


@dataclass(frozen=True)
class Window:
    """Frames ``start``..``end`` inclusive around anchor number ``anchor_index`` (at frame ``start``)."""

    anchor_index: int
    start: int
    end: int
    video: int = 0  # which training video (0 for a run on one video)

    @property
    def length(self) -> int:
        return self.end - self.start + 1


@dataclass(frozen=True)
class WindowPlan:
    """The windows of all anchors (sorted by frame) and a note for every window that was clipped."""

    windows: list[Window]
    notes: list[str] = field(default_factory=list)

    @property
    def total_frames(self) -> int:
        """How many frames the windows hold together (they never overlap)."""
        return sum(w.length for w in self.windows)

    def neighbours(self, i: int) -> list[Window]:
        """The windows of anchor i's neighbouring anchors in its own video (one at either end)."""
        w = self.windows
        return [w[j] for j in (i - 1, i + 1) if 0 <= j < len(w) and w[j].video == w[i].video]

    def check_neighbours(self) -> None:
        """SamplingError naming the first anchor that is alone in its video: its window has no
        neighbouring window to draw the paper's negatives from."""
        for i, w in enumerate(self.windows):
            if not self.neighbours(i):
                raise SamplingError(f"training video {w.video + 1} has one anchor: its window has no "
                                    "neighbouring window to draw negatives from; mark another anchor there, or use "
                                    "category pairing")


def default_delta(fps: float, window_seconds: float = DEFAULT_WINDOW_SECONDS) -> int:
    """Window offset delta in frames: ``window_seconds * fps`` rounded half up, at least 1.

    Why 0.5 s (the paper only says "a small integer"): clipping stops a window at the next
    *anchor*, but a driver marks a change late (the MetaDrive driver 0.3-0.6 s after it), so the
    true next change can lie up to ~0.6 s before the next anchor. A window of 0.5 s stays inside
    its scene in every segment longer than about 1 s, and at 30 fps still offers 16 frames for
    positives. On the MetaDrive drive (10 fps, fast preset) delta = 5 / 10 / 20 frames gave
    same-vs-other-category similarity gaps of 0.44 / 0.22 / 0.46, inside the spread of two seeds
    at delta = 5 (0.44 vs 0.24): the data did not pick a delta, the argument above did.
    """
    if not np.isfinite(fps) or fps <= 0:
        raise SamplingError(f"fps must be a positive number, got {fps!r}")
    if not np.isfinite(window_seconds) or window_seconds <= 0:
        raise SamplingError(f"window_seconds must be a positive number, got {window_seconds!r}")
    return max(1, math.floor(window_seconds * fps + 0.5))


def _checked_anchor_frames(anchor_frames: Sequence[int], n_frames: int, minimum: int = MIN_ANCHORS) -> np.ndarray:
    frames = np.asarray(anchor_frames)
    if frames.ndim != 1 or (frames.size and not np.issubdtype(frames.dtype, np.integer)):
        raise SamplingError(f"anchor_frames must be a flat list of integer frame numbers, got {anchor_frames!r}")
    if frames.size < minimum:
        raise SamplingError(
            f"training needs at least {MIN_ANCHORS} anchors (negatives come from the neighbouring "
            f"anchors' windows), got {frames.size}"
        )
    frames = np.sort(frames.astype(np.int64))
    dup = frames[1:][frames[1:] == frames[:-1]]
    if dup.size:
        raise SamplingError(f"two anchors at frame {int(dup[0])}; anchor frames must be distinct")
    if frames[0] < 0 or frames[-1] >= n_frames:
        bad = int(frames[0] if frames[0] < 0 else frames[-1])
        raise SamplingError(f"anchor at frame {bad} is outside the video (0..{n_frames - 1})")
    return frames


def anchor_windows(anchor_frames: Sequence[int], n_frames: int, delta: int, guard: int = 0,
                   _minimum: int = MIN_ANCHORS) -> WindowPlan:
    """The window [k_i, k_i + delta] of every anchor, clipped to the next anchor and the video end.

    ``guard`` > 0 (beyond the paper) also leaves out the ``guard`` frames just before the next
    anchor: a driver marks a change late, so those frames may already show the next scene. A
    window always keeps at least its anchor frame. ``anchor_frames`` may be unsorted; windows come
    back sorted by frame. Raises SamplingError on fewer than 3 anchors, duplicates, anchors outside
    0..n_frames-1 or a negative delta or guard.
    """
    if int(n_frames) != n_frames or n_frames <= 0:
        raise SamplingError(f"n_frames must be a positive integer, got {n_frames!r}")
    if int(delta) != delta or delta < 0:
        raise SamplingError(f"delta must be an integer >= 0 (frames after the anchor), got {delta!r}")
    if int(guard) != guard or guard < 0:
        raise SamplingError(f"guard must be an integer >= 0 (frames before the next anchor), got {guard!r}")
    frames = _checked_anchor_frames(anchor_frames, int(n_frames), _minimum)
    windows: list[Window] = []
    notes: list[str] = []
    bounds = window_bounds(frames.tolist(), int(n_frames), int(delta))
    for i, (k, end) in enumerate(bounds):
        wanted = k + int(delta)
        next_anchor = int(frames[i + 1]) if i + 1 < len(frames) else None
        limit_by_anchor = next_anchor - 1 if next_anchor is not None else wanted
        if guard and next_anchor is not None and end > max(k, next_anchor - 1 - int(guard)):
            end = max(k, next_anchor - 1 - int(guard))
            limit_by_anchor = end
        if end < wanted:
            reason = (f"the next anchor at frame {next_anchor}" + (f" less a guard of {int(guard)}" if guard else "")
                      if end == limit_by_anchor
                      else f"the video end (last frame {int(n_frames) - 1})")
            notes.append(
                f"anchor {i} (frame {k}): window clipped to {k}..{end} "
                f"({end - k + 1} of {int(delta) + 1} frames) by {reason}"
            )
        windows.append(Window(i, k, end))
    return WindowPlan(windows, notes)


def video_windows(anchor_sets: Sequence[Sequence[int]], n_frames: Sequence[int], delta: int, guard: int = 0) -> WindowPlan:
    """``anchor_windows`` of several videos laid end to end: video v's frames are numbered from the
    sum of the earlier videos' ``n_frames``, each window stays inside its video and records which
    one (``Window.video``), and ``WindowPlan.neighbours`` never crosses from one video into the
    next. Each video needs one anchor at least, all of them MIN_ANCHORS together; notes name the
    video (1-based) of each clipped window."""
    if len(anchor_sets) != len(n_frames) or not anchor_sets:
        raise SamplingError(f"expected one anchor list per video, got {len(anchor_sets)} for {len(n_frames)} videos")
    total = sum(len(a) for a in anchor_sets)
    if total < MIN_ANCHORS:
        raise SamplingError(f"training needs at least {MIN_ANCHORS} anchors (negatives come from the neighbouring "
                            f"anchors' windows), got {total} in {len(anchor_sets)} videos")
    windows: list[Window] = []
    notes: list[str] = []
    offset = 0
    for v, (frames, n) in enumerate(zip(anchor_sets, n_frames)):
        if len(frames) == 0:
            raise SamplingError(f"training video {v + 1} has no anchors; each training video needs one at least")
        try:
            plan = anchor_windows(frames, n, delta, guard, _minimum=1)
        except SamplingError as exc:
            raise SamplingError(f"training video {v + 1}: {exc}") from None
        windows += [Window(len(windows) + w.anchor_index, offset + w.start, offset + w.end, v) for w in plan.windows]
        notes += [f"video {v + 1}: {note}" for note in plan.notes]
        offset += int(n)
    return WindowPlan(windows, notes)


def _draw_from_ranges(ranges: list[Window], count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` frames uniformly from the union of disjoint windows (with replacement only if too few)."""
    sizes = np.array([w.length for w in ranges], dtype=np.int64)
    total = int(sizes.sum())
    offsets = rng.choice(total, size=count, replace=total < count)
    # Map an offset into the concatenated windows back to a frame number.
    starts = np.array([w.start for w in ranges], dtype=np.int64)
    bounds = np.cumsum(sizes)
    which = np.searchsorted(bounds, offsets, side="right")
    return starts[which] + offsets - (bounds[which] - sizes[which])


def sample_from_plan(
    plan: WindowPlan, batch_queries: int, n_negatives: int, rng: np.random.Generator
) -> np.ndarray:
    """Like :func:`sample_batch` but from windows already computed (the training loop's hot path)."""
    if int(batch_queries) != batch_queries or batch_queries < 1:
        raise SamplingError(f"batch_queries must be an integer >= 1, got {batch_queries!r}")
    if int(n_negatives) != n_negatives or n_negatives < 1:
        raise SamplingError(f"n_negatives must be an integer >= 1, got {n_negatives!r}")
    windows = plan.windows
    n_anchors = len(windows)
    # Anchors uniformly (not frames): a clipped, short window is as important as a full one.
    # Distinct anchors within a batch when possible, for more contrast per step.
    chosen = rng.choice(n_anchors, size=int(batch_queries), replace=batch_queries > n_anchors)
    out = np.empty((int(batch_queries), 2 + int(n_negatives)), dtype=np.int64)
    for row, i in enumerate(chosen.tolist()):
        w = windows[i]
        q_off = int(rng.integers(w.length))
        if w.length > 1:
            p_off = int(rng.integers(w.length - 1))
            p_off += p_off >= q_off  # skip the query itself
        else:
            p_off = q_off
        neighbours = plan.neighbours(i)
        if not neighbours:
            plan.check_neighbours()  # names the lonely anchor's video
        out[row, 0] = w.start + q_off
        out[row, 1] = w.start + p_off
        out[row, 2:] = _draw_from_ranges(neighbours, int(n_negatives), rng)
    return out


def sample_batch(
    anchor_frames: Sequence[int],
    n_frames: int,
    delta: int,
    batch_queries: int,
    n_negatives: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Frame indices of one contrastive batch, shape (batch_queries, 2 + n_negatives), int64.

    Column 0 is the query q (in some anchor's window), column 1 its positive q+ (same window,
    q+ != q when the window holds more than one frame), the rest its negatives from the windows
    of the neighbouring anchors (drawn with replacement only when those hold fewer frames than
    ``n_negatives``). Deterministic for a given ``rng`` state.
    """
    return sample_from_plan(anchor_windows(anchor_frames, n_frames, delta), batch_queries, n_negatives, rng)


PAIRINGS = ("window", "category")


def _category_labels(plan: WindowPlan, window_labels: Sequence[int]) -> np.ndarray:
    """The windows' labels as an array, checked: one per window, at least two distinct."""
    labels = np.asarray(window_labels)
    if labels.shape != (len(plan.windows),):
        raise SamplingError(f"window_labels: expected one label per window ({len(plan.windows)}), got shape {labels.shape}")
    if np.unique(labels).size < 2:
        raise SamplingError("category pairing needs anchors of at least two labels (negatives have another label)")
    return labels


def _query_and_positive(windows: list[Window], labels: np.ndarray, i: int, rng: np.random.Generator) -> tuple[int, int]:
    """A uniform frame of window i, and one from the windows of the other anchors with its label
    (window i itself when the label has no other anchor)."""
    w = windows[i]
    q = w.start + int(rng.integers(w.length))
    same = [windows[j] for j in np.flatnonzero(labels == labels[i]).tolist() if j != i] or [w]
    return q, int(_draw_from_ranges(same, 1, rng)[0])


def sample_pairs_by_category(
    plan: WindowPlan, window_labels: Sequence[int], batch_pairs: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Beyond the paper: ``batch_pairs`` (query, positive) pairs for in-batch negatives.

    Each pair is drawn as in :func:`sample_by_category` (a uniform anchor, a uniform frame of its
    window; q+ from the window of another anchor with the same label), with no dedicated negatives:
    the loss (``annotator.method.model.batch_info_nce_loss``) takes every image of the batch with another
    label as a negative. Returns frame indices (B, 2) and each pair's label (B,).
    """
    if int(batch_pairs) != batch_pairs or batch_pairs < 2:
        raise SamplingError(f"batch_pairs must be an integer >= 2, got {batch_pairs!r}")
    labels = _category_labels(plan, window_labels)
    chosen = rng.choice(len(plan.windows), size=int(batch_pairs), replace=batch_pairs > len(plan.windows))
    out = np.array([_query_and_positive(plan.windows, labels, i, rng) for i in chosen.tolist()], dtype=np.int64)
    return out, labels[chosen]


def sample_by_category(
    plan: WindowPlan, window_labels: Sequence[int], batch_queries: int, n_negatives: int, rng: np.random.Generator
) -> np.ndarray:
    """Beyond the paper: pairs chosen by the anchors' *labels*, same layout as :func:`sample_from_plan`.

    The paper's rule (q+ from the query's own window, negatives from the neighbouring windows) can
    be solved by telling places apart: a window's frames were all shot within a few metres, its
    neighbours' elsewhere. Here the query is drawn as before (a uniform anchor, a uniform frame of
    its window), but q+ comes from the window of *another* anchor with the same label (the own
    window only when the label has no other anchor), and the n negatives from the windows of all
    anchors with a different label. A positive from another place in the drive leaves the category
    as the one thing the pair shares. The loss stays eq. (1). ``window_labels[i]`` is the label of
    ``plan.windows[i]``; at least two distinct labels are needed.
    """
    if int(batch_queries) != batch_queries or batch_queries < 1:
        raise SamplingError(f"batch_queries must be an integer >= 1, got {batch_queries!r}")
    if int(n_negatives) != n_negatives or n_negatives < 1:
        raise SamplingError(f"n_negatives must be an integer >= 1, got {n_negatives!r}")
    labels = _category_labels(plan, window_labels)
    windows = plan.windows
    chosen = rng.choice(len(windows), size=int(batch_queries), replace=batch_queries > len(windows))
    out = np.empty((int(batch_queries), 2 + int(n_negatives)), dtype=np.int64)
    for row, i in enumerate(chosen.tolist()):
        out[row, :2] = _query_and_positive(windows, labels, i, rng)
        other = [windows[j] for j in np.flatnonzero(labels != labels[i]).tolist()]
        out[row, 2:] = _draw_from_ranges(other, int(n_negatives), rng)
    return out
