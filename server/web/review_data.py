"""Review state every browser shares: the review data of a (run, video, anchor revision) and the hub.

``ReviewData`` holds what the page needs of one run on one video: predictions, reference labels
from the current anchors, mismatch spans, scores, embeddings and profiles. Table I is computed by
``annotator.method.evaluation.evaluate`` from the stored verdicts, exactly as
``server.runs.pipeline.report`` does, so the page and ``scenemark report`` agree.

``ReviewHub`` (one per app) owns the job manager, a cache of review data, the job being watched
and the verdict writes; the panels (``review.py``) ask it and listen to it.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from annotator.core.anchors import Anchor, reference_labels
from annotator.core.errors import UserError
from annotator.method.ds import ds_histograms
from annotator.method.evaluation import VERDICT_FROM_CODE, TableOne, evaluate, mismatch_spans, table_one
from annotator.method.labelling import category_similarity_matrix
from annotator.method.review_queue import QueuedSpan, review_queue
from annotator.method.suggestions import (
    JUMP_WINDOW_SECONDS,
    NEAR_SECONDS,
    SUGGEST_MIN_SECONDS,
    Suggestion,
    change_score,
    driver_lag,
    suggest_anchors,
)
from store import Predictions, Run, Store, Verdict

from ..runs.jobs import JobManager, JobProgress
from ..runs.pipeline import (
    StoredProfiles,
    embeddings_path,
    load_profiles,
    profile_config_for,
    profiles_path,
    training_embeddings,
)
from .review_text import NO_RUN_OPTION, progress_text, run_option, video_option

if TYPE_CHECKING:
    from .app import AnnotatorApp
    from .review import ReviewPanel

log = logging.getLogger(__name__)

class ReviewError(UserError):
    """A review action that cannot be done (no model, no mismatch selected, nothing to clear)."""

# ----------------------------------------------------------------------------- review data


@dataclass(frozen=True, eq=False)
class ReviewData:
    """A run's labelling of one video, with reference labels from the video's anchors at ``revision``.

    ``codes`` are the run's codes followed by reference codes it never learned (as in
    ``pipeline.report``); ``pred`` indexes the first ``n_learned`` of them.
    """

    run: Run
    video_id: int
    revision: int
    codes: tuple[str, ...]
    n_learned: int
    pred: np.ndarray
    ref: np.ndarray
    divergences: np.ndarray
    anchor_frames: tuple[int, ...]
    spans: tuple[tuple[int, int], ...]
    s_tilde: np.ndarray
    z: np.ndarray | None  # this video's embeddings under the run (None when the file is gone)
    z_train: np.ndarray | None
    profiles: StoredProfiles | None
    confidence: np.ndarray | None = None  # per frame, the run's calibrated P(label right); None: not stored
    anchors: tuple[Anchor, ...] = ()  # the reference anchors at ``revision``
    # What depends on the labelling alone (not on the anchors), shared by every revision's ReviewData
    # of the same ReviewInputs: computed once per labelling.
    labelling_cache: dict = field(default_factory=dict, repr=False)

    def scores(self, verdicts: Mapping[tuple[int, int], str]) -> dict:
        """Everything ``evaluate`` reports, with these verdicts (span -> 'AG' | 'FN')."""
        return evaluate(self.pred, self.ref, len(self.codes), codes=list(self.codes),
                        verdicts=verdict_spans(verdicts), anchor_frames=list(self.anchor_frames))

    def table(self, verdicts: Mapping[tuple[int, int], str]) -> TableOne:
        """Table I with these verdicts."""
        return table_one(self.pred, self.ref, verdict_spans(verdicts))

    @property
    def queue(self) -> list[QueuedSpan]:
        """The review queue (``annotator.method.review_queue``): mismatch spans, then unsure ones,
        the likeliest wrong first; computed once per labelling and anchor revision."""
        found = self.__dict__.get("_queue")
        if found is None:
            found = review_queue(self.pred, self.ref, self.confidence)
            object.__setattr__(self, "_queue", found)  # a cache on a frozen record: the same inputs, the same queue
        return found


    def suggestions(self, window: int, min_frames: int, jump_window: int) -> list[Suggestion]:
        """The suggested anchors (``annotator.method.suggestions``: label changes with segments of
        ``min_frames``, and jumps when this video's embeddings are at hand) with ``window`` frames
        as "near"; computed once per labelling, anchor revision and setting (the jump score, which
        does not depend on the anchors, once per labelling: ``jump_score``)."""
        cache = self.__dict__.setdefault("_suggestions", {})
        key = (window, min_frames, jump_window)
        if key not in cache:
            z = self.embeddings_here
            cache[key] = suggest_anchors(self.pred, self.anchors, self.codes[: self.n_learned], window=window,
                                         min_frames=max(min_frames, 1), z=z, jump_window=jump_window,
                                         divergences=self.divergences,
                                         change=None if z is None else self.jump_score(jump_window))
        return cache[key]

    def driver_lag(self, window: int) -> tuple[float | None, int]:
        """``suggestions.driver_lag`` within ``window`` frames: (median frames or None, anchors
        measured); once per labelling, anchor revision and window."""
        cache = self.__dict__.setdefault("_lag", {})
        if window not in cache:
            cache[window] = driver_lag(self.pred, self.anchors, window)
        return cache[window]

    @property
    def embeddings_here(self) -> np.ndarray | None:
        """This video's embeddings under the run, when they are at hand and one per frame."""
        return self.z if self.z is not None and len(self.z) == len(self.pred) else None

    def jump_score(self, jump_window: int) -> np.ndarray | None:
        """``suggestions.change_score`` of this labelling (None without embeddings), once per
        labelling: an anchor edit makes a new ReviewData with the same ``labelling_cache``."""
        key = ("change_score", jump_window)
        if key not in self.labelling_cache:
            z = self.embeddings_here
            self.labelling_cache[key] = None if z is None else change_score(z, self.divergences, jump_window)
        return self.labelling_cache[key]


def verdict_spans(verdicts: Mapping[tuple[int, int], str]) -> list[tuple[int, int, int]]:
    """(start, end, code) spans for ``annotator.method.evaluation`` from span -> 'AG' | 'FN'."""
    return [(s, e, VERDICT_FROM_CODE[v]) for (s, e), v in sorted(verdicts.items())]


def build_review_data(
    predictions: Predictions, run: Run, anchors: Sequence[Anchor], n_frames: int, revision: int,
    z: np.ndarray | None, z_train: np.ndarray | None, profiles: StoredProfiles | None,
    labelling_cache: dict | None = None,
) -> ReviewData:
    """Reference labels, mismatch spans and S̃ of a stored labelling (pure: no store, no files);
    ``labelling_cache``: the labelling's (``ReviewInputs.labelling_cache``), else a new one."""
    learned = list(predictions.codes)
    unknown = sorted({a.label for a in anchors} - set(learned))
    codes = learned + unknown
    pred = np.asarray(predictions.label_index, np.int64)
    if len(pred) != n_frames:
        raise ReviewError(f"run {run.id} labelled {len(pred)} frames of video {predictions.video_id}: expected {n_frames}")
    ref = reference_labels(anchors, n_frames, codes)
    if z is not None and len(z) == n_frames:
        s_tilde = category_similarity_matrix(np.asarray(z, np.float32), ref, len(codes))
    else:
        s_tilde = np.full((len(codes), len(codes)), np.nan)
    return ReviewData(
        run, predictions.video_id, revision, tuple(codes), len(learned), pred, ref, np.asarray(predictions.divergences),
        tuple(a.frame for a in anchors), tuple(mismatch_spans(pred, ref)), s_tilde, z, z_train, profiles,
        predictions.confidence, tuple(anchors), {} if labelling_cache is None else labelling_cache,
    )


@dataclass(frozen=True, eq=False)
class ReviewInputs:
    """What review data needs besides the anchors: a run's predictions for a video and its files."""

    predictions: Predictions
    z: np.ndarray | None
    z_train: np.ndarray | None
    profiles: StoredProfiles | None
    labelling_cache: dict = field(default_factory=dict, repr=False)  # see ReviewData.labelling_cache


def load_review_inputs(store: Store, data, run: Run, video_id: int) -> ReviewInputs | None:
    """The run's predictions for a video and its embeddings and profiles (None: no predictions there)."""
    predictions = store.predictions(run.id, video_id)
    if predictions is None:
        return None
    z = z_train = profiles = None
    try:
        # Read whole (a few MB): torch wants writable arrays, and a DS query per frame reads all of z_train.
        z = np.load(embeddings_path(data, run.id, video_id))
        z_train = z if run.training_videos == (video_id,) else training_embeddings(data, run)
        profiles = load_profiles(profiles_path(data, run.id))
    except (OSError, ValueError, KeyError) as exc:  # a run folder removed by hand: labels still reviewable
        log.warning("run %d: embeddings or profiles unreadable (%s); no DS plot", run.id, exc)
        z = z_train = profiles = None
    return ReviewInputs(predictions, z, z_train, profiles)


def load_review_data(store: Store, data, run: Run, video_id: int, inputs: ReviewInputs | None = None) -> ReviewData | None:
    """The run's review data for a video from the store and run folder (None: no predictions there);
    ``inputs``: already loaded (they do not change with the anchors)."""
    revision = store.anchor_revision(video_id)
    if inputs is None:
        inputs = load_review_inputs(store, data, run, video_id)
    if inputs is None:
        return None
    video = store.get_video(video_id)
    return build_review_data(inputs.predictions, run, store.anchors(video_id), video.frame_count, revision, inputs.z,
                             inputs.z_train, inputs.profiles, inputs.labelling_cache)


def frame_ds(data: ReviewData, frame: int) -> np.ndarray | None:
    """DS of one frame against the run's training frames, (bins,) (None without embeddings)."""
    if data.z is None or data.z_train is None or data.profiles is None:
        return None
    query = np.ascontiguousarray(data.z[frame : frame + 1], np.float32)
    return ds_histograms(query, np.asarray(data.z_train, np.float32), bins=data.profiles.bins)[0]


# ----------------------------------------------------------------------------- the hub (one per app)


class Recent:
    """A small thread-safe map that forgets its oldest key past ``size``: results every page of a
    shared server would otherwise compute again. Two threads missing at once may both compute; the
    values are equal, and the later one is kept."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: dict[Any, Any] = {}
        self._lock = threading.Lock()

    def put(self, key: Any, value: Any) -> None:
        """Keep ``value`` under ``key`` (the newest)."""
        with self._lock:
            self._items.pop(key, None)
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.pop(next(iter(self._items)))

    def get_or_make(self, key: Any, make: Callable[[], Any]) -> Any:
        """The value kept under ``key``, else ``make()`` kept under it."""
        with self._lock:
            if key in self._items:
                return self._items[key]
        value = make()
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.pop(next(iter(self._items)))
        return value


@dataclass
class ReviewHub:
    """What every browser's review shares: the job manager, review data and the job being watched."""

    app: "AnnotatorApp"
    jobs: JobManager
    train_overrides: dict[str, Any] = field(default_factory=dict)  # TrainConfig overrides (tests: steps=2)
    progress: JobProgress | None = None  # the newest or last job on the app's video
    _watched_job: int | None = None
    # What every page would otherwise compute again on each fan-out, kept for the newest few keys.
    _inputs: Recent = field(default_factory=lambda: Recent(4), repr=False)
    _ds_cache: Recent = field(default_factory=lambda: Recent(256), repr=False)
    _strip_cache: Recent = field(default_factory=lambda: Recent(32), repr=False)  # a few views per page
    _scores_cache: Recent = field(default_factory=lambda: Recent(8), repr=False)
    _stale_cache: Recent = field(default_factory=lambda: Recent(1), repr=False)
    _data: dict[tuple[int, int, int], ReviewData] = field(default_factory=dict, repr=False)
    _verdicts: dict[tuple[int, int], dict[tuple[int, int], Verdict]] = field(default_factory=dict, repr=False)
    _dismissed: dict[tuple[int, int], set[tuple[int, str]]] = field(default_factory=dict, repr=False)
    _catalog: tuple[int, tuple[str, ...], tuple[str, ...]] | None = field(default=None, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    @property
    def store(self) -> Store:
        return self.app.store

    def panels(self) -> list["ReviewPanel"]:
        """The review panel of every open browser."""
        return [s.panels["review"] for s in list(self.app.sessions.values()) if "review" in s.panels]

    # ------------------------------------------------------------------ data

    def review_data(self, run: Run, video_id: int) -> ReviewData | None:
        """Cached review data of ``run`` on ``video_id`` at the video's current anchor revision."""
        key = (run.id, video_id, self.store.anchor_revision(video_id))
        with self._lock:
            if key not in self._data:
                # Older revisions of this pair are no longer shown anywhere.
                for old in [k for k in self._data if k[:2] == key[:2]]:
                    del self._data[old]
                loaded = load_review_data(self.store, self.app.data, run, video_id, self._review_inputs(run, video_id))
                if loaded is None:
                    return None  # not cached: a labelling job may store predictions any moment
                self._data[key] = loaded
            return self._data[key]

    def _review_inputs(self, run: Run, video_id: int) -> ReviewInputs | None:
        """The run's predictions and files for a video, read again only when they were rewritten: an
        anchor edit (a new revision) needs new reference labels, not a new read of every prediction."""
        stamp = self.store.prediction_stamp(run.id, video_id)
        if stamp is None:
            return None
        return self._inputs.get_or_make((run.id, video_id, stamp),
                                        lambda: load_review_inputs(self.store, self.app.data, run, video_id))

    def verdicts(self, run_id: int, video_id: int) -> dict[tuple[int, int], Verdict]:
        """The stored verdicts of a run on a video, span -> Verdict (cached until one changes)."""
        with self._lock:
            if (run_id, video_id) not in self._verdicts:
                self._verdicts[(run_id, video_id)] = {
                    (v.start_frame, v.end_frame): v for v in self.store.verdicts(run_id, video_id)
                }
            return self._verdicts[(run_id, video_id)]

    def set_verdict(self, run_id: int, video_id: int, span: tuple[int, int], verdict: str, note: str, author: str,
                    origin: "ReviewPanel | None" = None) -> Verdict:
        """Store a verdict by ``author`` (committed before this returns) and show it in every browser
        reviewing the run (in ``origin``, the page that tagged, before this returns)."""
        stored = self.store.set_verdict(run_id, video_id, span[0], span[1], verdict, note, author)
        self._verdicts_changed(run_id, video_id, origin)
        return stored

    def clear_verdict(self, run_id: int, video_id: int, span: tuple[int, int], origin: "ReviewPanel | None" = None) -> None:
        """Remove the verdict on a span; ReviewError when there is none."""
        if not self.store.clear_verdict(run_id, video_id, span[0], span[1]):
            raise ReviewError(f"mismatch {span[0]}–{span[1]} of run {run_id} has no verdict to clear")
        self._verdicts_changed(run_id, video_id, origin)

    def _verdicts_changed(self, run_id: int, video_id: int, origin: "ReviewPanel | None" = None) -> None:
        with self._lock:
            self._verdicts.pop((run_id, video_id), None)
        if origin is not None:
            origin.show_review()
        # With the app's fan-out: ten reviewers tagging at once redraw each page ten times a second
        # at most, not once per verdict each.
        self.app.later(self._refresh_reviews)

    def suggestion_window(self) -> int:
        """"Near" for suggested anchors: half a second of the app's video, in frames."""
        return max(1, int(round(NEAR_SECONDS * self.app.video.fps)))

    def suggestions(self, data: ReviewData) -> list[Suggestion]:
        """The run's suggested anchors on the video that nobody dismissed, in frame order."""
        dismissed = self.dismissed(data.run.id, data.video_id)
        fps = self.app.video.fps
        found = data.suggestions(self.suggestion_window(), int(round(SUGGEST_MIN_SECONDS * fps)),
                                 max(1, int(round(JUMP_WINDOW_SECONDS * fps))))
        return [s for s in found if (s.frame, s.kind) not in dismissed]

    def driver_lag(self, data: ReviewData) -> tuple[float | None, int]:
        """How late the driver marks changes against this run, within 1 s of the video."""
        return data.driver_lag(max(1, int(round(self.app.video.fps))))

    def dismissed(self, run_id: int, video_id: int) -> set[tuple[int, str]]:
        """The dismissed suggestions of a run on a video (cached until one is dismissed here)."""
        with self._lock:
            if (run_id, video_id) not in self._dismissed:
                self._dismissed[(run_id, video_id)] = self.store.dismissed_suggestions(run_id, video_id)
            return self._dismissed[(run_id, video_id)]

    def dismiss_suggestion(self, run_id: int, video_id: int, suggestion: Suggestion, author: str,
                           origin: "ReviewPanel | None" = None) -> None:
        """Remember the dismissal (committed before this returns); every page reviewing the run stops
        showing the suggestion (``origin`` before this returns)."""
        self.store.dismiss_suggestion(run_id, video_id, suggestion.frame, suggestion.kind, author)
        with self._lock:
            self._dismissed.pop((run_id, video_id), None)
        if origin is not None:
            origin.show_review()
        self.app.later(self._refresh_reviews)

    def frame_ds(self, data: ReviewData, frame: int) -> np.ndarray | None:
        """``frame_ds`` of a frame, computed once for every page showing it (it depends on the run and
        the frame only, not on the anchors)."""
        return self._ds_cache.get_or_make((data.run.id, data.video_id, frame), lambda: frame_ds(data, frame))

    def strip(self, data: ReviewData, verdicts: Mapping[tuple[int, int], str], colors: Mapping[str, str], width: int,
              height: int, view: tuple[int, int] | None = None) -> np.ndarray:
        """The prediction strip of the frames in ``view`` (None: all), drawn once for every page
        with the same review, size and view (read-only)."""
        from .review_text import prediction_strip

        def draw() -> np.ndarray:
            drawn = prediction_strip(data.pred, data.codes, colors, data.spans, verdicts, width, height, view)
            drawn.setflags(write=False)
            return drawn

        key = (data.run.id, data.video_id, data.revision, tuple(sorted(verdicts.items())), tuple(sorted(colors.items())),
               width, height, None if view is None else tuple(view))
        return self._strip_cache.get_or_make(key, draw)

    def staleness(self, run: Run, revision: int) -> int:
        """Anchor edits since ``run`` trained, at the video's ``revision``: read once per revision for
        every page, not by each page on each fan-out."""
        return self._stale_cache.get_or_make((run.id, revision), lambda: self.jobs.staleness(run.id))

    def scores_and_table(self, data: ReviewData, verdicts: Mapping[tuple[int, int], str]) -> tuple[dict, TableOne]:
        """``data.scores`` and ``data.table`` with these verdicts, computed once for every page."""
        key = (data.run.id, data.video_id, data.revision, tuple(sorted(verdicts.items())))
        return self._scores_cache.get_or_make(key, lambda: (data.scores(verdicts), data.table(verdicts)))

    def _refresh_reviews(self) -> None:
        """Every page reviewing a run on the app's video shows its current verdicts."""
        for panel in self.panels():
            if panel.run is not None:
                panel.show_review()

    # ------------------------------------------------------------------ runs

    def run_options(self) -> list[str]:
        """Run dropdown options for the app's video: finished runs, newest first (or the no-model placeholder)."""
        return list(self.catalog(reread=True)[1])

    def catalog(self, reread: bool = False) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(Video dropdown options, Run dropdown options) for the app's video, the same on every
        page: read from the store on each poll tick or when ``reread``, not by every page on every
        edit (under load that was ten pages re-reading the runs fifty times a second)."""
        video_id = self.app.video.id
        with self._lock:
            cached = self._catalog
        if cached is not None and cached[0] == video_id and not reread:
            return cached[1], cached[2]
        listed = self.store.list_videos()
        names = {v.id: v.name for v in listed}
        runs = tuple(run_option(r, video_id in self.store.predicted_videos(r.id), names.get(r.video_id, f"video {r.video_id}"))
                     for r in self.store.list_runs(status="done")) or (NO_RUN_OPTION,)
        videos = tuple(video_option(v) for v in listed)
        with self._lock:
            self._catalog = (video_id, videos, runs)
        return videos, runs

    def default_run(self) -> Run | None:
        """The run a page opens on: the newest finished run with labels for the app's video, else the
        newest finished run (the page then offers to label this video with it), else None."""
        video_id = self.app.video.id
        done = self.store.list_runs(status="done")
        return next((r for r in done if video_id in self.store.predicted_videos(r.id)), done[0] if done else None)

    # ------------------------------------------------------------------ jobs

    def start_training(self, preset: str, all_anchored: bool = False, rule: str | None = None, **overrides) -> Run:
        """Start a background training run on the app's video (with ``all_anchored``, on every video
        with anchors, the app's video first), labelling by ``rule`` (labelling.RULES; None: the
        preset's own), with the preset's config ``overrides`` over the app's ``train_overrides``;
        ReviewError while a job runs there."""
        video = self.app.video
        active = self.jobs.active_job(video.id)
        if active is not None:
            raise ReviewError(f"a job is already running on this video ({progress_text(active)}): wait for it or press Cancel")
        more = []
        if all_anchored:
            more = [v.id for v in self.store.list_videos() if v.id != video.id and self.store.anchors(v.id)]
        profile = None if rule is None else profile_config_for(preset, rule=rule)
        run = self.jobs.start(video.id, preset, profile=profile, more_videos=more, **{**self.train_overrides, **overrides})
        self._watch(self.jobs.progress(run.id))
        return run

    def label_video(self, run: Run | None) -> JobProgress:
        """Label the app's video with ``run`` in the background (the paper's part II)."""
        if run is None:
            raise ReviewError("no model to label this video with: train one first (or pick a run)")
        video = self.app.video
        active = self.jobs.active_job(video.id)
        if active is not None:
            raise ReviewError(f"a job is already running on this video ({progress_text(active)}): wait for it")
        progress = self.jobs.predict(run.id, video.id)
        self._watch(progress)
        return progress

    def cancel(self) -> JobProgress:
        """Cancel the job running on the app's video; ReviewError when none runs."""
        active = self.jobs.active_job(self.app.video.id)
        if active is None:
            raise ReviewError("no job is running on this video: nothing to cancel")
        progress = self.jobs.cancel_job(active.job_id)
        self._watch(progress)
        return progress

    def _watch(self, progress: JobProgress) -> None:
        with self._lock:
            self._watched_job = progress.job_id
            self.progress = progress
        for panel in self.panels():
            panel.show_progress(progress)

    def latest_progress(self) -> JobProgress | None:
        """The active job on the app's video, else its most recent job (the truth after a restart)."""
        active = self.jobs.active_job(self.app.video.id)
        if active is not None:
            return active
        jobs = self.store.list_jobs(self.app.video.id)
        return self.jobs.job_progress(jobs[0].id) if jobs else None

    def reset_for_video(self) -> None:
        """The app switched video: watch that video's jobs from now on."""
        with self._lock:
            self.progress = self.latest_progress()
            self._watched_job = self.progress.job_id if self.progress is not None and self.progress.active else None

    def tick(self) -> None:
        """One store poll: a changed catalog (a video ingested, a run made elsewhere) in every page;
        job progress; when the watched job finishes, pages switch to its run."""
        with self._lock:
            before = self._catalog
        after = self.catalog(reread=True)
        if before is not None and (before[1], before[2]) != after:
            for panel in self.panels():
                panel.refresh_runs()
        with self._lock:
            watched = self._watched_job
            active = self.jobs.active_job(self.app.video.id)
            if active is not None:
                current, finished = active, None
                self._watched_job = active.job_id
            elif watched is not None:
                current = finished = self.jobs.job_progress(watched)
                self._watched_job = None
            else:
                return
            changed = current != self.progress
            self.progress = current
        if changed:
            for panel in self.panels():
                panel.show_progress(current)
        if finished is not None:
            self._finished(finished)

    def _finished(self, progress: JobProgress) -> None:
        run = self.store.get_run(progress.run_id)
        self.catalog(reread=True)
        for panel in self.panels():
            panel.refresh_runs()
            if progress.status == "done":
                panel.session.set_review_run(run)
                panel.notify(f"run {run.id} finished", "its predictions are on the page", "green")
            else:
                panel.notify(f"run {run.id} {progress.status}", progress.error or "", "red" if progress.status == "failed" else "yellow")
