"""The ``transfer`` preset online: a camera, or a video being decoded, labelled as its frames arrive.

Offline (``annotator.method.transfer``) a transfer run's vectors come from the whole video: the
backbone on every stride-th frame, interpolated between; the odometry's heading rate and speed
averaged over a centred second; the appearance standardised by the video's own mean and
deviation, the speed divided by the video's median speed. A stream has only the frames so far:

- frame t's vector is made once frame t + ``lookahead`` has arrived. By then its motion window,
  the odometry's next keyframe and the next backbone frame are in, so its motion row is the one
  the whole video gives it (``StreamingMotion``), unless the car stands still: a still car makes
  no keyframes, and its frames count as still until one comes, as offline counts the frames
  after the last keyframe;
- the appearance is standardised by the mean and deviation of the backbone frames seen so far
  (Welford's running sums), the speed divided by the median of the speeds so far (of the last
  hour's, so a camera left on keeps bounded memory). The first seconds of a stream so get rough
  statistics, which settle as it goes on (docs/method.md 5d measures the agreement with the
  offline labels). Given a video's own statistics (``VideoStatistics``) and a lookahead that
  holds every odometry step, the stream gives the offline labels;
- the scores are smoothed as offline (``StreamSmoother``) and the motion gate applied after.

A label therefore comes ``lookahead + smooth_window // 2`` frames after its frame (about 1.7 s
at 30 frames/s with the run's 2 s smoothing).
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from ..core.errors import UserError
from ..odometry.visual import SPEED_MEDIAN_STEPS, OdometryStep, OdometryStream, track_from_steps
from .backbone import EfficientNetLite0, backbone_features, lane_ahead_view, load_backbone
from .features import MOTION_WINDOW_SECONDS, TURN_RATE_SCALE, feature_stride, motion_features
from .ds import DEFAULT_BINS, UnitEmbeddings, unit_embeddings
from .labelling import RULES, StreamSmoother, frame_scores
from .train import autocast_for, resolve_device, resolve_precision
from .transfer import RawFeatures, TransferModel, gated_scores, unit_rows

SPEED_MEDIAN_FRAMES = 108_000  # the running median speed forgets frames older than this (an hour at 30 fps)
SPEED_CONTEXT_STEPS = 64  # how far back a step without a ground speed looks for one with (offline: any distance)


class StreamError(UserError):
    """Inputs a transfer stream cannot work with (frames of the wrong shape, statistics that do not fit)."""


def motion_window(fps: float, window_seconds: float = MOTION_WINDOW_SECONDS) -> tuple[int, int]:
    """(frames before, frames after) a frame in ``features.motion_features``' centred window."""
    window = max(1, int(round(window_seconds * fps)))
    return window // 2, window - 1 - window // 2


class StreamingMotion:
    """``features.motion_features`` of a stream of odometry steps, one frame at a time.

    ``push(step)`` once per frame (the step ``OdometryStream.push`` returned, or None);
    ``row(t)`` is frame t's (heading rate in degrees per second, speed) as ``motion_features``
    gives it for the frames pushed so far, i.e. for the video cut at the last frame pushed. It
    reads only the steps near t (its window, the speed median's neighbours), so a row costs the
    same on the first minute of a stream as on its tenth hour.
    """

    def __init__(self, fps: float, window_seconds: float = MOTION_WINDOW_SECONDS):
        if not fps > 0:
            raise StreamError(f"fps: expected a positive frame rate, got {fps!r}")
        self.fps, self.window_seconds = float(fps), float(window_seconds)
        self.before, self.after = motion_window(fps, window_seconds)
        self.n_frames = 0
        self._steps: list[OdometryStep] = []
        self._step_frames: list[int] = []

    def push(self, step: OdometryStep | None) -> None:
        """Count one more frame; ``step`` when that frame completed an odometry step."""
        if step is not None:
            if step.frame != self.n_frames:
                raise StreamError(f"an odometry step ending at frame {step.frame} was pushed as frame {self.n_frames}")
            self._steps.append(step)
            self._step_frames.append(step.frame)
        self.n_frames += 1

    def row(self, t: int) -> np.ndarray:
        """(2,) float32: frame t's heading rate (deg/s) and speed, from the frames pushed so far."""
        if not 0 <= t < self.n_frames:
            raise StreamError(f"frame {t}: expected one of the {self.n_frames} frames pushed so far")
        if self.n_frames < 2:
            return np.zeros(2, np.float32)
        # The first step that can touch frame t's window, then back far enough that every step
        # in reach gets the speed the whole track gives it (see _context_start).
        if self._steps and t - self.before - 1 >= self._steps[-1].frame:
            return np.zeros(2, np.float32)  # the whole window lies after the last keyframe: still
        start = self._context_start(bisect.bisect_left(self._step_frames, t - self.before - 1))
        first_frame = self._steps[start - 1].frame if start > 0 else 0
        xy, heading, _, _ = track_from_steps(self._steps[start:], self.n_frames - first_frame, first_frame)
        rows = motion_features(heading, xy, self.fps, self.window_seconds)
        return rows[t - first_frame]

    def _context_start(self, first: int) -> int:
        """The step to integrate from for a row whose window starts at step ``first``: the speed
        median of each step reads SPEED_MEDIAN_STEPS // 2 usable (not lost) steps on either side,
        a step without a ground speed is interpolated from the nearest ones that have one, and a
        lost step holds the motion of the last usable one before it. So: back to a usable step,
        over that many more usable steps, then on to one with a known speed (at most
        SPEED_CONTEXT_STEPS further), then one more, whose end is where the local track starts."""
        i, usable = min(first, len(self._steps) - 1), 0
        while i > 0 and self._steps[i].kind == "lost":  # a lost step holds the last usable one's motion
            i -= 1
        while i > 0 and usable < SPEED_MEDIAN_STEPS // 2:
            i -= 1
            usable += self._steps[i].kind != "lost"
        floor = max(0, i - SPEED_CONTEXT_STEPS)
        while i > floor and not (self._steps[i].kind != "lost" and np.isfinite(self._steps[i].length)):
            i -= 1
        return max(0, i - 1)

    def drop_before(self, frame: int) -> None:
        """Forget the steps no later row can need (every row asked for from now on is >= ``frame``)."""
        keep = self._context_start(bisect.bisect_left(self._step_frames, frame - self.before - 1)) - 1
        if keep > 256:  # trim in chunks: a list's front deletion is a copy
            del self._steps[:keep], self._step_frames[:keep]


@dataclass(frozen=True)
class VideoStatistics:
    """A video's own appearance mean and deviation and median speed, as ``FeatureSpace.vectors``
    takes them from the whole video; a stream given these labels as the offline pipeline does."""

    mean: np.ndarray  # (D,)
    sd: np.ndarray  # (D,)
    median_speed: float

    @classmethod
    def of(cls, raw: RawFeatures) -> "VideoStatistics":
        """The statistics of a video's raw features."""
        a = np.asarray(raw.appearance, dtype=np.float64)
        return cls(a.mean(axis=0), a.std(axis=0), float(np.median(np.abs(np.asarray(raw.motion)[:, 1]))))


class _RunningStatistics:
    """Mean and deviation of the rows so far (Welford), and the median of the last
    ``speed_frames`` speeds (all of them in any stored video; a camera left on for days keeps a
    bounded, recent window)."""

    def __init__(self, dim: int, speed_frames: int = SPEED_MEDIAN_FRAMES):
        self.count = 0
        self.mean = np.zeros(dim)
        self._m2 = np.zeros(dim)
        self._speeds: list[float] = []  # sorted
        self._arrived: deque[float] = deque()  # the same speeds in arrival order
        self._speed_frames = int(speed_frames)

    def add_row(self, row: np.ndarray) -> None:
        self.count += 1
        delta = row - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (row - self.mean)

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(self._m2 / max(self.count, 1))

    def add_speed(self, speed: float) -> None:
        value = abs(float(speed))
        bisect.insort(self._speeds, value)
        self._arrived.append(value)
        if len(self._arrived) > self._speed_frames:
            del self._speeds[bisect.bisect_left(self._speeds, self._arrived.popleft())]

    @property
    def median_speed(self) -> float:
        s, n = self._speeds, len(self._speeds)
        if n == 0:
            return 0.0
        return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def default_rule(rule: str | None, calibration: np.ndarray | None) -> str:
    """A transfer stream's rule: as given, else "calibrated" where a calibration is given and
    "centroid" where not (what a run stored before its rule travelled with it meant)."""
    return rule if rule is not None else ("centroid" if calibration is None else "calibrated")


def checked_rule(rule: str | None, centroids: np.ndarray, calibration: np.ndarray | None,
                 train_z: np.ndarray | UnitEmbeddings | None, profiles: np.ndarray | None, bins: int,
                 dim: int) -> tuple[str, UnitEmbeddings | None]:
    """The stream's rule and its training vectors (unit rows, for ds_scp), after checking that
    what the rule needs is there and fits: raises StreamError otherwise."""
    rule = default_rule(rule, calibration)
    if rule not in RULES:
        raise StreamError(f"rule {rule!r}: expected one of {', '.join(RULES)}")
    if rule == "calibrated" and np.shape(calibration) != (centroids.shape[0] + 1,):
        raise StreamError(f"calibration: expected {centroids.shape[0] + 1} numbers, got shape {np.shape(calibration)}")
    if rule != "ds_scp":
        return rule, None
    if train_z is None or profiles is None:
        raise StreamError("the ds_scp rule needs the run's training vectors and its SCPs")
    train = unit_embeddings(train_z)
    if train.tensor.shape[1] != dim:
        raise StreamError(f"train_z: expected vectors of {dim} numbers, got shape {tuple(train.tensor.shape)}")
    if np.shape(profiles) != (centroids.shape[0], bins):
        raise StreamError(f"profiles: expected ({centroids.shape[0]}, {bins}) SCPs, got shape {np.shape(profiles)}")
    return rule, train


@dataclass
class TransferStream:
    """Labels a stream of frames with a finished transfer run: ``push(model_frame, odometry_frame)``
    per frame (the 224 px RGB model frame, and the frame the odometry tracks: RGB or grey, any
    size, the same for every frame; None where ``stride`` skips the frame, which saves decoding
    it), each call returning the ``(frame, scores)`` pairs that became final, in order;
    ``finish()`` the rest when the stream ends. ``scores`` (C,) are the run's rule's scores
    (lower = closer), smoothed and gated as ``transfer.gated_labels`` gives them offline:
    ``rule`` "centroid" (the default without a calibration), "calibrated" (the default with one)
    or "ds_scp" (needs ``train_z``, the training frames' vectors, and ``profiles``, the SCPs)."""

    model: TransferModel
    centroids: np.ndarray  # (C, dim) the run's class centroids
    codes: Sequence[str]
    fps: float
    smooth_window: int = 1
    device: str | torch.device | None = None
    lookahead: int | None = None  # frames; None: the motion window's second half + 2 backbone strides
    statistics: VideoStatistics | None = None  # None: running statistics of the frames so far
    backbone: EfficientNetLite0 | None = None  # a loaded one to share (load_backbone); None: load it
    calibration: np.ndarray | None = None  # the calibrated rule's; None: the nearest centroid
    rule: str | None = None  # labelling.RULES; None: "calibrated" with a calibration, else "centroid"
    train_z: np.ndarray | UnitEmbeddings | None = None  # the ds_scp rule's training vectors
    profiles: np.ndarray | None = None  # the ds_scp rule's SCPs (C, bins)
    bins: int = DEFAULT_BINS
    n_frames: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.centroids = np.asarray(self.centroids, dtype=np.float64)
        if self.centroids.ndim != 2 or self.centroids.shape[1] != self.model.space.dim:
            raise StreamError(f"centroids: expected (C, {self.model.space.dim}), got shape {self.centroids.shape}")
        if len(self.codes) != self.centroids.shape[0]:
            raise StreamError(f"{len(self.codes)} codes for {self.centroids.shape[0]} centroids")
        self.rule, self.train_z = checked_rule(
            self.rule, self.centroids, self.calibration, self.train_z, self.profiles, self.bins, self.model.space.dim
        )
        self.stride = feature_stride(self.fps)
        self._motion = StreamingMotion(self.fps)
        if self.lookahead is None:
            self.lookahead = self._motion.after + 1 + 2 * self.stride
        if self.lookahead < 0:
            raise StreamError(f"lookahead: expected frames >= 0, got {self.lookahead!r}")
        self._device = resolve_device(self.device)
        self._precision = resolve_precision(self._device, self.model.config.precision)
        self._backbone = self.backbone if self.backbone is not None else load_backbone(self._device)
        self._odometry = OdometryStream(self.fps, step=self.stride)
        dim = self.model.space.axes.shape[0]
        if self.statistics is not None and (self.statistics.mean.shape != (dim,) or self.statistics.sd.shape != (dim,)):
            raise StreamError(f"statistics: expected a mean and deviation of {dim} features")
        self._running = _RunningStatistics(dim)
        self._appearance: deque[tuple[int, np.ndarray]] = deque()  # (frame, backbone row) of the looked-at frames still needed
        self._last_model_frame: np.ndarray | None = None
        self._next = 0  # the next frame whose vector is due
        self._smoother = StreamSmoother(self.smooth_window)
        self._waiting: deque[tuple[int, np.ndarray]] = deque()  # (frame, motion row) of frames in the smoother

    @property
    def latency_frames(self) -> int:
        """How many frames after its frame a label comes."""
        return int(self.lookahead) + self.smooth_window // 2

    def _backbone_row(self, frame: int, model_frame: np.ndarray) -> None:
        with torch.inference_mode(), autocast_for(self._device, self._precision):
            # A copy: cached model frames are read-only maps, which torch will not wrap.
            pixels = np.array(model_frame[None])
            row = backbone_features(self._backbone, pixels, device=self._device)[0]
            if self.model.config.ahead_weight > 0:  # the run looks at the lane ahead too, as offline (with_ahead)
                row = np.concatenate([row, backbone_features(self._backbone, lane_ahead_view(pixels), device=self._device)[0]])
        self._appearance.append((frame, row))
        self._running.add_row(row.astype(np.float64))

    def push(self, model_frame: np.ndarray, odometry_frame: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
        """Take the next frame; the (frame, scores) that are final now."""
        model_frame = np.asarray(model_frame)
        if model_frame.ndim != 3 or model_frame.shape[2] != 3 or model_frame.dtype != np.uint8:
            raise StreamError(f"frame {self.n_frames}: expected a uint8 (H, W, 3) RGB model frame, got "
                              f"{model_frame.dtype} {model_frame.shape}")
        t = self.n_frames
        if t % self.stride == 0:
            self._backbone_row(t, model_frame)
        self._last_model_frame = model_frame
        self._motion.push(self._odometry.push(odometry_frame))
        self.n_frames += 1
        out: list[tuple[int, np.ndarray]] = []
        while self._next + self.lookahead < self.n_frames and self._next + self.stride < self.n_frames:
            out.extend(self._vector_due())
        return out

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """The (frame, scores) of the frames still due, when the stream has ended."""
        out: list[tuple[int, np.ndarray]] = []
        last = self.n_frames - 1
        if last >= 0 and last % self.stride != 0:  # offline always looks at the last frame too
            self._backbone_row(last, self._last_model_frame)
        while self._next < self.n_frames:
            out.extend(self._vector_due())
        for scores in self._smoother.finish():
            out.append(self._gated(scores))
        return out

    def _appearance_of(self, t: int) -> np.ndarray:
        """Frame t's backbone row, linearly between the looked-at frames around it (as offline)."""
        while len(self._appearance) > 1 and self._appearance[1][0] <= t:
            self._appearance.popleft()
        f0, a0 = self._appearance[0]
        if f0 == t or len(self._appearance) == 1:
            return a0.astype(np.float64)
        f1, a1 = self._appearance[1]
        w = np.float32((t - f0) / (f1 - f0))
        return ((1 - w) * a0 + w * a1).astype(np.float64)  # float32 arithmetic, as interpolate_rows

    def _vector_due(self) -> list[tuple[int, np.ndarray]]:
        t = self._next
        self._next += 1
        motion = self._motion.row(t)
        self._motion.drop_before(t + 1)
        a = self._appearance_of(t)
        self._running.add_speed(motion[1])
        stats = self.statistics
        mean, sd = (stats.mean, stats.sd) if stats is not None else (self._running.mean, self._running.sd)
        median = stats.median_speed if stats is not None else self._running.median_speed
        standard = (a - mean) / np.where(sd > 1e-8, sd, 1.0)
        moving = np.array([abs(float(motion[0])) / TURN_RATE_SCALE, float(motion[1]) / (median if median > 1e-8 else 1.0)])
        v = np.concatenate([standard @ self.model.space.axes, self.model.space.motion_weight * moving]).astype(np.float32)
        z = unit_rows(v[None])[0]
        self._waiting.append((t, motion))
        scores = frame_scores(self.rule, z[None], train_z=self.train_z, profiles=self.profiles, bins=self.bins,
                              centroids=self.centroids, calibration=self.calibration)
        smoothed = self._smoother.push(scores[0])
        return [] if smoothed is None else [self._gated(smoothed)]

    def _gated(self, smoothed: np.ndarray) -> tuple[int, np.ndarray]:
        frame, motion = self._waiting.popleft()
        return frame, gated_scores(smoothed[None], self.codes, motion[None], self.model.gate)[0]


@dataclass
class TransferLabeler:
    """A finished transfer run, ready to label streams: ``stream(fps, smooth_window)`` starts one.

    What ``server.runs.pipeline.online_labeler`` returns for a transfer run, beside the encoder
    runs' ``online.OnlineLabeler``; ``needs_motion`` tells a caller to hand each model frame's
    odometry frame too (``online.stream_frames_of``)."""

    model: TransferModel
    centroids: np.ndarray
    codes: tuple[str, ...]
    device: str | torch.device | None = None
    calibration: np.ndarray | None = None  # the calibrated rule's (TransferStream)
    rule: str | None = None  # the rule its streams score by; None: "calibrated" with a calibration, else "centroid"
    train_z: np.ndarray | UnitEmbeddings | None = None  # the ds_scp rule's training vectors and SCPs
    profiles: np.ndarray | None = None
    bins: int = DEFAULT_BINS
    needs_motion = True
    _backbone: EfficientNetLite0 | None = field(default=None, repr=False)  # loaded once, shared by its streams

    def __post_init__(self) -> None:
        self.rule = default_rule(self.rule, self.calibration)
        if self.rule == "ds_scp" and self.train_z is not None:
            self.train_z = unit_embeddings(self.train_z)  # checked and normalised once, for every stream

    def stream(self, fps: float, smooth_window: int = 1, statistics: VideoStatistics | None = None,
               lookahead: int | None = None) -> TransferStream:
        """A new stream of a source at ``fps`` frames per second (``TransferStream`` says the rest)."""
        if self._backbone is None:
            self._backbone = load_backbone(resolve_device(self.device))
        return TransferStream(self.model, self.centroids, self.codes, fps, smooth_window, device=self.device,
                              lookahead=lookahead, statistics=statistics, backbone=self._backbone,
                              calibration=self.calibration, rule=self.rule, train_z=self.train_z,
                              profiles=self.profiles, bins=self.bins)
