"""Training and review in the browser: the Train, Review and Current-frame panels of the annotator.

Two layers:

- Pure helpers (no viser): progress and staleness text, run options, the prediction strip under
  the reference strip (same column geometry as ``server.web.timeline``), mismatch navigation, Table I,
  confusion and S̃ as markdown, the current frame's DS plot data. Unit-tested on tiny inputs.
- ``ReviewHub`` (one per app: the job manager, a cache of review data per run/video/anchor
  revision and the job being watched) and ``ReviewPanel`` (one per browser: its handles and the
  run it reviews). ``install(app, jobs)`` wires them into ``AnnotatorApp``'s hooks: a panel
  builder, a snapshot listener (anchors changed: reference labels, spans and the stale message
  follow) and a tick listener (the app's store poll: job progress, and the switch to a new run
  when its job finishes).

Table I is computed by ``annotator.method.evaluation.evaluate`` from the stored verdicts, exactly as
``server.runs.pipeline.report`` does (reference labels from the video's current anchors; categories
the run never learned are appended as their own indices), so the page and ``scenemark report``
agree. Verdicts are written to the store before the page shows them.
"""

from __future__ import annotations

import logging
import math
import threading
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import viser

from annotator.core.anchors import Anchor, reference_labels
from annotator.core.categories import hex_to_rgb
from annotator.method.ds import ds_histograms
from annotator.method.evaluation import VERDICT_AG, VERDICT_FN, TableOne, evaluate, mismatch_spans, table_one
from annotator.method.labelling import category_similarity_matrix
from store import Predictions, Run, Store, Verdict

from ..runs.jobs import JobManager, JobProgress
from ..runs.pipeline import PRESETS, StoredProfiles, embeddings_path, load_profiles
from . import app as app_module
from .timeline import DEFAULT_HEIGHT, NO_LABEL_RGB, column_frames, frame_column

if TYPE_CHECKING:
    from .app import AnnotatorApp, ClientSession, VideoSnapshot

log = logging.getLogger(__name__)

NO_RUN_OPTION = "(no model yet)"
PICK_RUN_OPTION = "(choose a run)"
NO_SPAN_OPTION = "(no mismatches)"
NO_MODEL_TEXT = "No model yet: mark at least 3 anchors, then press **Train**."
# The Predictions as dropdown: what the driver reads -> the annotator.formats name.
PREDICTION_EXPORTS = {"CSV, one row a frame (with scores)": "csv", "Label Studio (TimelineLabels JSON)": "labelstudio",
                      "CVAT (tags JSON)": "cvat", "VIA 3 (temporal segments CSV)": "via"}
SEPARATOR_ROWS = 3
SEPARATOR_RGB = (30, 30, 30)
VERDICT_BAND_ROWS = 6  # bottom rows of the prediction strip mark mismatch spans
UNREVIEWED_RGB = (110, 110, 110)
AG_RGB = (255, 255, 255)
FN_RGB = (0, 0, 0)
VERDICT_CODES = {"AG": VERDICT_AG, "FN": VERDICT_FN}
# Hotkeys (listed in app.HELP_MARKDOWN): M / B next / previous mismatch, F / G tag FN / AG, C clear;
# none is used by the player, the anchors or the 3D camera.


class ReviewError(ValueError):
    """A review action that cannot be done (no model, no mismatch selected, nothing to clear)."""


# ----------------------------------------------------------------------------- pure helpers


def format_eta(seconds: float | None) -> str:
    """ETA as 'm:ss' ('?' when unknown): 65.2 -> '1:05'."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    whole = max(0, int(round(seconds)))
    return f"{whole // 60}:{whole % 60:02d}"


def progress_text(p: JobProgress) -> str:
    """One line for a job: stage, step/total, loss and ETA while training; frames while embedding."""
    what = f"run {p.run_id}" if p.kind == "train" else f"labelling video {p.video_id} with run {p.run_id}"
    if p.status == "queued":
        return f"{what}: queued (its worker is starting)"
    if p.status == "running":
        stage = p.stage or "starting"
        if stage == "training" and p.total:
            loss = "?" if p.loss is None else f"{p.loss:.4f}"
            return f"{what} · training · step {p.step}/{p.total} · loss {loss} · ETA {format_eta(p.eta_s)}"
        if p.frames_total:
            return f"{what} · {stage} · {p.frames_done}/{p.frames_total} frames"
        return f"{what} · {stage}"
    if p.status == "done":
        return f"{what}: done"
    if p.error:
        return f"{what}: {p.status}: {p.error}"
    return f"{what}: {p.status}"


def progress_percent(p: JobProgress) -> float:
    """The progress bar's value 0..100: training steps while training, frames while embedding."""
    if p.status == "done":
        return 100.0
    if p.stage not in (None, "training") and p.frames_total:
        return 100.0 * min(1.0, p.frames_done / p.frames_total)
    return 100.0 * p.fraction


def stale_text(edits: int, run_id: int) -> str:
    """'' when the run saw the current anchors, else 'Model is stale: N anchor edits since run R'."""
    if edits <= 0:
        return ""
    return f"**Model is stale:** {edits} anchor edit{'s' if edits != 1 else ''} since run {run_id}"


def run_option(run: Run, labelled_here: bool, trained_on: str) -> str:
    """The Run dropdown's text: 'run 7 · fast · trained on drive.mp4 · 03:41' (+ ' · not labelled here')."""
    finished = (run.finished_at or run.created_at or "")[11:16]
    text = f"run {run.id} · {run.preset} · trained on {trained_on}" + (f" · {finished}" if finished else "")
    return text if labelled_here else text + " · not labelled here"


def option_run_id(option: str) -> int | None:
    """The run id a Run dropdown option names (None for the no-model placeholder)."""
    head = option.split(" · ", 1)[0]
    return int(head[4:]) if head.startswith("run ") and head[4:].isdigit() else None


def span_option(index: int, count: int, span: tuple[int, int], verdict: str | None) -> str:
    """The mismatch dropdown's text: '3/41 · 120–140 · FN' (or 'unreviewed')."""
    return f"{index + 1}/{count} · {span[0]}–{span[1]} · {verdict or 'unreviewed'}"


def option_span_index(option: str) -> int | None:
    """The 0-based span index a mismatch option names (None for the placeholder)."""
    head = option.split("/", 1)[0]
    return int(head) - 1 if head.isdigit() else None


def next_span(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the first span starting after ``frame`` (None when there is none)."""
    return next((i for i, (s, _) in enumerate(spans) if s > frame), None)


def previous_span(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the last span ending before ``frame``, or else the last starting before it (None: none)."""
    before = [i for i, (s, _) in enumerate(spans) if s < frame]
    if not before:
        return None
    i = before[-1]
    # Inside span i (frame in (start, end]): "previous" is the span before it, as in a player.
    return i - 1 if spans[i][1] >= frame and i > 0 else i


def span_at(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the span containing ``frame`` (None outside every span)."""
    starts = np.asarray([s for s, _ in spans], np.int64)
    i = int(np.searchsorted(starts, frame, side="right")) - 1
    return i if i >= 0 and spans[i][0] <= frame <= spans[i][1] else None


def prediction_strip(
    pred: np.ndarray,
    codes: Sequence[str],
    colors: Mapping[str, str],
    spans: Sequence[tuple[int, int]],
    verdicts: Mapping[tuple[int, int], str],
    width: int,
    height: int = DEFAULT_HEIGHT,
) -> np.ndarray:
    """The predicted-label strip, uint8 RGB (height, width, 3), with the reference strip's geometry.

    Column ``c`` shows the prediction of frame ``column_frames(n, width)[c]``; the bottom
    VERDICT_BAND_ROWS rows mark each mismatch span from ``frame_column(start)`` to
    ``frame_column(end)``: grey unreviewed, white AG, black FN.
    """
    n = len(pred)
    palette = np.asarray([hex_to_rgb(colors[c]) if c in colors else NO_LABEL_RGB for c in codes], np.uint8)
    strip = np.empty((height, width, 3), np.uint8)
    strip[:] = palette[np.asarray(pred, np.int64)[column_frames(n, width)]]
    band = {None: UNREVIEWED_RGB, "AG": AG_RGB, "FN": FN_RGB}
    for span in spans:
        left, right = frame_column(span[0], n, width), frame_column(span[1], n, width)
        strip[height - VERDICT_BAND_ROWS :, left : right + 1] = band[verdicts.get(span)]
    return strip


def stack_strips(reference: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Reference strip on top, a dark separator, the prediction strip below (same width)."""
    separator = np.empty((SEPARATOR_ROWS, reference.shape[1], 3), np.uint8)
    separator[:] = SEPARATOR_RGB
    return np.concatenate([reference, separator, lower], axis=0)


def table_one_markdown(t: TableOne) -> str:
    """The paper's Table I for one video: frames and % of TP, AG, FN, unreviewed, and TP + AG."""

    def pct(x: float) -> str:
        return "–" if not math.isfinite(x) else f"{x:.1f} %"

    rows = [
        ("TP (prediction = reference)", t.tp, t.tp_pct),
        ("AG (arguable)", t.ag, t.ag_pct),
        ("FN (wrong)", t.fn, t.fn_pct),
        ("unreviewed mismatch", t.unreviewed, t.unreviewed_pct),
    ]
    lines = ["| Table I | frames | share |", "|---|---|---|"]
    lines += [f"| {name} | {count} | {pct(share)} |" for name, count, share in rows]
    lines.append(f"| **TP + AG** | {t.tp + t.ag} | {pct(t.positive_pct)} |")
    lines.append(f"\nOver {t.n_reference} frames with a reference label.")
    return "\n".join(lines)


def matrix_markdown(title: str, matrix: Sequence[Sequence[Any]], codes: Sequence[str], digits: int | None = None) -> str:
    """A square matrix as a markdown table with ``codes`` on both axes (None/NaN shown as '–')."""

    def cell(x: Any) -> str:
        if x is None or (isinstance(x, float) and not math.isfinite(x)):
            return "–"
        return f"{x:.{digits}f}" if digits is not None else str(x)

    lines = [f"| {title} | " + " | ".join(codes) + " |", "|---|" + "---|" * len(codes)]
    lines += [f"| **{code}** | " + " | ".join(cell(x) for x in row) + " |" for code, row in zip(codes, matrix)]
    return "\n".join(lines)


def scores_markdown(scores: dict, s_tilde: np.ndarray) -> str:
    """Strict accuracy, the confusion matrix (rows reference) and S̃ between categories."""
    codes = scores["categories"]
    accuracy = scores["strict_accuracy"]
    head = f"**Strict accuracy:** {'–' if accuracy is None else f'{100 * accuracy:.1f} %'}"
    confusion = matrix_markdown("ref \\ pred", scores["confusion"]["matrix"], codes)
    similarity = matrix_markdown("S̃", [[float(x) for x in row] for row in s_tilde], codes, digits=3)
    return f"{head}\n\n**Confusion** (frames; rows reference, columns predicted)\n\n{confusion}\n\n**S̃** (mean z·z between categories)\n\n{similarity}"


def ds_plot_data(ds: np.ndarray, profiles: np.ndarray) -> tuple[np.ndarray, ...]:
    """uplot data for the DS plot: bin centres in [-1, 1], the frame's DS, then each category's SCP."""
    bins = ds.shape[-1]
    centres = -1.0 + (np.arange(bins, dtype=np.float64) + 0.5) * (2.0 / bins)
    return (centres, np.asarray(ds, np.float64).reshape(bins), *(np.asarray(p, np.float64) for p in profiles))


def score_heading(rule: str, smooth_seconds: float) -> tuple[str, str]:
    """Column headings of the current frame's scores under a run's labelling rule."""
    what = ("SCP", "JS-D") if rule == "ds_scp" else ("centroid", "distance")
    return what if smooth_seconds <= 0 else (what[0], f"{what[1]}, mean over {smooth_seconds:g} s")


def frame_markdown(frame: int, codes: Sequence[str], names: Mapping[str, str], pred: int, ref: int,
                   divergences: np.ndarray, heading: tuple[str, str] = ("SCP", "JS-D")) -> str:
    """The current frame's predicted and reference label and its score for each category
    (JS-D to each SCP, or distance to each class centroid; lowest wins)."""
    ref_text = "none (before the first anchor)" if ref < 0 else f"{codes[ref]} {names.get(codes[ref], '')}"
    lines = [
        f"**Frame {frame}:** predicted **{codes[pred]}** {names.get(codes[pred], '')} · reference {ref_text}",
        "",
        f"| {heading[0]} | {heading[1]} |",
        "|---|---|",
    ]
    lines += [
        f"| {'**' + code + '**' if j == pred else code} | {divergences[j]:.4f} |" for j, code in enumerate(codes[: len(divergences)])
    ]
    return "\n".join(lines)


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

    def scores(self, verdicts: Mapping[tuple[int, int], str]) -> dict:
        """Everything ``evaluate`` reports, with these verdicts (span -> 'AG' | 'FN')."""
        return evaluate(self.pred, self.ref, len(self.codes), codes=list(self.codes),
                        verdicts=verdict_spans(verdicts), anchor_frames=list(self.anchor_frames))

    def table(self, verdicts: Mapping[tuple[int, int], str]) -> TableOne:
        """Table I with these verdicts."""
        return table_one(self.pred, self.ref, verdict_spans(verdicts))


def verdict_spans(verdicts: Mapping[tuple[int, int], str]) -> list[tuple[int, int, int]]:
    """(start, end, code) spans for ``annotator.method.evaluation`` from span -> 'AG' | 'FN'."""
    return [(s, e, VERDICT_CODES[v]) for (s, e), v in sorted(verdicts.items())]


def build_review_data(
    predictions: Predictions, run: Run, anchors: Sequence[Anchor], n_frames: int, revision: int,
    z: np.ndarray | None, z_train: np.ndarray | None, profiles: StoredProfiles | None,
) -> ReviewData:
    """Reference labels, mismatch spans and S̃ of a stored labelling (pure: no store, no files)."""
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
    )


def load_review_data(store: Store, data, run: Run, video_id: int) -> ReviewData | None:
    """The run's review data for a video from the store and run folder (None: no predictions there)."""
    revision = store.anchor_revision(video_id)
    predictions = store.predictions(run.id, video_id)
    if predictions is None:
        return None
    video = store.get_video(video_id)
    z = z_train = profiles = None
    try:
        # Read whole (a few MB): torch wants writable arrays, and a DS query per frame reads all of z_train.
        z = np.load(embeddings_path(data, run.id, video_id))
        z_train = z if run.video_id == video_id else np.load(embeddings_path(data, run.id, run.video_id))
        profiles = load_profiles(data.run_dir(run.id) / "profiles.npz")
    except (OSError, ValueError, KeyError) as exc:  # a run folder removed by hand: labels still reviewable
        log.warning("run %d: embeddings or profiles unreadable (%s); no DS plot", run.id, exc)
        z = z_train = profiles = None
    return build_review_data(predictions, run, store.anchors(video_id), video.frame_count, revision, z, z_train, profiles)


def frame_ds(data: ReviewData, frame: int) -> np.ndarray | None:
    """DS of one frame against the run's training frames, (bins,) (None without embeddings)."""
    if data.z is None or data.z_train is None or data.profiles is None:
        return None
    query = np.ascontiguousarray(data.z[frame : frame + 1], np.float32)
    return ds_histograms(query, np.asarray(data.z_train, np.float32), bins=data.profiles.bins)[0]


# ----------------------------------------------------------------------------- the hub (one per app)


@dataclass
class ReviewHub:
    """What every browser's review shares: the job manager, review data and the job being watched."""

    app: "AnnotatorApp"
    jobs: JobManager
    train_overrides: dict[str, Any] = field(default_factory=dict)  # TrainConfig overrides (tests: steps=2)
    progress: JobProgress | None = None  # the newest or last job on the app's video
    _watched_job: int | None = None
    _data: dict[tuple[int, int, int], ReviewData] = field(default_factory=dict, repr=False)
    _verdicts: dict[tuple[int, int], dict[tuple[int, int], Verdict]] = field(default_factory=dict, repr=False)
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
                loaded = load_review_data(self.store, self.app.data, run, video_id)
                if loaded is None:
                    return None  # not cached: a labelling job may store predictions any moment
                self._data[key] = loaded
            return self._data[key]

    def verdicts(self, run_id: int, video_id: int) -> dict[tuple[int, int], Verdict]:
        """The stored verdicts of a run on a video, span -> Verdict (cached until one changes)."""
        with self._lock:
            if (run_id, video_id) not in self._verdicts:
                self._verdicts[(run_id, video_id)] = {
                    (v.start_frame, v.end_frame): v for v in self.store.verdicts(run_id, video_id)
                }
            return self._verdicts[(run_id, video_id)]

    def set_verdict(self, run_id: int, video_id: int, span: tuple[int, int], verdict: str, note: str) -> Verdict:
        """Store a verdict (committed before this returns) and show it in every browser reviewing the run."""
        stored = self.store.set_verdict(run_id, video_id, span[0], span[1], verdict, note, self.app.author)
        self._verdicts_changed(run_id, video_id)
        return stored

    def clear_verdict(self, run_id: int, video_id: int, span: tuple[int, int]) -> None:
        """Remove the verdict on a span; ReviewError when there is none."""
        if not self.store.clear_verdict(run_id, video_id, span[0], span[1]):
            raise ReviewError(f"mismatch {span[0]}–{span[1]} of run {run_id} has no verdict to clear")
        self._verdicts_changed(run_id, video_id)

    def _verdicts_changed(self, run_id: int, video_id: int) -> None:
        with self._lock:
            self._verdicts.pop((run_id, video_id), None)
        for panel in self.panels():
            if panel.run is not None and panel.run.id == run_id and self.app.video.id == video_id:
                panel.show_review()

    # ------------------------------------------------------------------ runs

    def run_options(self) -> list[str]:
        """Run dropdown options for the app's video: finished runs, newest first (or the no-model placeholder)."""
        video_id = self.app.video.id
        names = {v.id: v.name for v in self.store.list_videos()}
        runs = self.store.list_runs(status="done")
        options = [run_option(r, video_id in self.store.predicted_videos(r.id), names.get(r.video_id, f"video {r.video_id}"))
                   for r in runs]
        return options or [NO_RUN_OPTION]

    def default_run(self) -> Run | None:
        """The run a page opens on: the newest finished run with labels for the app's video, else the
        newest finished run (the page then offers to label this video with it), else None."""
        video_id = self.app.video.id
        done = self.store.list_runs(status="done")
        return next((r for r in done if video_id in self.store.predicted_videos(r.id)), done[0] if done else None)

    # ------------------------------------------------------------------ jobs

    def start_training(self, preset: str) -> Run:
        """Start a background training run on the app's video; ReviewError while a job runs there."""
        video = self.app.video
        active = self.jobs.active_job(video.id)
        if active is not None:
            raise ReviewError(f"a job is already running on this video ({progress_text(active)}): wait for it or press Cancel")
        run = self.jobs.start(video.id, preset, **self.train_overrides)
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
        """One store poll: show job progress; when the watched job finishes, switch pages to its run."""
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
        for panel in self.panels():
            panel.refresh_runs()
            if progress.status == "done":
                panel.session.set_review_run(run)
                panel.notify(f"run {run.id} finished", "its predictions are on the page", "green")
            else:
                panel.notify(f"run {run.id} {progress.status}", progress.error or "", "red" if progress.status == "failed" else "yellow")

    def on_snapshot(self, snapshot: "VideoSnapshot") -> None:
        """Anchors changed: reference labels, mismatch spans and the stale message follow."""
        for panel in self.panels():
            panel.show_review()


# ----------------------------------------------------------------------------- one browser's panels


@dataclass
class ReviewPanel:
    """One browser's Train, Review and Current-frame panels and the review actions behind them."""

    hub: ReviewHub
    session: "ClientSession"
    handles: dict[str, Any] = field(default_factory=dict)
    data: ReviewData | None = None
    selected: int | None = None  # index into data.spans
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    @property
    def run(self) -> Run | None:
        """The run this browser reviews."""
        return self.session.review_run

    @property
    def video_id(self) -> int:
        return self.hub.app.video.id

    def build(self) -> "ReviewPanel":
        """Add the panels to the session's GUI (called inside ``ClientSession.build``)."""
        gui, s = self.session.gui, self.session
        with gui.add_folder("Train"):
            self.handles["preset"] = gui.add_dropdown("Preset", PRESETS, initial_value="fast")
            s._button("Train", lambda: self.train(self.handles["preset"].value), icon=viser.Icon.PLAYER_PLAY,
                      hint="train a new model on this video's anchors, in the background")
            s._button("Cancel training", self.cancel, icon=viser.Icon.PLAYER_STOP)
            self.handles["progress_text"] = gui.add_markdown("No training job yet.")
            self.handles["progress_bar"] = gui.add_progress_bar(0.0, animated=False)
            self.handles["loss"] = gui.add_uplot(
                (np.zeros(0), np.zeros(0)),
                ({"label": "step"}, {"label": "InfoNCE loss", "stroke": "#2563eb", "width": 2}),
                title="Training loss", scales={"x": {"time": False}}, aspect=2.0,
            )
            self.handles["stale"] = gui.add_markdown("")
            runs = gui.add_dropdown("Run", [NO_RUN_OPTION])
            runs.on_update(lambda _: None if self._echo() else s._attempt(lambda: self.choose_run(runs.value)))
            self.handles["run"] = runs
        # Review and the current frame sit under the player (left panel): the strip, the verdict
        # buttons and Table I in one view.
        player = s.handles.get("player_tab")
        if player is not None:
            with player:
                self._build_review_folders()
        else:
            self._build_review_folders()
        with gui.add_folder("Videos", expand_by_default=False):
            videos = gui.add_dropdown("Video", [self.video_option(v) for v in self.hub.store.list_videos()],
                                      initial_value=self.video_option(self.hub.app.video))
            videos.on_update(lambda _: None if self._echo() else s._attempt(lambda: self.switch_video(videos.value)))
            self.handles["video"] = videos
            s._button("Label this video with the run", self.label_video,
                      hint="run the selected model on this video (its anchors are only the reference, never training data)")
        self._build_hotkeys()
        s.run_listeners.append(lambda run: self.show_review())
        s.frame_listeners.append(self.show_frame)
        self.refresh_runs()
        if self.hub.progress is not None:
            self.show_progress(self.hub.progress)
        return self

    def _build_review_folders(self) -> None:
        gui, s = self.session.gui, self.session
        with gui.add_folder("Review"):
            self.handles["review_text"] = gui.add_markdown(NO_MODEL_TEXT)
            spans = gui.add_dropdown("Mismatch", [NO_SPAN_OPTION])
            spans.on_update(lambda _: None if self._echo() else s._attempt(lambda: self.choose_span(spans.value)))
            self.handles["span"] = spans
            nav = gui.add_button_group("Mismatches", ("Previous mismatch", "Next mismatch"))
            nav.on_click(lambda _: s._attempt(self.previous_mismatch if nav.value == "Previous mismatch" else self.next_mismatch))
            self.handles["span_nav"] = nav
            self.handles["note"] = gui.add_text("Verdict note", "")
            tag = gui.add_button_group("Verdict", ("FN", "AG", "Clear"))
            tag.on_click(lambda _: s._attempt(self.clear if tag.value == "Clear" else (lambda: self.tag(tag.value))))
            self.handles["verdict"] = tag
            self.handles["table_one"] = gui.add_markdown("")
            self.handles["scores"] = gui.add_markdown("")
            self.handles["predictions_format"] = gui.add_dropdown("Predictions as", tuple(PREDICTION_EXPORTS))
            s._button("Download predictions", lambda: self.download_predictions(), icon=viser.Icon.DOWNLOAD,
                      hint="the reviewed run's label of every frame of this video")
        with gui.add_folder("Current frame"):
            self.handles["frame_text"] = gui.add_markdown(NO_MODEL_TEXT)
            self.handles["ds_plot"] = gui.add_uplot(
                (np.zeros(0), np.zeros(0)), ({"label": "similarity"}, {"label": "DS"}),
                title="DS of this frame and each category's SCP", scales={"x": {"time": False}}, aspect=1.6,
            )

    def _build_hotkeys(self) -> None:
        keys = [
            ("Next mismatch", "M", self.next_mismatch),
            ("Previous mismatch", "B", self.previous_mismatch),
            ("Tag mismatch FN", "F", lambda: self.tag("FN")),
            ("Tag mismatch AG", "G", lambda: self.tag("AG")),
            ("Clear verdict", "C", self.clear),
        ]
        for label, key, action in keys:
            command = self.session.gui.add_command(label, hotkey=key)
            command.on_trigger(lambda _, action=action: self.session._attempt(action))
            self.session.commands[label] = command

    @staticmethod
    def video_option(video) -> str:
        """'2 · drive.mp4 · 5400 frames'."""
        return f"{video.id} · {video.name} · {video.frame_count} frames"

    @staticmethod
    def _echo() -> bool:
        """True while the app itself sets a handle's value (its callback is an echo, not the user)."""
        return app_module._is_echo()

    @staticmethod
    def _write() -> AbstractContextManager[None]:
        """Mark handle writes as the app's own (their callbacks then ignore them)."""
        return app_module._programmatic()

    def notify(self, title: str, body: str, color: str) -> None:
        """A notification in this browser (none in tests without one)."""
        if self.session.client is not None:
            self.session.client.add_notification(title, body, color=color, auto_close_seconds=8.0)

    # ------------------------------------------------------------------ training

    def train(self, preset: str) -> None:
        """Train button: a background run with ``preset`` on this video."""
        run = self.hub.start_training(preset)
        self.session._set_status(f"run {run.id} started ({preset}); the page switches to it when it is done")

    def cancel(self) -> None:
        """Cancel training: ask the worker to stop after its current step."""
        progress = self.hub.cancel()
        self.session._set_status(f"asked run {progress.run_id} to stop")

    def label_video(self) -> None:
        """Label the shown video with the run being reviewed (or the newest finished run)."""
        run = self.run or next(iter(self.hub.store.list_runs(status="done")), None)
        progress = self.hub.label_video(run)
        self.session._set_status(f"labelling video {progress.video_id} with run {progress.run_id}")

    def show_progress(self, p: JobProgress) -> None:
        """Progress text, bar and loss curve of a job."""
        history = p.loss_history
        steps = np.asarray([s for s, _ in history], np.float64)
        losses = np.asarray([l for _, l in history], np.float64)
        with self.session._lock, self._write():
            self.handles["progress_text"].content = progress_text(p)
            self.handles["progress_bar"].value = progress_percent(p)
            self.handles["progress_bar"].animated = p.active
            if p.kind == "train" and len(history):
                self.handles["loss"].data = (steps, losses)

    # ------------------------------------------------------------------ runs

    def refresh_runs(self) -> None:
        """Re-read the finished runs into the Run dropdown (keeping the reviewed one selected) and the
        ingested videos into the Video dropdown (one ingested from the CLI meanwhile shows up)."""
        videos = tuple(self.video_option(v) for v in self.hub.store.list_videos())
        with self.session._lock, self._write():
            if tuple(self.handles["video"].options) != videos:
                self.handles["video"].options = videos
                self.handles["video"].value = self.video_option(self.hub.app.video)
        options = self.hub.run_options()
        if options != [NO_RUN_OPTION] and not any(self.run is not None and option_run_id(o) == self.run.id for o in options):
            options = [PICK_RUN_OPTION, *options]  # the dropdown never shows a run that is not the reviewed one
        with self.session._lock, self._write():
            handle = self.handles["run"]
            if tuple(handle.options) != tuple(options):
                handle.options = options
            chosen = next((o for o in options if self.run is not None and option_run_id(o) == self.run.id), options[0])
            if handle.value != chosen:
                handle.value = chosen

    def choose_run(self, option: str) -> None:
        """Run dropdown: review that run."""
        run_id = option_run_id(option)
        if run_id is None:
            return
        self.session.set_review_run(self.hub.store.get_run(run_id))
        self.session._set_status(f"reviewing run {run_id}")

    def switch_video(self, option: str) -> None:
        """Video dropdown: show and annotate another ingested video in every browser."""
        video_id = int(option.split(" · ", 1)[0])
        if video_id != self.hub.app.video.id:
            self.hub.app.switch_video(video_id)

    # ------------------------------------------------------------------ review

    def show_review(self) -> None:
        """Re-read the review of the current run (after a run change, an anchor edit or a verdict)."""
        run, app = self.run, self.hub.app
        data = None if run is None else self.hub.review_data(run, app.video.id)
        self.data = data
        if data is None:
            message = NO_MODEL_TEXT if run is None else (
                f"Run {run.id} has no labels for this video yet: press **Label this video with the run** (under Videos)."
            )
            with self.session._lock, self._write():
                self.handles["review_text"].content = message
                self.handles["table_one"].content = ""
                self.handles["scores"].content = ""
                self.handles["frame_text"].content = message
                self.handles["span"].options = [NO_SPAN_OPTION]
                self.handles["stale"].content = ""
            self.session.set_lower_strip(None)
            self.refresh_runs()
            return
        verdicts = {span: v.verdict for span, v in self.hub.verdicts(run.id, app.video.id).items()}
        scores = data.scores(verdicts)
        table = data.table(verdicts)
        colors = self.session.snapshot.colors
        strip = prediction_strip(data.pred, data.codes, colors, data.spans, verdicts, self.session.timeline.width,
                                 self.session.timeline.height)
        stale = stale_text(self.hub.jobs.staleness(run.id), run.id) if run.video_id == app.video.id else (
            f"Run {run.id} was trained on another video; this video's anchors are only its reference."
        )
        count = len(data.spans)
        options = [span_option(i, count, span, verdicts.get(span)) for i, span in enumerate(data.spans)] or [NO_SPAN_OPTION]
        with self._lock:
            if self.selected is not None and self.selected >= count:
                self.selected = None
        with self.session._lock, self._write():
            self.handles["span"].options = options
            self.handles["span"].value = options[self.selected] if self.selected is not None else options[0]
            self.handles["table_one"].content = table_one_markdown(table)
            self.handles["scores"].content = scores_markdown(scores, data.s_tilde)
            self.handles["stale"].content = stale
            self.handles["review_text"].content = self._span_text(verdicts)
            if run.metrics and run.metrics.get("losses"):
                losses = np.asarray(run.metrics["losses"], np.float64)
                if self.hub.progress is None or not self.hub.progress.active:
                    self.handles["loss"].data = (np.arange(1, len(losses) + 1, dtype=np.float64), losses)
            self.handles["ds_plot"].series = (
                {"label": "similarity"}, {"label": "DS (this frame)", "stroke": "#111827", "width": 2},
                *({"label": f"SCP {c}", "stroke": colors.get(c, "#a0a0a0"), "width": 1} for c in data.codes[: data.n_learned]),
            )
        self.session.set_lower_strip(strip)
        self.refresh_runs()
        self.show_frame(self.session.frame)

    def _span_text(self, verdicts: Mapping[tuple[int, int], str]) -> str:
        data = self.data
        assert data is not None
        run = data.run
        head = f"Reviewing **run {run.id}** on this video: {len(data.spans)} mismatch span{'s' if len(data.spans) != 1 else ''}, {len(verdicts)} judged."
        if self.selected is None:
            return head + " Press M (or Next) to go to the first mismatch."
        s, e = data.spans[self.selected]
        ref = data.codes[data.ref[s]]
        predicted = ", ".join(dict.fromkeys(data.codes[i] for i in data.pred[s : e + 1]))
        verdict = self.hub.verdicts(run.id, self.video_id).get((s, e))
        judged = "unreviewed" if verdict is None else verdict.verdict + (f" ({verdict.note})" if verdict.note else "")
        return (f"{head}\n\nMismatch {self.selected + 1} of {len(data.spans)}: frames {s}–{e} ({e - s + 1} frames) · "
                f"reference {ref} · predicted {predicted} · **{judged}**")

    def _require_data(self) -> ReviewData:
        if self.data is None:
            raise ReviewError("no predictions on this video to review: train a model (or label this video with one) first")
        return self.data

    def _select(self, index: int, seek: bool = True) -> None:
        data = self._require_data()
        with self._lock:
            self.selected = index
        if seek:
            self.session.seek(data.spans[index][0])
        verdicts = {span: v.verdict for span, v in self.hub.verdicts(data.run.id, self.video_id).items()}
        option = span_option(index, len(data.spans), data.spans[index], verdicts.get(data.spans[index]))
        with self.session._lock, self._write():
            self.handles["span"].value = option
            self.handles["review_text"].content = self._span_text(verdicts)

    def next_mismatch(self) -> None:
        """Go to the first mismatch span after the current frame."""
        data = self._require_data()
        index = next_span(data.spans, self.session.frame)
        if index is None:
            raise ReviewError(f"no mismatch after frame {self.session.frame}")
        self._select(index)

    def previous_mismatch(self) -> None:
        """Go to the mismatch span before the current one (or before the current frame)."""
        data = self._require_data()
        index = previous_span(data.spans, self.session.frame)
        if index is None:
            raise ReviewError(f"no mismatch before frame {self.session.frame}")
        self._select(index)

    def choose_span(self, option: str) -> None:
        """Mismatch dropdown: go to that span."""
        index = option_span_index(option)
        if index is not None:
            self._select(index)

    def selected_span(self) -> tuple[int, int]:
        """The selected mismatch span (start, end); ReviewError when none is selected."""
        data = self._require_data()
        if self.selected is None:
            raise ReviewError("no mismatch selected: press M (Next mismatch) or choose one in the Mismatch list")
        return data.spans[self.selected]

    def tag(self, verdict: str) -> None:
        """Tag the selected mismatch FN or AG with the note typed in Verdict note (stored at once)."""
        span = self.selected_span()
        run = self._require_data().run
        stored = self.hub.set_verdict(run.id, self.video_id, span, verdict, self.handles["note"].value.strip())
        with self.session._lock, self._write():
            self.handles["note"].value = ""
        self.session._set_status(f"mismatch {span[0]}–{span[1]} of run {run.id} is {stored.verdict}")

    def download_predictions(self) -> None:
        """Send the reviewed run's per-frame labels of this video in the chosen format."""
        from annotator.formats.common import FILE_SUFFIX
        from annotator.formats.predictions import export_predictions
        from annotator.formats.scenemark import VideoInfo

        run = self._require_data().run
        app = self.session.app
        pred = app.store.predictions(run.id, self.video_id)
        if pred is None:
            raise ReviewError(f"run {run.id} has no predictions for this video: press Label this video first")
        fmt = PREDICTION_EXPORTS[self.handles["predictions_format"].value]
        video = app.store.get_video(self.video_id)
        text = export_predictions(
            fmt, frames=pred.frames, labels=list(pred.labels), codes=list(pred.codes), divergences=pred.divergences,
            video=VideoInfo(video.name, video.frame_count, video.fps, video.fingerprint),
            categories=app.store.categories(), run_id=run.id,
        )
        stem = video.name.rsplit(".", 1)[0]
        name = f"{stem}.run{run.id}.predictions{FILE_SUFFIX[fmt]}"
        self.session._deliver(name, text.encode("utf-8"))
        self.session._set_status(f"sent {name}")

    def clear(self) -> None:
        """Remove the selected mismatch's verdict."""
        span = self.selected_span()
        run = self._require_data().run
        self.hub.clear_verdict(run.id, self.video_id, span)
        self.session._set_status(f"cleared the verdict on mismatch {span[0]}–{span[1]} of run {run.id}")

    # ------------------------------------------------------------------ the current frame

    def show_frame(self, frame: int) -> None:
        """Predicted label, its score for each category and the DS plot of ``frame`` (a frame listener)."""
        data = self.data
        if data is None or not 0 <= frame < len(data.pred):
            return
        index = span_at(data.spans, frame)
        if index is not None and index != self.selected:
            self._select(index, seek=False)  # inside a mismatch: that is the one F/G/C act on
        names = {c.code: c.name for c in self.session.snapshot.categories}
        heading = score_heading(data.profiles.rule, data.profiles.smooth_seconds) if data.profiles is not None else ("SCP", "JS-D")
        text = frame_markdown(
            frame, data.codes, names, int(data.pred[frame]), int(data.ref[frame]), data.divergences[frame], heading
        )
        ds = frame_ds(data, frame)
        with self.session._lock, self._write():
            self.handles["frame_text"].content = text
            if ds is not None and data.profiles is not None:
                self.handles["ds_plot"].data = ds_plot_data(ds, data.profiles.profiles)


def install(app: "AnnotatorApp", jobs: JobManager, train_overrides: Mapping[str, Any] | None = None) -> ReviewHub:
    """Add training and review to an app: a panel per browser, anchor and job updates."""
    hub = ReviewHub(app, jobs, dict(train_overrides or {}))
    hub.reset_for_video()

    def build(session: "ClientSession") -> None:
        session.panels["review"] = ReviewPanel(hub, session).build()
        session.set_review_run(hub.default_run())

    app.panel_builders.append(build)
    app.listeners.append(hub.on_snapshot)
    app.tick_listeners.append(hub.tick)
    return hub
