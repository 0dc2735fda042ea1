"""Online prediction: label frames as they arrive from a file or a camera (the paper's §III-D.3).

A frame is embedded and scored under the run's rule -- the paper's JS(ds(q), scp(c)) with DS
against the *training* video's embeddings, or the distance to each class centroid -- one frame
at a time, with the latency of each step measured. A run that smooths its scores over a window
of w frames labels frame t once frame t + w // 2 has arrived (exactly the offline labels, half a
window late). Frames are reduced to the model's cache resolution exactly as the frame cache does
it (:func:`annotator.media.framecache.iter_model_frames` for files;
:func:`annotator.media.video.downscale` for cameras), so a stored video labelled online gets the
labels the offline pipeline gives it.

A ``transfer`` run needs the car's motion too, so its stream (``transfer_stream.TransferStream``)
takes each model frame with an odometry frame beside it (:func:`stream_frames_of`) and labels a
little later; :func:`label_stream` drives either kind.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import torch

from ..core.errors import UserError
from ..media.framecache import iter_display_and_model_frames, iter_model_frames
from ..media.video import I420, VideoError, downscale, open_source, rgb_from_i420
from ..odometry.visual import WORK_WIDTH, work_size
from .ds import unit_embeddings
from .embed import mirror_averaged
from .labelling import RULES, StreamSmoother, frame_scores
from .model import FrameEncoder, resize_frames
from .train import autocast_for, resolve_device, resolve_precision

MODEL_FRAME_SIZE = 224  # the frame cache's model resolution (annotator.media.framecache)


class OnlineError(UserError):
    """A camera or source that cannot be read, or inputs that do not fit together."""


@dataclass(frozen=True)
class OnlineLabel:
    """One labelled frame: the predicted category index, JS-D to every SCP, and how long it took.

    ``wait_ms`` is the time spent waiting for the frame (decode or camera), ``label_ms`` the time
    from having the frame to having its label (resize, embed, DS, JS-D, argmin).
    """

    frame: int
    label: int
    divergences: np.ndarray
    wait_ms: float
    label_ms: float


@dataclass
class OnlineLabeler:
    """Labels single frames with a trained encoder, the training video's embeddings and its SCPs
    (rule "ds_scp"), or its class centroids (rule "centroid"; rule "calibrated" with their
    ``calibration`` too)."""

    model: FrameEncoder
    train_z: np.ndarray
    profiles: np.ndarray
    bins: int
    device: str | torch.device | None = None
    precision: str = "auto"
    rule: str = "ds_scp"
    centroids: np.ndarray | None = None
    calibration: np.ndarray | None = None  # the calibrated rule's (labelling.fit_centroid_calibration)
    mirror_average: bool = False  # embed as embed_frames(..., mirror_average=True) did offline
    needs_motion = False  # takes model frames alone (a transfer run's labeler takes odometry frames too)

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise OnlineError(f"rule {self.rule!r}: expected one of {', '.join(RULES)}")
        if self.rule in ("centroid", "calibrated") and (self.centroids is None or np.ndim(self.centroids) != 2):
            raise OnlineError(f"the {self.rule} rule needs the run's (C, D) class centroids")
        if self.rule == "calibrated" and (self.calibration is None or np.shape(self.calibration) != (len(self.centroids) + 1,)):
            raise OnlineError("the calibrated rule needs the run's calibration, one number more than it has categories")
        self.train_z = np.ascontiguousarray(self.train_z, dtype=np.float32)
        self.profiles = np.asarray(self.profiles, dtype=np.float64)
        if self.train_z.ndim != 2 or self.train_z.shape[0] == 0:
            raise OnlineError(f"train_z: expected (N, D) embeddings of the training video, got {self.train_z.shape}")
        if self.train_z.shape[1] != self.model.config.output_dim:
            raise OnlineError(
                f"train_z has dimension {self.train_z.shape[1]} but the encoder embeds to {self.model.config.output_dim}"
            )
        if self.profiles.ndim != 2 or self.profiles.shape[1] != self.bins:
            raise OnlineError(f"profiles: expected (C, {self.bins}) SCPs, got {self.profiles.shape}")
        self._device = resolve_device(self.device)
        self._precision = resolve_precision(self._device, self.precision)
        self.model = self.model.to(self._device).eval()
        # Checked once here, not on every frame (the check costs as much as a frame's DS).
        self._train = unit_embeddings(self.train_z)

    def stream(self, fps: float, smooth_window: int = 1) -> "SmoothedStream":
        """A stream of model frames smoothed over ``smooth_window`` frames (``fps`` is not needed
        here; transfer runs' ``stream`` takes the same arguments)."""
        return SmoothedStream(self, smooth_window)

    def label(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W, 3) uint8 RGB frames at model resolution (or any size) -> (labels (B,), divergences (B, C))."""
        chunk = resize_frames(np.ascontiguousarray(frames), self.model.config.input_size)
        with torch.inference_mode(), autocast_for(self._device, self._precision):
            x = self.model.preprocess(torch.from_numpy(chunk).to(self._device))
            z = self.model(x)
            if self.mirror_average:
                z = mirror_averaged(z, self.model(x.flip(-1)))
            z = z.float().cpu()
        scores = frame_scores(
            self.rule, z, train_z=self._train, profiles=self.profiles, bins=self.bins, centroids=self.centroids,
            calibration=self.calibration,
        )
        return np.argmin(scores, axis=1).astype(np.int64), scores


def file_model_frames(path: str, fps: float | None = None) -> Iterator[np.ndarray]:
    """Frames of a video file or image folder at model resolution, decoded sequentially.

    The source is opened at once, so a missing or unreadable file fails here, not at the first frame.
    """
    return iter_model_frames(open_source(path, fps=fps), model_size=MODEL_FRAME_SIZE)


def camera_frames(index: int, max_frames: int | None = None) -> Iterator[np.ndarray]:
    """Full-size RGB frames of camera ``index`` (OpenCV), until it stops or ``max_frames``."""
    capture = cv2.VideoCapture(index)
    if not capture.isOpened():
        raise OnlineError(f"camera {index}: cannot be opened; expected a camera index OpenCV can read (0, 1, ...)")
    try:
        count = 0
        while max_frames is None or count < max_frames:
            ok, bgr = capture.read()
            if not ok:
                if count == 0:
                    raise OnlineError(f"camera {index}: opened but delivered no frame")
                return
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            count += 1
    finally:
        capture.release()


def camera_model_frames(index: int, max_frames: int | None = None) -> Iterator[np.ndarray]:
    """Frames of camera ``index`` (OpenCV), RGB at model resolution, until it stops or ``max_frames``."""
    for rgb in camera_frames(index, max_frames):
        yield downscale(rgb, (MODEL_FRAME_SIZE, MODEL_FRAME_SIZE))


def file_stream_frames(path: str, fps: float | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(model frame, odometry frame) pairs of a video file or image folder, decoded sequentially:
    what a transfer run's stream takes. The model frame is the frame cache's; the odometry frame
    is the display frame at the odometry's working width, as the offline odometry sees it."""
    source = open_source(path, fps=fps)
    return _with_odometry_frames(iter_display_and_model_frames(source, model_size=MODEL_FRAME_SIZE))


def _with_odometry_frames(pairs) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    size = None
    for display, model_rgb in pairs:
        if size is None:
            h, w = (display.y if isinstance(display, I420) else display).shape[:2]
            size = work_size((w, h), WORK_WIDTH)
        yield model_rgb, rgb_from_i420(display, size) if isinstance(display, I420) else downscale(display, size)


def camera_stream_frames(index: int, max_frames: int | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(model frame, odometry frame) pairs of camera ``index`` (OpenCV), until it stops or ``max_frames``."""
    size = None
    for rgb in camera_frames(index, max_frames):
        size = size or work_size((rgb.shape[1], rgb.shape[0]), WORK_WIDTH)
        yield downscale(rgb, (MODEL_FRAME_SIZE, MODEL_FRAME_SIZE)), downscale(rgb, size)


def stream_frames_of(source: str, fps: float | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """:func:`model_frames_of` with each model frame's odometry frame beside it (for transfer runs)."""
    return _frames_of(source, fps, camera_stream_frames, file_stream_frames)


def model_frames_of(source: str, fps: float | None = None) -> Iterator[np.ndarray]:
    """A camera when ``source`` is a whole number ("0"), else a video file or image folder."""
    return _frames_of(source, fps, camera_model_frames, file_model_frames)


def _frames_of(source: str, fps: float | None, camera, file):
    text = str(source).strip()
    if text.isdigit():
        return camera(int(text))
    try:
        return file(text, fps=fps)
    except VideoError as exc:
        raise OnlineError(str(exc)) from exc


class SmoothedStream:
    """An :class:`OnlineLabeler` as a frame stream: ``push(model_frame)`` labels the frame and
    returns the (frame, smoothed scores) that became final (the frame ``window // 2`` back);
    ``finish()`` the rest. The labels equal the offline ones exactly."""

    def __init__(self, labeler: OnlineLabeler, window: int = 1):
        self.labeler = labeler
        self._smoother = StreamSmoother(window)
        self._pushed = 0
        self._emitted = 0

    def _out(self, scores: np.ndarray) -> tuple[int, np.ndarray]:
        self._emitted += 1
        return self._emitted - 1, scores

    def push(self, frame: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Label one model frame; the (frame, scores) that are final now."""
        _, scores = self.labeler.label(np.asarray(frame)[None])
        self._pushed += 1
        smoothed = self._smoother.push(scores[0])
        return [] if smoothed is None else [self._out(smoothed)]

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """The (frame, scores) still due when the stream ends."""
        return [self._out(s) for s in self._smoother.finish()]


class FrameStream(Protocol):
    """What :func:`label_stream` drives: a ``SmoothedStream`` or a ``transfer_stream.TransferStream``."""

    def push(self, *frame: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Take one frame (its parts as the stream wants them); the (frame, scores) now final."""
        ...

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """The (frame, scores) still due when the stream ends."""
        ...


def label_stream(labeler: OnlineLabeler | FrameStream, frames: Iterable, window: int = 1) -> Iterator[OnlineLabel]:
    """Label each frame as it arrives, yielding as soon as its label is known (never batching ahead).

    ``labeler``: an :class:`OnlineLabeler` (then ``frames`` are model frames and ``window`` > 1,
    odd, smooths the scores as the offline pipeline does, so frame t is yielded when frame
    t + window // 2 has been labelled) or a ready :class:`FrameStream` (which smooths itself;
    ``frames`` are then whatever it pushes: a tuple is spread over ``push``'s arguments). The
    last labels come when the stream ends; each result keeps its own frame's wait and label times.
    """
    clock = time.perf_counter
    stream = SmoothedStream(labeler, window) if isinstance(labeler, OnlineLabeler) else labeler
    timings: dict[int, tuple[float, float]] = {}  # frame -> (wait_ms, label_ms) of frames not yielded yet

    def results(pairs: list[tuple[int, np.ndarray]]) -> Iterator[OnlineLabel]:
        for frame, scores in pairs:
            wait_ms, label_ms = timings.pop(frame)
            yield OnlineLabel(frame, int(np.argmin(scores)), scores, wait_ms, label_ms)

    iterator = iter(frames)
    index = 0
    while True:
        t0 = clock()
        try:
            item = next(iterator)
        except StopIteration:
            break
        t1 = clock()
        pairs = stream.push(*item) if isinstance(item, tuple) else stream.push(item)
        timings[index] = ((t1 - t0) * 1e3, (clock() - t1) * 1e3)
        index += 1
        yield from results(pairs)
    yield from results(stream.finish())


@dataclass(frozen=True)
class StreamSummary:
    """Sustained throughput and latency percentiles of an online run."""

    frames: int
    seconds: float
    fps: float
    label_ms_p50: float
    label_ms_p95: float
    wait_ms_p50: float


def summarize(results: list[OnlineLabel], seconds: float) -> StreamSummary:
    """Frames per second over ``seconds`` of wall time, and per-frame latency percentiles."""
    if not results:
        return StreamSummary(0, seconds, 0.0, float("nan"), float("nan"), float("nan"))
    label_ms = np.array([r.label_ms for r in results])
    wait_ms = np.array([r.wait_ms for r in results])
    return StreamSummary(
        frames=len(results),
        seconds=seconds,
        fps=len(results) / seconds if seconds > 0 else float("inf"),
        label_ms_p50=float(np.percentile(label_ms, 50)),
        label_ms_p95=float(np.percentile(label_ms, 95)),
        wait_ms_p50=float(np.percentile(wait_ms, 50)),
    )
