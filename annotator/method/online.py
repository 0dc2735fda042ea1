"""Online prediction: label frames as they arrive from a file or a camera (the paper's §III-D.3).

A frame is embedded and scored under the run's rule -- the paper's JS(ds(q), scp(c)) with DS
against the *training* video's embeddings, or the distance to each class centroid -- one frame
at a time, with the latency of each step measured. A run that smooths its scores over a window
of w frames labels frame t once frame t + w // 2 has arrived (exactly the offline labels, half a
window late). Frames are
reduced to the model's cache resolution exactly as the frame cache does it
(:func:`annotator.media.framecache.iter_model_frames` for files; :func:`annotator.media.video.downscale` for
cameras), so a stored video labelled
online gets the labels the offline pipeline gives it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..core.errors import UserError
from ..media.framecache import iter_model_frames
from ..media.video import VideoError, downscale, open_source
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
    (rule "ds_scp"), or its class centroids (rule "centroid")."""

    model: FrameEncoder
    train_z: np.ndarray
    profiles: np.ndarray
    bins: int
    device: str | torch.device | None = None
    precision: str = "auto"
    rule: str = "ds_scp"
    centroids: np.ndarray | None = None
    mirror_average: bool = False  # embed as embed_frames(..., mirror_average=True) did offline

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise OnlineError(f"rule {self.rule!r}: expected one of {', '.join(RULES)}")
        if self.rule == "centroid" and (self.centroids is None or np.ndim(self.centroids) != 2):
            raise OnlineError("the centroid rule needs the run's (C, D) class centroids")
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
            self.rule, z, train_z=self._train, profiles=self.profiles, bins=self.bins, centroids=self.centroids
        )
        return np.argmin(scores, axis=1).astype(np.int64), scores


def file_model_frames(path: str, fps: float | None = None) -> Iterator[np.ndarray]:
    """Frames of a video file or image folder at model resolution, decoded sequentially.

    The source is opened at once, so a missing or unreadable file fails here, not at the first frame.
    """
    return iter_model_frames(open_source(path, fps=fps), model_size=MODEL_FRAME_SIZE)


def camera_model_frames(index: int, max_frames: int | None = None) -> Iterator[np.ndarray]:
    """Frames of camera ``index`` (OpenCV), RGB at model resolution, until it stops or ``max_frames``."""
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
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            yield downscale(rgb, (MODEL_FRAME_SIZE, MODEL_FRAME_SIZE))
            count += 1
    finally:
        capture.release()


def model_frames_of(source: str, fps: float | None = None) -> Iterator[np.ndarray]:
    """A camera when ``source`` is a whole number ("0"), else a video file or image folder."""
    text = str(source).strip()
    if text.isdigit():
        return camera_model_frames(int(text))
    try:
        return file_model_frames(text, fps=fps)
    except VideoError as exc:
        raise OnlineError(str(exc)) from exc


def label_stream(labeler: OnlineLabeler, frames: Iterable[np.ndarray], window: int = 1) -> Iterator[OnlineLabel]:
    """Label each frame as it arrives, yielding as soon as its label is known (never batching ahead).

    With ``window`` > 1 (odd) the scores are smoothed as the offline pipeline smooths them, so
    frame t is yielded when frame t + window // 2 has been labelled (the last ones when the
    stream ends); each result keeps its own frame's wait and label times.
    """
    clock = time.perf_counter
    smoother = StreamSmoother(window)
    timings: deque[tuple[float, float]] = deque()  # (wait_ms, label_ms) of frames not yielded yet
    emitted = 0

    def result(scores: np.ndarray) -> OnlineLabel:
        nonlocal emitted
        wait_ms, label_ms = timings.popleft()
        out = OnlineLabel(emitted, int(np.argmin(scores)), scores, wait_ms, label_ms)
        emitted += 1
        return out

    iterator = iter(frames)
    while True:
        t0 = clock()
        try:
            frame = next(iterator)
        except StopIteration:
            break
        t1 = clock()
        _, scores = labeler.label(frame[None])
        timings.append(((t1 - t0) * 1e3, (clock() - t1) * 1e3))
        smoothed = smoother.push(scores[0])
        if smoothed is not None:
            yield result(smoothed)
    for smoothed in smoother.finish():
        yield result(smoothed)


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
