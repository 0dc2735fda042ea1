"""Play a stored video "as a camera": each frame the player shows is labelled online, from its pixels.

With *Label live* on, every frame the page shows goes through the reviewed run's encoder, DS against
the training video and the SCPs one at a time (``annotator.method.online``), exactly as
``scenemark predict RUN SOURCE --online`` labels a camera: no stored embedding or prediction is
used. The panel shows the live label, its JS-D to each category and the latency. Frames arrive
through the session's frame listener (newest wins), so when labelling is slower than playback,
frames are skipped rather than queued, as with a real camera.

A ``transfer`` run labels a stream, not single frames: it needs the car's motion around each
frame (``annotator.method.transfer_stream``). So playback feeds it every frame from where play
(or a seek) started, the frames the listener skipped included (taken from the cache, as a camera
would have delivered them), and the panel shows the newest label the stream has made, for the
frame it belongs to, about 1.7 s behind the one shown. A jump of more than
``STREAM_CATCH_UP_SECONDS`` (a seek, or labelling that fell that far behind) starts a new stream.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from .session import ClientSession

log = logging.getLogger(__name__)

STREAM_CATCH_UP_SECONDS = 2.0  # a transfer stream pushes at most this much skipped video to catch up
# What each labelling rule's per-category scores are called in the panel (labelling.RULES).
SCORE_NAMES = {"ds_scp": "JS-D", "centroid": "centroid distance", "calibrated": "1 - probability"}


def live_markdown(frame: int, codes: list[str], label: int, divergences: np.ndarray, ms: float, score: str = "JS-D") -> str:
    """The panel text for one live-labelled frame (``score`` names the rule's per-category score)."""
    js = " · ".join(f"{c} {d:.3f}" for c, d in zip(codes, divergences))
    return f"Live label of frame {frame}: **{codes[label]}** ({ms:.1f} ms) · {score} {js}"


@dataclass(frozen=True)
class LiveHandles:
    """The Live folder's widgets."""

    toggle: viser.GuiCheckboxHandle
    status: viser.GuiMarkdownHandle


@dataclass
class LiveView:
    """One browser's live-labelling panel."""

    session: ClientSession
    handles: LiveHandles | None = None
    labeler: Any = None
    codes: list[str] = field(default_factory=list)
    run_id: int | None = None
    last_ms: float | None = None
    smooth_seconds: float = 0.0
    stream: Any = None  # a transfer run's TransferStream, fed by playback
    stream_start: int = 0  # the frame the stream began at
    stream_next: int = 0  # the next frame it wants
    _stream_cache: Any = None  # the video cache the stream reads (a new video starts a new stream)
    _stream_last: Any = None  # the stream's newest (frame from its start, scores)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def attach(cls, session: ClientSession) -> "LiveView":
        """Build the panel for ``session`` and follow its frames and reviewed run."""
        view = cls(session)
        gui = session.gui
        with gui.add_folder("Live (as a camera)", expand_by_default=False):
            toggle = gui.add_checkbox("Label live", initial_value=False,
                                      hint="label each shown frame from its pixels, as a camera would be")
            toggle.on_update(lambda _: view.on_toggle())
            status = gui.add_markdown("Off. Play the video with *Label live* on to see online labels.")
        view.handles = LiveHandles(toggle, status)
        view.set_run(getattr(session, "review_run", None))
        session.frame_listeners.append(view.on_frame)
        session.run_listeners.append(view.set_run)
        session.panels["live"] = view
        return view

    def set_run(self, run: Any) -> None:
        """Forget the loaded model when the reviewed run changes (it loads again when needed)."""
        with self._lock:
            self.labeler, self.codes, self.stream = None, [], None
            self.run_id = run.id if run is not None and getattr(run, "status", None) == "done" else None

    def on_toggle(self) -> None:
        if self.handles.toggle.value:
            self.on_frame(self.session.frame)
        else:
            self.handles.status.content = "Off."

    def _load(self) -> bool:
        if self.labeler is not None:
            return True
        if self.run_id is None:
            self.handles.status.content = "No model yet: train one (Train) to label live."
            return False
        from server.runs.pipeline import online_labeler

        app = self.session.app
        # An encoder run: frames come in any order as the user scrubs, each labelled on its own (no
        # smoothing). A transfer run: a stream smoothed as the run smooths (see the module docstring).
        self.labeler, self.codes, self.smooth_seconds = online_labeler(app.store, app.data, self.run_id)
        self.stream = None
        return True

    def _label_stream(self, frame: int) -> str:
        """Feed a transfer run's stream up to ``frame``; the panel text."""
        from annotator.method.labelling import smoothing_window

        cache = self.session.app.cache
        fps = float(cache.fps)
        fresh = (self.stream is None or self._stream_cache is not cache or frame < self.stream_next - 1
                 or frame > self.stream_next + round(STREAM_CATCH_UP_SECONDS * fps))
        if fresh:
            self.stream = self.labeler.stream(fps, smoothing_window(self.smooth_seconds, fps))
            self.stream_start = self.stream_next = frame
            self._stream_cache = cache
            self._stream_last = None
        t = time.perf_counter()
        for k in range(self.stream_next, frame + 1):
            looked_at = (k - self.stream_start) % self.stream.stride == 0  # the odometry skips the others
            for made in self.stream.push(np.asarray(cache.model_frames[k]), cache.display_frame(k) if looked_at else None):
                self._stream_last = made
        self.stream_next = max(self.stream_next, frame + 1)
        self.last_ms = (time.perf_counter() - t) * 1e3
        if self._stream_last is None:
            due = self.stream_start + self.stream.latency_frames - frame
            return (f"Gathering motion from frame {self.stream_start}: a transfer run labels a stream, the first "
                    f"label comes {due} frames on. Play on.")
        index, scores = self._stream_last
        labelled = self.stream_start + index
        text = live_markdown(labelled, list(self.codes), int(np.argmin(scores)), scores, self.last_ms,
                             SCORE_NAMES[self.labeler.rule])
        return f"{text} · {frame - labelled} frames behind the one shown (the motion around it had to arrive)"

    def on_frame(self, frame: int) -> None:
        """Label ``frame`` from its cached model pixels when *Label live* is on (a frame listener)."""
        if not self.handles.toggle.value:
            return
        with self._lock:
            try:
                if not self._load():
                    return
                if self.labeler.needs_motion:
                    self.handles.status.content = self._label_stream(frame)
                    return
                pixels = np.asarray(self.session.app.cache.model_frames[frame])[None]
                t = time.perf_counter()
                labels, divergences = self.labeler.label(pixels)
                self.last_ms = (time.perf_counter() - t) * 1e3
                self.handles.status.content = live_markdown(
                    frame, list(self.codes), int(labels[0]), divergences[0], self.last_ms, SCORE_NAMES[self.labeler.rule]
                )
            except Exception as exc:  # shown in the panel; playback goes on
                log.exception("live labelling failed")
                self.handles.status.content = f"Not done: {exc}"
