"""Training and review in the browser: the Train, Review, Current-frame and Videos panels.

``ReviewPanel`` is one browser's panels and the review actions behind them; it talks to its session
only through the session's public interface, and to the shared ``ReviewHub`` (``review_data.py``).
What it shows is computed by the pure functions of ``review_text.py``. ``install(app, jobs)``
wires hub and panels into the app's hooks: a panel builder, a snapshot listener (anchors changed:
reference labels, spans and the stale message follow) and a tick listener (the app's store poll:
job progress, and the switch to a new run when its job finishes). Verdicts are written to the
store before the page shows them.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import viser

from annotator.method.labelling import RULES
from annotator.method.review_queue import QueuedSpan
from annotator.method.suggestions import Suggestion
from store import Run

from ..runs.jobs import JobManager, JobProgress
from ..runs.pipeline import PRESETS, TRANSFER_PRESET, choose_preset
from .gui import GuiProgressBarHandle, is_echo, set_content
from .review_data import ReviewData, ReviewError, ReviewHub
from .review_text import (
    NO_MODEL_TEXT,
    NO_RUN_OPTION,
    NO_SPAN_OPTION,
    PICK_RUN_OPTION,
    PREDICTION_EXPORTS,
    ds_plot_data,
    frame_markdown,
    next_span,
    option_run_id,
    option_span_index,
    previous_span,
    progress_percent,
    progress_text,
    score_heading,
    scores_markdown,
    span_at,
    span_option,
    stale_text,
    table_one_markdown,
    video_option,
)
from .session import ClientSession

if TYPE_CHECKING:
    from .app import AnnotatorApp

log = logging.getLogger(__name__)

# Hotkeys (listed in app.HELP_MARKDOWN): M / B next / previous mismatch, F / G tag FN / AG, C clear;
# none is used by the player, the anchors or the 3D camera.



# ----------------------------------------------------------------------------- one browser's panels

TRAIN_ON = ("this video", "all videos with anchors")  # the Train panel's "Train on" choices
PRESET_RULE = "the preset's own"
RULE_OPTIONS = (PRESET_RULE, *RULES)  # the Train folder's labelling rule: the preset's, or one of labelling.RULES
NO_QUEUE_OPTION = "(no spans to review)"
NO_FLIP_OPTION = "(no earlier run on this video)"
QUEUE_SHOWN = 50  # the doubt queue's dropdown lists this many spans; N walks them
NO_SUGGESTION_OPTION = "(no suggested anchors)"
SUGGESTION_ACTIONS = ("Accept", "Dismiss")


def suggestion_options(suggestions: list[Suggestion]) -> list[str]:
    """The Suggested-anchors dropdown: 'n · frame F · add CODE' or 'n · frame F · check the CODE anchor'."""
    return [f"{i + 1} · frame {s.frame} · " + (f"add {s.label}" if s.kind == "add" else f"check the {s.label} anchor")
            for i, s in enumerate(suggestions)]


def lag_text(lag_frames: float | None, matched: int, fps: float) -> str:
    """The driver's lag as the review says it (empty without one)."""
    if lag_frames is None:
        return ""
    return (f" The driver's lag: anchors lie a median {lag_frames / fps:+.2f} s from the run's nearest change "
            f"({matched} with one within 1 s).")


def queue_option_index(option: str) -> int | None:
    """The 0-based queue position a doubt-queue option names (None for the placeholder)."""
    head = option.split(" · ", 1)[0]
    return int(head) - 1 if head.isdigit() else None


QUEUE_ORDERS = ("likeliest wrong first", "frame order")  # the doubt queue's order toggle


def ordered_queue(data: ReviewData, order: str = QUEUE_ORDERS[0]) -> list[QueuedSpan]:
    """The queue's spans in doubt order (``review_queue``'s), or with "frame order" by first frame."""
    return list(data.queue) if order == QUEUE_ORDERS[0] else sorted(data.queue, key=lambda q: (q.start, q.end))


def queue_options(data: ReviewData, order: str = QUEUE_ORDERS[0]) -> list[str]:
    """The doubt queue's dropdown texts: 'n · start-end · kind · reference → predicted · doubt'."""
    def name(i: int) -> str:
        return data.codes[i] if i >= 0 else "-"
    return [f"{i + 1} · {q.start}-{q.end} · {q.kind} · {name(int(data.ref[q.start]))} → {name(int(data.pred[q.start]))} · "
            f"doubt {q.doubt:.2f}" for i, q in enumerate(ordered_queue(data, order)[:QUEUE_SHOWN])]


@dataclass(frozen=True)
class ReviewHandles:
    """The Train, Review, Current-frame and Videos widgets (buttons are in ``session.buttons``)."""

    preset: viser.GuiDropdownHandle
    rule: viser.GuiDropdownHandle
    lane_ahead: viser.GuiCheckboxHandle
    train_on: viser.GuiDropdownHandle
    progress_text: viser.GuiMarkdownHandle
    progress_bar: GuiProgressBarHandle
    loss: viser.GuiUplotHandle
    stale: viser.GuiMarkdownHandle
    run: viser.GuiDropdownHandle
    review_text: viser.GuiMarkdownHandle
    span: viser.GuiDropdownHandle
    queue: viser.GuiDropdownHandle
    queue_order: viser.GuiDropdownHandle
    flipped: viser.GuiDropdownHandle
    span_nav: viser.GuiButtonGroupHandle
    suggestion: viser.GuiDropdownHandle
    suggestion_actions: viser.GuiButtonGroupHandle
    note: viser.GuiTextHandle
    verdict: viser.GuiButtonGroupHandle
    table_one: viser.GuiMarkdownHandle
    scores: viser.GuiMarkdownHandle
    predictions_format: viser.GuiDropdownHandle
    frame_text: viser.GuiMarkdownHandle
    ds_plot: viser.GuiUplotHandle
    video: viser.GuiDropdownHandle


@dataclass
class ReviewPanel:
    """One browser's Train, Review and Current-frame panels and the review actions behind them."""

    hub: ReviewHub
    session: ClientSession
    handles: ReviewHandles | None = None
    data: ReviewData | None = None
    selected: int | None = None  # index into data.spans
    queued: int | None = None  # position in the ordered queue last gone to (V goes on from there)
    queue_order: str = QUEUE_ORDERS[0]
    suggestions: list[Suggestion] = field(default_factory=list)  # shown in the Suggested-anchors list
    suggested: Suggestion | None = None  # the one chosen (accept / dismiss act on it)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _frame_shown: tuple | None = field(default=None, repr=False)  # (data, frame, names) show_frame last drew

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
        h: dict[str, Any] = {}
        with gui.add_folder("Train"):
            choice = choose_preset()  # the machine's default, as `scenemark train` takes it
            h["preset"] = gui.add_dropdown("Preset", PRESETS, initial_value=choice.preset,
                                           hint=f"{choice.preset} is this machine's default: {choice.reason}")
            h["rule"] = gui.add_dropdown("Labelling rule", RULE_OPTIONS, initial_value=PRESET_RULE,
                                         hint="how frames are labelled from the model: the preset's own rule, the paper's "
                                              "DS/SCP JS-D, the nearest class centroid, or the centroids' cosines through a "
                                              "softmax fitted on the training frames (docs/method.md)")
            h["lane_ahead"] = gui.add_checkbox(
                "Lane ahead", initial_value=True, disabled=h["preset"].value != TRANSFER_PRESET,
                hint="transfer: a second look at the lane ahead, which finds more alerting traffic on new drives; "
                     "off, the frame alone, whose features take about 0.6 times as long to compute (docs/method.md, "
                     "section 8; the page computes both in the background while you anchor)")
            h["preset"].on_update(lambda _: self._preset_changed())
            h["train_on"] = gui.add_dropdown("Train on", TRAIN_ON, initial_value=TRAIN_ON[0],
                                             hint="this video's anchors, or one model from the anchors of every "
                                                  "video that has some")
            s.add_button("Train", lambda: self.train(h["preset"].value, h["train_on"].value == TRAIN_ON[1],
                                                     None if h["rule"].value == PRESET_RULE else h["rule"].value,
                                                     lane_ahead=h["lane_ahead"].value),
                         icon=viser.Icon.PLAYER_PLAY, hint="train a new model on the anchors, in the background")
            s.add_button("Cancel training", self.cancel, icon=viser.Icon.PLAYER_STOP)
            h["progress_text"] = gui.add_markdown("No training job yet.")
            h["progress_bar"] = gui.add_progress_bar(0.0, animated=False)
            h["loss"] = gui.add_uplot(
                (np.zeros(0), np.zeros(0)),
                ({"label": "step"}, {"label": "InfoNCE loss", "stroke": "#2563eb", "width": 2}),
                title="Training loss", scales={"x": {"time": False}}, aspect=2.0,
                visible=h["preset"].value != TRANSFER_PRESET,  # a transfer run trains no network: no curve to show
            )
            h["stale"] = gui.add_markdown("")
            runs = gui.add_dropdown("Run", [NO_RUN_OPTION])
            runs.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.choose_run(runs.value)))
            h["run"] = runs
        # Review and the current frame sit under the player (left panel): the strip, the verdict
        # buttons and Table I in one view.
        with s.player_tab:
            self._build_review_folders(h)
        with gui.add_folder("Videos", expand_by_default=False):
            videos = gui.add_dropdown("Video", self.hub.catalog(reread=True)[0],  # a new page reads it afresh
                                      initial_value=self.video_option(self.hub.app.video))
            videos.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.switch_video(videos.value)))
            h["video"] = videos
            s.add_button("Label this video with the run", self.label_video,
                      hint="run the selected model on this video (its anchors are only the reference, never training data)")
            s.add_button("Use the run's labels as anchors", self.pre_annotate, icon=viser.Icon.WAND,
                         hint="a video without anchors: an anchor at each segment the run predicted (shorter than 1 s "
                              "merged), one undo step; then correct them")
        self.handles = ReviewHandles(**h)
        self._build_hotkeys()
        s.run_listeners.append(lambda run: self._run_changed())
        # Anchors changed (with the next fan-out, in this browser too): reference labels, mismatch
        # spans and the stale message follow.
        s.derived_listeners.append(self.show_review)
        s.frame_listeners.append(self.show_frame)
        self.refresh_runs()
        if self.hub.progress is not None:
            self.show_progress(self.hub.progress)
        return self

    def _build_review_folders(self, h: dict[str, Any]) -> None:
        gui, s = self.session.gui, self.session
        with gui.add_folder("Review"):
            h["review_text"] = gui.add_markdown(NO_MODEL_TEXT)
            spans = gui.add_dropdown("Mismatch", [NO_SPAN_OPTION])
            spans.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.choose_span(spans.value)))
            h["span"] = spans
            queue = gui.add_dropdown("Doubt queue", [NO_QUEUE_OPTION],
                                     hint="mismatch spans, then spans the run is unsure of, the likeliest wrong first (V walks it)")
            queue.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.choose_queued(queue.value)))
            h["queue"] = queue
            order = gui.add_dropdown("Queue order", QUEUE_ORDERS, initial_value=QUEUE_ORDERS[0],
                                     hint="V walks the queue in this order: the likeliest wrong first, or as the drive runs")
            order.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.set_queue_order(order.value)))
            h["queue_order"] = order
            flipped = gui.add_dropdown("Flipped since", [NO_FLIP_OPTION],
                                       hint="frames whose label changed since the previous run on this video")
            flipped.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.choose_flipped(flipped.value)))
            h["flipped"] = flipped
            nav = gui.add_button_group("Mismatches", ("Previous mismatch", "Next mismatch"))
            nav.on_click(lambda _: s.attempt(self.previous_mismatch if nav.value == "Previous mismatch" else self.next_mismatch))
            h["span_nav"] = nav
            suggestion = gui.add_dropdown("Suggested anchors", [NO_SUGGESTION_OPTION],
                                          hint="magenta on the strip: a change the run sees with no anchor within 0.5 s "
                                               "(dotted), an anchor it sees no change at (cap); Shift+N walks them")
            suggestion.on_update(lambda _: None if is_echo() else s.attempt(lambda: self.choose_suggestion(suggestion.value)))
            h["suggestion"] = suggestion
            actions = gui.add_button_group("Suggestion", SUGGESTION_ACTIONS)
            actions.on_click(lambda _: s.attempt(self.accept_suggestion if actions.value == "Accept" else self.dismiss_suggestion))
            h["suggestion_actions"] = actions
            h["note"] = gui.add_text("Verdict note", "")
            tag = gui.add_button_group("Verdict", ("FN", "AG", "Clear"))
            tag.on_click(lambda _: s.attempt(self.clear if tag.value == "Clear" else (lambda: self.tag(tag.value))))
            h["verdict"] = tag
            h["table_one"] = gui.add_markdown("")
            h["scores"] = gui.add_markdown("")
            h["predictions_format"] = gui.add_dropdown("Predictions as", tuple(PREDICTION_EXPORTS))
            s.add_button("Download predictions", lambda: self.download_predictions(), icon=viser.Icon.DOWNLOAD,
                      hint="the reviewed run's label of every frame of this video")
        with gui.add_folder("Current frame"):
            h["frame_text"] = gui.add_markdown(NO_MODEL_TEXT)
            h["ds_plot"] = gui.add_uplot(
                (np.zeros(0), np.zeros(0)), ({"label": "similarity"}, {"label": "DS"}),
                title="DS of this frame and each category's SCP", scales={"x": {"time": False}}, aspect=1.6,
            )

    def _build_hotkeys(self) -> None:
        keys = [
            ("Next mismatch", "M", self.next_mismatch),
            ("Previous mismatch", "B", self.previous_mismatch),
            ("Next in the doubt queue", "V", self.next_queued),
            ("Tag mismatch FN", "F", lambda: self.tag("FN")),
            ("Tag mismatch AG", "G", lambda: self.tag("AG")),
            ("Clear verdict", "C", self.clear),
        ]
        for label, key, action in keys:
            self.session.add_hotkey(label, key, action)
        # Shift+N next to N (next anchor); Shift+Y "yes", Shift+X "no": no free plain letter is left.
        self.session.add_hotkey("Next suggested anchor", "N", self.next_suggestion, modifier="shift")
        self.session.add_hotkey("Accept suggested anchor", "Y", self.accept_suggestion, modifier="shift")
        self.session.add_hotkey("Dismiss suggested anchor", "X", self.dismiss_suggestion, modifier="shift")

    video_option = staticmethod(video_option)

    def notify(self, title: str, body: str, color: str) -> None:
        """A notification in this browser (none in tests without one)."""
        self.session.notify(title, body, color)

    # ------------------------------------------------------------------ training

    def _preset_changed(self) -> None:
        # Only the transfer preset looks at the lane ahead (the box stays set for when it comes
        # back), and only the others train a network whose loss the curve shows.
        transfer = self.handles.preset.value == TRANSFER_PRESET
        with self.session.writing():
            self.handles.lane_ahead.disabled = not transfer
            self.handles.loss.visible = not transfer

    def train(self, preset: str, all_anchored: bool = False, rule: str | None = None, lane_ahead: bool = True) -> None:
        """Train button: a background run with ``preset`` on this video, or with ``all_anchored`` on
        every video with anchors; ``rule`` (labelling.RULES) instead of the preset's own; a transfer
        run without ``lane_ahead`` looks at the frame alone (TransferConfig.ahead_weight 0)."""
        overrides = {"ahead_weight": 0.0} if preset == TRANSFER_PRESET and not lane_ahead else {}
        run = self.hub.start_training(preset, all_anchored=all_anchored, rule=rule, **overrides)
        how = preset if rule is None else f"{preset}, rule {rule}"
        how += ", frame alone" if overrides else ""
        on = "" if len(run.training_videos) == 1 else f" on {len(run.training_videos)} videos"
        self.session.set_status(f"run {run.id} started ({how}{on}); the page switches to it when it is done")

    def cancel(self) -> None:
        """Cancel training: ask the worker to stop after its current step."""
        progress = self.hub.cancel()
        self.session.set_status(f"asked run {progress.run_id} to stop")

    def label_video(self) -> None:
        """Label the shown video with the run being reviewed (or the newest finished run)."""
        run = self.run or next(iter(self.hub.store.list_runs(status="done")), None)
        progress = self.hub.label_video(run)
        self.session.set_status(f"labelling video {progress.video_id} with run {progress.run_id}")

    def pre_annotate(self) -> None:
        """Pre-annotate the shown video with the reviewed run's labels of it (one undo step)."""
        from ..runs.pipeline import anchors_from_run

        run = self.run
        if run is None:
            raise ReviewError("no run chosen: train one or pick one under Train")
        anchors = anchors_from_run(self.hub.store, run.id, self.video_id, author=self.session.author)
        self.session.commit(f"{len(anchors)} anchors from run {run.id}'s labels: correct them, then review against them")

    def show_progress(self, p: JobProgress) -> None:
        """Progress text, bar and loss curve of a job."""
        history = p.loss_history
        steps = np.asarray([s for s, _ in history], np.float64)
        losses = np.asarray([l for _, l in history], np.float64)
        with self.session.writing():
            self.handles.progress_text.content = progress_text(p)
            self.handles.progress_bar.value = progress_percent(p)
            self.handles.progress_bar.animated = p.active
            if p.kind == "train" and len(history):
                self.handles.loss.data = (steps, losses)

    # ------------------------------------------------------------------ runs

    def _run_changed(self) -> None:
        self.show_review()
        self.refresh_runs()  # the dropdown shows the reviewed run
        self.show_flipped()

    def show_flipped(self) -> None:
        """The spans whose label changed since the previous finished run that labelled this video
        (a retrain's changes, to review first): computed when the reviewed run changes."""
        from ..runs.pipeline import flipped_spans

        run, store = self.run, self.hub.store
        options = [NO_FLIP_OPTION]
        if run is not None and store.predictions(run.id, self.video_id) is not None:
            earlier = [r for r in store.list_runs(status="done")
                       if r.id < run.id and self.video_id in store.predicted_videos(r.id)]
            if earlier:
                previous = max(earlier, key=lambda r: r.id)
                spans = flipped_spans(store, run.id, previous.id, self.video_id)
                options = [f"{i + 1} · {s}-{e} · since run {previous.id}" for i, (s, e) in enumerate(spans)] or [
                    f"(nothing flipped since run {previous.id})"]
        with self.session.writing():
            self.handles.flipped.options = options

    def choose_flipped(self, option: str) -> None:
        """Flipped-since dropdown: go to the span's first frame."""
        head, _, rest = option.partition(" · ")
        if head.isdigit():
            self.session.seek(int(rest.split("-", 1)[0]))

    def refresh_runs(self) -> None:
        """Show the finished runs in the Run dropdown (keeping the reviewed one selected) and the
        ingested videos in the Video dropdown, from the hub's catalog (re-read on every store poll,
        so a video ingested or a run made from the CLI shows up within a poll)."""
        videos, options = self.hub.catalog()
        with self.session.writing():
            if tuple(self.handles.video.options) != videos:
                self.handles.video.options = videos
                self.handles.video.value = self.video_option(self.hub.app.video)
        options = list(options)
        if options != [NO_RUN_OPTION] and not any(self.run is not None and option_run_id(o) == self.run.id for o in options):
            options = [PICK_RUN_OPTION, *options]  # the dropdown never shows a run that is not the reviewed one
        with self.session.writing():
            handle = self.handles.run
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
        self.session.set_status(f"reviewing run {run_id}")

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
            with self.session.writing():
                self.handles.review_text.content = message
                self.handles.table_one.content = ""
                self.handles.scores.content = ""
                self.handles.frame_text.content = message
                self.handles.span.options = [NO_SPAN_OPTION]
                self.handles.queue.options = [NO_QUEUE_OPTION]
                self.handles.suggestion.options = [NO_SUGGESTION_OPTION]
                self.handles.stale.content = ""
            self._show_suggestions([])
            self.session.set_lower_strip(None)
            return
        verdicts = {span: v.verdict for span, v in self.hub.verdicts(run.id, app.video.id).items()}
        scores, table = self.hub.scores_and_table(data, verdicts)
        colors = self.session.snapshot.colors
        width, height = self.session.timeline.width, self.session.timeline.height
        strip = lambda view: self.hub.strip(data, verdicts, colors, width, height, view)  # noqa: E731 (redrawn per zoom)
        stale = stale_text(self.hub.staleness(run, data.revision), run.id) if run.trains_on(app.video.id) else (
            f"Run {run.id} was trained on another video; this video's anchors are only its reference."
        )
        count = len(data.spans)
        options = [span_option(i, count, span, verdicts.get(span)) for i, span in enumerate(data.spans)] or [NO_SPAN_OPTION]
        queued = queue_options(data, self.queue_order) or [NO_QUEUE_OPTION]
        with self._lock:
            if self.selected is not None and self.selected >= count:
                self.selected = None
        with self.session.writing():
            # Only what changed is sent: a fan-out after every edit would re-send it all to every page.
            if tuple(self.handles.span.options) != tuple(options):
                self.handles.span.options = options
            if tuple(self.handles.queue.options) != tuple(queued):
                self.handles.queue.options = queued
            value = options[self.selected] if self.selected is not None else options[0]
            if self.handles.span.value != value:
                self.handles.span.value = value
            set_content(self.handles.table_one, table_one_markdown(table))
            set_content(self.handles.scores, scores_markdown(scores, data.s_tilde))
            set_content(self.handles.stale, stale)
            set_content(self.handles.review_text, self._span_text(verdicts))
            if run.metrics and run.metrics.get("losses"):
                losses = np.asarray(run.metrics["losses"], np.float64)
                if self.hub.progress is None or not self.hub.progress.active:
                    self.handles.loss.data = (np.arange(1, len(losses) + 1, dtype=np.float64), losses)
            self.handles.ds_plot.series = (
                {"label": "similarity"}, {"label": "DS (this frame)", "stroke": "#111827", "width": 2},
                *({"label": f"SCP {c}", "stroke": colors.get(c, "#a0a0a0"), "width": 1} for c in data.codes[: data.n_learned]),
            )
        self.session.set_lower_strip(strip)
        self._show_suggestions(self.hub.suggestions(data))
        self.show_frame(self.session.frame)

    # ------------------------------------------------------------------ suggested anchors

    def _show_suggestions(self, suggestions: list[Suggestion]) -> None:
        with self._lock:
            self.suggestions = suggestions
            if self.suggested not in suggestions:
                self.suggested = None
            chosen = self.suggested
        options = suggestion_options(suggestions) or [NO_SUGGESTION_OPTION]
        with self.session.writing():
            if tuple(self.handles.suggestion.options) != tuple(options):
                self.handles.suggestion.options = options
            value = options[suggestions.index(chosen)] if chosen is not None else options[0]
            if self.handles.suggestion.value != value:
                self.handles.suggestion.value = value
        self.session.set_ghosts([(s.frame, s.kind) for s in suggestions])

    def _choose(self, suggestion: Suggestion) -> None:
        with self._lock:
            self.suggested = suggestion
            index = self.suggestions.index(suggestion)
        with self.session.writing():
            self.handles.suggestion.value = suggestion_options(self.suggestions)[index]
        self.session.seek(suggestion.frame)
        what = f"add {suggestion.label} here" if suggestion.kind == "add" else \
            f"the {suggestion.label} anchor here is on no change the run sees"
        self.session.set_status(f"suggested anchor {index + 1} of {len(self.suggestions)} (frame {suggestion.frame}): "
                                f"{what}; Shift+Y accepts, Shift+X dismisses")

    def choose_suggestion(self, option: str) -> None:
        """Suggested-anchors dropdown: go to that suggestion (accept and dismiss act on it)."""
        head = option.split(" · ", 1)[0]
        if head.isdigit() and int(head) - 1 < len(self.suggestions):
            self._choose(self.suggestions[int(head) - 1])

    def next_suggestion(self) -> None:
        """Shift+N: the first suggested anchor after the current frame (the first one after the last)."""
        self._require_data()
        if not self.suggestions:
            raise ReviewError("no suggested anchors: every change the run sees has an anchor within 0.5 s, and every "
                              "anchor a change (or the rest were dismissed)")
        frame = self.session.frame
        later = [s for s in self.suggestions if s.frame > frame]
        self._choose(later[0] if later else self.suggestions[0])

    def _chosen_suggestion(self) -> Suggestion:
        self._require_data()
        frame = self.session.frame
        with self._lock:
            chosen = self.suggested
            here = [s for s in self.suggestions if s.frame == frame]
        if chosen is None or chosen.frame != frame:
            chosen = here[0] if here else None
        if chosen is None:
            raise ReviewError(f"no suggested anchor at frame {frame}: press Shift+N or choose one under Suggested anchors")
        return chosen

    def accept_suggestion(self) -> None:
        """Accept the chosen suggestion, one edit (Z undoes it): an anchor to add is added; an anchor
        on no change is deleted."""
        chosen = self._chosen_suggestion()
        store, video_id, author = self.session.app.store, self.video_id, self.session.author
        if chosen.kind == "add":
            store.set_anchor(video_id, chosen.frame, chosen.label, author)
            message = f"accepted: anchored frame {chosen.frame} as {chosen.label} (Z undoes it)"
        else:
            store.delete_anchor(video_id, chosen.frame, author)
            message = f"accepted: deleted the {chosen.label} anchor at frame {chosen.frame} (Z undoes it)"
        with self._lock:
            self.suggested = None
        self.session.commit(message)

    def dismiss_suggestion(self) -> None:
        """Dismiss the chosen suggestion: remembered for this run, shown no more."""
        chosen = self._chosen_suggestion()
        run = self._require_data().run
        self.hub.dismiss_suggestion(run.id, self.video_id, chosen, self.session.author, origin=self)
        self.session.set_status(f"dismissed the suggestion at frame {chosen.frame} for run {run.id}")

    def _span_text(self, verdicts: Mapping[tuple[int, int], str]) -> str:
        data = self.data
        assert data is not None
        run = data.run
        head = f"Reviewing **run {run.id}** on this video: {len(data.spans)} mismatch span{'s' if len(data.spans) != 1 else ''}, {len(verdicts)} judged."
        head += lag_text(*self.hub.driver_lag(data), self.hub.app.video.fps)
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
        with self.session.writing():
            self.handles.span.value = option
            self.handles.review_text.content = self._span_text(verdicts)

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

    def choose_queued(self, option: str) -> None:
        """Doubt-queue dropdown: go to that span (a mismatch span is selected for its verdict)."""
        index = queue_option_index(option)
        if index is not None:
            self._go_to_queued(index)

    def set_queue_order(self, order: str) -> None:
        """Queue order dropdown: V walks the queue in doubt order or in frame order from now on."""
        if order not in QUEUE_ORDERS:
            raise ReviewError(f"queue order {order!r}: expected one of {', '.join(QUEUE_ORDERS)}")
        with self._lock:
            self.queue_order, self.queued = order, None
        data = self.data
        if data is not None:
            with self.session.writing():
                self.handles.queue.options = queue_options(data, order) or [NO_QUEUE_OPTION]
        self.session.set_status(f"the doubt queue in {order}")

    def next_queued(self) -> None:
        """V: the next span of the queue, in its order, after the one gone to last (the first one at
        first; in frame order, the first after the current frame)."""
        data = self._require_data()
        if not data.queue:
            raise ReviewError("the doubt queue is empty: no mismatch and no span the run is unsure of")
        spans = ordered_queue(data, self.queue_order)
        at, shown = self.queued, min(len(spans), QUEUE_SHOWN)
        if self.queue_order == QUEUE_ORDERS[1] and at is None:
            frame = self.session.frame
            later = [i for i, q in enumerate(spans[:shown]) if q.start > frame]
            self._go_to_queued(later[0] if later else 0)
            return
        self._go_to_queued(0 if at is None or at >= len(spans) else (at + 1) % shown)

    def _go_to_queued(self, index: int) -> None:
        data = self._require_data()
        spans = ordered_queue(data, self.queue_order)
        span = spans[index]
        with self._lock:
            self.queued = index
        with self.session.writing():
            self.handles.queue.value = queue_options(data, self.queue_order)[index]
        if span.kind == "mismatch" and (span.start, span.end) in data.spans:
            self._select(data.spans.index((span.start, span.end)))
        else:
            self.session.seek(span.start)
        self.session.set_status(f"doubt queue {index + 1} of {len(spans)} ({self.queue_order}): frames "
                                f"{span.start}-{span.end}, {span.kind}, doubt {span.doubt:.2f}")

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
        stored = self.hub.set_verdict(run.id, self.video_id, span, verdict, self.handles.note.value.strip(), self.session.author,
                                     origin=self)
        with self.session.writing():
            self.handles.note.value = ""
        self.session.set_status(f"mismatch {span[0]}–{span[1]} of run {run.id} is {stored.verdict}")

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
        fmt = PREDICTION_EXPORTS[self.handles.predictions_format.value]
        video = app.store.get_video(self.video_id)
        text = export_predictions(
            fmt, frames=pred.frames, labels=list(pred.labels), codes=list(pred.codes), divergences=pred.divergences,
            confidence=pred.confidence, video=VideoInfo(video.name, video.frame_count, video.fps, video.fingerprint),
            categories=app.store.categories(), run_id=run.id,
        )
        stem = video.name.rsplit(".", 1)[0]
        name = f"{stem}.run{run.id}.predictions{FILE_SUFFIX[fmt]}"
        self.session.deliver(name, text.encode("utf-8"))
        self.session.set_status(f"sent {name}")

    def clear(self) -> None:
        """Remove the selected mismatch's verdict."""
        span = self.selected_span()
        run = self._require_data().run
        self.hub.clear_verdict(run.id, self.video_id, span, origin=self)
        self.session.set_status(f"cleared the verdict on mismatch {span[0]}–{span[1]} of run {run.id}")

    # ------------------------------------------------------------------ the current frame

    def show_frame(self, frame: int) -> None:
        """Predicted label, its score for each category and the DS plot of ``frame`` (a frame listener)."""
        data = self.data
        if data is None or not 0 <= frame < len(data.pred):
            return
        names = {c.code: c.name for c in self.session.snapshot.categories}
        shown = self._frame_shown
        if shown is not None and shown[0] is data and shown[1:] == (frame, names):
            return  # a review refresh with the same data, frame and names: nothing here changes
        self._frame_shown = (data, frame, names)
        index = span_at(data.spans, frame)
        if index is not None and index != self.selected:
            self._select(index, seek=False)  # inside a mismatch: that is the one F/G/C act on
        heading = score_heading(data.profiles.rule, data.profiles.smooth_seconds) if data.profiles is not None else ("SCP", "JS-D")
        text = frame_markdown(
            frame, data.codes, names, int(data.pred[frame]), int(data.ref[frame]), data.divergences[frame], heading,
            None if data.confidence is None else float(data.confidence[frame]),
        )
        ds = self.hub.frame_ds(data, frame)
        with self.session.writing():
            set_content(self.handles.frame_text, text)
            if ds is not None and data.profiles is not None:
                self.handles.ds_plot.data = ds_plot_data(ds, data.profiles.profiles)


def install(app: "AnnotatorApp", jobs: JobManager, train_overrides: Mapping[str, Any] | None = None) -> ReviewHub:
    """Add training and review to an app: a panel per browser, anchor and job updates."""
    hub = ReviewHub(app, jobs, dict(train_overrides or {}))
    hub.reset_for_video()

    def build(session: ClientSession) -> None:
        session.panels["review"] = ReviewPanel(hub, session).build()
        session.set_review_run(hub.default_run())

    app.panel_builders.append(build)
    app.tick_listeners.append(hub.tick)
    return hub
