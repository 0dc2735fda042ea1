"""The ``transfer`` preset: a frozen ImageNet backbone and the car's motion, no network trained.

Per video, once (and cached by ``server.runs.pipeline``): ``raw_features`` runs the backbone
(``annotator.method.backbone``) on every ``stride``-th model frame and the visual odometry
(``annotator.odometry.visual``) on the same frames, giving appearance (N, 2560) and motion
(N, 2) rows for every frame.

Per run, in well under a second: ``fit_transfer`` fits the training video's ``FeatureSpace``
(``annotator.method.features``), and ``TransferModel.embed`` turns any video's raw features into
unit vectors z, which the rest of the pipeline treats like an encoder's embeddings: class
centroids from the anchor segments, nearest centroid, smoothing, S̃, similarity on the map.

The motion gate (``MotionGate``): where the anchors show one category to be about turning, i.e.
a threshold on the odometry's |heading rate| tells that category's reference frames from the
rest with a balanced accuracy of at least ``TransferConfig.motion_gate`` on the training video,
the threshold decides that category alone and the centroids decide among the others
(``gated_scores``, after the smoothing). Nothing names a category: the gate is learned from the
anchors, and its fit also finds how late the driver marked them (``lag_frames``), so the threshold
sits where the turns are rather than on the slow tail each late anchor adds (docs/method.md 5d).

With ``TransferConfig.ahead_weight`` > 0 (1, the default) the backbone also looks at the lane ahead
(``backbone.lane_ahead_view``, ``ahead_appearance``): those columns follow the frame's
(``with_ahead``), get principal axes of their own, and join the vector times the weight; the
fitted axes are one block-diagonal matrix, so every reader of them takes both views at once.

The checkpoint (``checkpoint.pt``, atomic) holds the config, the fitted axes and the anchors.
Why not the paper's trained encoder: on a drive it never saw, the encoders trained from one drive's
anchors label little better than a constant (issue 14), and they need ~20 minutes of training on
a CPU without AMX; docs/method.md section 7 has the measurements.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..core.anchors import Anchor, reference_labels
from ..core.atomic import write_atomically
from ..core.errors import UserError
from .backbone import FEATURE_DIM, backbone_features, lane_ahead_view, load_backbone
from .labelling import labels_from_scores, smooth_over_time
from .features import FeatureError, FeatureSpace, interpolate_rows, motion_features, sample_frames, standardise
from .train import PRECISIONS, autocast_for, read_versioned, save_checkpoint

CHECKPOINT_FORMAT = "scenemark.transfer-checkpoint"
CHECKPOINT_VERSION = 3  # 2: the motion gate (a version-1 checkpoint reads as one without a gate); 3: ahead_weight
READABLE_VERSIONS = (1, 2, 3)
FEATURES_VERSION = 1  # bump when raw_features changes, so stale caches are not reused

Progress = Callable[[int, int], None]  # done, total


class TransferError(UserError):
    """A transfer checkpoint or feature file that is not ours, or anchors it cannot be fitted on."""


@dataclass(frozen=True)
class RawFeatures:
    """A video's anchor-independent features, one row per frame."""

    appearance: np.ndarray  # (N, FEATURE_DIM) float32; (N, 2 * FEATURE_DIM) with the lane ahead after it (with_ahead)
    motion: np.ndarray  # (N, 2) float32: heading rate (deg/s, left positive), speed (odometry units/s)
    stride: int  # the backbone and odometry looked at every stride-th frame

    @property
    def n_frames(self) -> int:
        """Frames covered."""
        return int(self.appearance.shape[0])


def raw_features(
    model_frames: np.ndarray,
    odometry_frames,
    fps: float,
    stride: int,
    *,
    progress: Progress | None = None,
    device: str | torch.device = "cpu",
    precision: str = "auto",
) -> RawFeatures:
    """Backbone features of uint8 (N, S, S, 3) ``model_frames`` at every ``stride``-th frame and the
    odometry's motion over ``odometry_frames`` (anything ``estimate_trajectory`` reads: a FrameCache,
    an array, frames), both filled in for every frame. ``progress(done, total)`` counts the
    backbone's frames, then the odometry's. ``precision`` as in training: "auto" runs the backbone
    in bf16 where the CPU has AMX or AVX512-BF16 (or on CUDA), fp32 elsewhere (bench/train_step.py
    measures both: about 2x on an AMX box, features agreeing to a cosine of 0.999)."""
    from ..odometry.visual import estimate_trajectory  # cv2's tracker; only this preset needs it here

    n = int(model_frames.shape[0])
    picked = sample_frames(n, stride)
    appearance = _backbone_rows(model_frames, picked, None, device, precision,
                                None if progress is None else (lambda done: progress(done, len(picked) + n)))

    def odometry_progress(done: int, total: int | None) -> None:
        if progress is not None:
            progress(len(picked) + min(done, n), len(picked) + n)

    track = estimate_trajectory(odometry_frames, fps, step=stride, progress=odometry_progress)
    if track.n_frames != n:
        raise FeatureError(f"the odometry saw {track.n_frames} frames, the model frames are {n}")
    motion = motion_features(track.heading, track.xy, fps)
    return RawFeatures(interpolate_rows(picked, appearance, n), motion, int(stride))


def ahead_appearance(
    model_frames: np.ndarray,
    stride: int,
    *,
    progress: Progress | None = None,
    device: str | torch.device = "cpu",
    precision: str = "auto",
) -> np.ndarray:
    """float32 (N, FEATURE_DIM): the backbone's features of the lane ahead
    (``backbone.lane_ahead_view``) at the frames ``raw_features`` looks at, filled in for every
    frame as its appearance is. A run with ``ahead_weight`` > 0 takes them beside the appearance
    (``with_ahead``)."""
    n = int(model_frames.shape[0])
    picked = sample_frames(n, stride)
    rows = _backbone_rows(model_frames, picked, lane_ahead_view, device, precision,
                          None if progress is None else (lambda done: progress(done, len(picked))))
    return interpolate_rows(picked, rows, n)


def _backbone_rows(model_frames: np.ndarray, picked: np.ndarray, view: Callable[[np.ndarray], np.ndarray] | None,
                   device: str | torch.device, precision: str, done: Callable[[int], None] | None) -> np.ndarray:
    """(len(picked), FEATURE_DIM) backbone features of the ``picked`` model frames (through ``view``
    first, if given), 32 frames read at a time; ``done(frames so far)`` after each batch."""
    backbone = load_backbone(device)
    out = np.empty((len(picked), FEATURE_DIM), np.float32)
    batch = 32
    for start in range(0, len(picked), batch):
        frames = np.asarray(model_frames[picked[start:start + batch]])
        with autocast_for(torch.device(device), precision):
            out[start:start + len(frames)] = backbone_features(backbone, frames if view is None else view(frames), device=device)
        if done is not None:
            done(start + len(frames))
    return out


def with_ahead(raw: RawFeatures, ahead: np.ndarray) -> RawFeatures:
    """``raw`` with the lane-ahead features (``ahead_appearance``: one row per frame, as many
    columns as its appearance) after its appearance columns: what a run with ``ahead_weight`` > 0
    fits and embeds."""
    ahead = np.asarray(ahead, dtype=np.float32)
    if ahead.shape != raw.appearance.shape:
        raise TransferError(f"lane-ahead features: expected {raw.appearance.shape} like the appearance, got {ahead.shape}")
    return RawFeatures(np.concatenate([raw.appearance, ahead], axis=1), raw.motion, raw.stride)


def save_raw_features(path: str | os.PathLike, raw: RawFeatures) -> Path:
    """The raw features as .npz, written atomically."""
    return write_atomically(Path(path), lambda f: np.savez(
        f, version=FEATURES_VERSION, appearance=raw.appearance, motion=raw.motion, stride=raw.stride))


def load_raw_features(path: str | os.PathLike) -> RawFeatures | None:
    """Features saved by ``save_raw_features``; None when absent or of another version (recompute)."""
    try:
        with np.load(path) as f:
            if int(f["version"]) != FEATURES_VERSION:
                return None
            return RawFeatures(f["appearance"], f["motion"], int(f["stride"]))
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # a damaged file is recomputed
        return None


def save_ahead_features(path: str | os.PathLike, rows: np.ndarray) -> Path:
    """The lane-ahead features (``ahead_appearance``) as .npz, written atomically."""
    return write_atomically(Path(path), lambda f: np.savez(f, version=FEATURES_VERSION, ahead=np.asarray(rows, np.float32)))


def load_ahead_features(path: str | os.PathLike) -> np.ndarray | None:
    """Features saved by ``save_ahead_features``; None when absent or of another version (recompute)."""
    try:
        with np.load(path) as f:
            if int(f["version"]) != FEATURES_VERSION:
                return None
            return f["ahead"]
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # a damaged file is recomputed
        return None


_SAVED_ARRAYS = {"appearance": ("appearance", "motion", "stride"), "ahead": ("ahead",)}


def saved_feature_rows(path: str | os.PathLike, key: str) -> int | None:
    """How many rows the ``key`` array ("appearance" or "ahead") of a features file of this
    version holds, read from the file's headers alone; None when the file is absent, unreadable,
    of another version or lacks an array its loader needs. A cheap check (a 36,924-frame video's
    features are about 380 MB) of what ``load_raw_features`` / ``load_ahead_features`` would load."""
    if key not in _SAVED_ARRAYS:
        raise ValueError(f"key: expected one of {tuple(_SAVED_ARRAYS)}, got {key!r}")
    try:
        with zipfile.ZipFile(path) as z:
            if not {f"{name}.npy" for name in ("version", *_SAVED_ARRAYS[key])} <= set(z.namelist()):
                return None
            with z.open("version.npy") as f:
                if int(np.lib.format.read_array(f)) != FEATURES_VERSION:
                    return None
            with z.open(f"{key}.npy") as f:
                # Header 1.0, else 2.0's layout (3.0 differs only in its text's encoding, which
                # a float array's header never needs).
                one = np.lib.format.read_magic(f) == (1, 0)
                shape = (np.lib.format.read_array_header_1_0 if one else np.lib.format.read_array_header_2_0)(f)[0]
    except (OSError, zipfile.BadZipFile, KeyError, ValueError, TypeError):
        return None
    return int(shape[0]) if len(shape) == 2 else None


@dataclass(frozen=True)
class TransferConfig:
    """What a transfer run fits (stored in its checkpoint)."""

    components: int = 32  # principal axes of the training video's appearance kept
    motion_weight: float = 3.0  # weight of |heading rate| / 8 deg/s and speed / median against them
    precision: str = "auto"  # the backbone's: bf16 where the CPU has it fast (train.resolve_precision), else fp32
    motion_gate: float = 0.9  # training balanced accuracy a |heading rate| threshold needs to decide a category; > 1: never
    gate_max_lag_s: float = 1.5  # the gate's fit tries the anchors moved up to this much earlier (a driver marks late); 0: as marked
    ahead_weight: float = 1.0  # > 0: a second look at the lane ahead (backbone.lane_ahead_view), its own axes, this weight; 0: none

    def __post_init__(self) -> None:
        if not 0 <= self.motion_gate:
            raise TransferError(f"TransferConfig.motion_gate must be a balanced accuracy >= 0 (above 1 turns the gate off), "
                                f"got {self.motion_gate!r}")
        if int(self.components) != self.components or self.components < 1:
            raise TransferError(f"TransferConfig.components must be an integer >= 1, got {self.components!r}")
        if not 0 <= self.gate_max_lag_s <= 10:
            raise TransferError(f"TransferConfig.gate_max_lag_s must be 0..10 seconds, got {self.gate_max_lag_s!r}")
        if not self.motion_weight >= 0:
            raise TransferError(f"TransferConfig.motion_weight must be >= 0, got {self.motion_weight!r}")
        if not self.ahead_weight >= 0:
            raise TransferError(f"TransferConfig.ahead_weight must be >= 0 (0: no look at the lane ahead), got {self.ahead_weight!r}")
        if self.precision not in PRECISIONS:
            raise TransferError(f"TransferConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")


@dataclass(frozen=True)
class MotionGate:
    """"|heading rate| above ``min_rate`` deg/s means ``label``", learned from a training video."""

    label: str
    min_rate: float  # deg/s, on the odometry's 1 s centred mean (RawFeatures.motion[:, 0])
    balanced_accuracy: float  # of the threshold on the training video's reference frames (anchors moved by lag_frames)
    lag_frames: int = 0  # how late the anchors were found to be: the fit read them this many frames earlier

    def applies(self, motion: np.ndarray) -> np.ndarray:
        """(N,) bool: the frames whose |heading rate| exceeds the threshold."""
        return np.abs(np.asarray(motion)[:, 0]) > self.min_rate


GATE_THRESHOLDS = np.linspace(0.05, 0.95, 91)  # quantiles of the training video's |rate| tried
GATE_MIN_FRAMES = 5  # a category needs this many reference frames to be gated


def anchors_moved_earlier(anchors: Sequence[Anchor], frames: int) -> list[Anchor]:
    """``anchors`` each ``frames`` earlier (none before frame 0; of two that land on one frame, the
    later-marked one stays): where a driver who marks ``frames`` late meant them."""
    moved: dict[int, Anchor] = {}
    for a in sorted(anchors, key=lambda a: a.frame):
        frame = max(0, int(a.frame) - int(frames))
        moved[frame] = Anchor(frame, a.label)
    return [moved[f] for f in sorted(moved)]


def fit_motion_gate(motion: np.ndarray, anchors: Sequence[Anchor], min_balanced: float,
                    max_lag_frames: int = 0) -> MotionGate | None:
    """The category and |heading rate| threshold that best tell that category's reference frames
    (the anchor segments) from all others, by balanced accuracy; None when the best one stays
    below ``min_balanced``.

    A driver marks a change a moment after seeing it, so the anchors are tried as marked and moved
    0..``max_lag_frames`` frames earlier, and the lag whose segments the motion separates best is
    kept (``lag_frames``): the threshold is then fitted where the turns really are, not on the
    slow tail a late anchor adds to each turn. Ties go to the smaller lag, the first label in sorted
    order and the lower threshold."""
    return fit_motion_gate_on([(motion, anchors, 1.0)], min_balanced, max_lag_frames)


def fit_motion_gate_on(videos: Sequence[tuple[np.ndarray, Sequence[Anchor], float]], min_balanced: float,
                       max_lag_frames: int = 0) -> MotionGate | None:
    """``fit_motion_gate`` over several training videos at once, each ``(motion, anchors, fps)``:
    their frames pooled, one threshold and one lag for all. The lag counts frames of the first
    video; a video at another frame rate moves its anchors by the same time."""
    if not videos:
        raise TransferError("the motion gate needs at least one training video")
    rate = np.abs(np.concatenate([np.asarray(m, dtype=np.float64)[:, 0] for m, _, _ in videos]))
    labels = sorted({a.label for _, anchors, _ in videos for a in anchors})
    first_fps = float(videos[0][2])
    best: MotionGate | None = None
    for lag in range(max(0, int(max_lag_frames)) + 1):
        ref = np.concatenate([
            reference_labels(anchors_moved_earlier(anchors, int(round(lag * fps / first_fps))), len(m), labels)
            for m, anchors, fps in videos])
        known = ref >= 0
        if not known.any():
            continue
        thresholds = np.unique(np.quantile(rate[known], GATE_THRESHOLDS))
        above = rate[known][:, None] > thresholds[None, :]  # (frames, thresholds)
        for index, label in enumerate(labels):
            member = ref[known] == index
            if member.sum() < GATE_MIN_FRAMES or member.all():
                continue
            balanced = 0.5 * (above[member].mean(axis=0) + (~above[~member]).mean(axis=0))
            k = int(np.argmax(balanced))
            if best is None or balanced[k] > best.balanced_accuracy:
                best = MotionGate(label, float(thresholds[k]), float(balanced[k]), lag)
    return best if best is not None and best.balanced_accuracy >= min_balanced else None


def gated_scores(smoothed: np.ndarray, codes: Sequence[str], motion: np.ndarray, gate: MotionGate | None) -> np.ndarray:
    """Per-frame scores (N, C), lower = closer, with the gate applied: its category scores 0 where
    the gate holds and 1 (the centroid rule's worst) elsewhere, so the argmin is the gate's
    category above the threshold and the best of the others below it. Apply after smoothing."""
    if gate is None or gate.label not in codes:
        return smoothed
    out = np.array(smoothed, dtype=np.float64, copy=True)
    out[:, list(codes).index(gate.label)] = np.where(gate.applies(motion), 0.0, 1.0)
    return out


def gated_labels(scores: np.ndarray, window: int, codes: Sequence[str], motion: np.ndarray,
                 gate: MotionGate | None) -> tuple[np.ndarray, np.ndarray]:
    """``labelling.labels_from_scores`` with the gate: (labels, the smoothed and gated scores)."""
    if gate is None:
        return labels_from_scores(scores, window)
    smoothed = gated_scores(smooth_over_time(scores, window), codes, motion, gate)
    return np.argmin(smoothed, axis=1).astype(np.int64), smoothed


@dataclass(frozen=True)
class TransferModel:
    """A fitted transfer run: it embeds any video's raw features, and its gate (if any) labels."""

    config: TransferConfig
    space: FeatureSpace
    gate: MotionGate | None = None

    def embed(self, raw: RawFeatures) -> np.ndarray:
        """Unit vectors (N, dim) float32 of a video, comparable with those of the training video."""
        if raw.appearance.shape[1] != self.space.axes.shape[0]:
            raise TransferError(f"the run embeds {self.space.axes.shape[0]} columns of appearance, the features have "
                                f"{raw.appearance.shape[1]}" + (" (it looks at the lane ahead too: with_ahead)"
                                                                if self.config.ahead_weight > 0 else ""))
        return unit_rows(self.space.vectors(raw.appearance, raw.motion))


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (N, dim) scaled to length 1, float32. A zero row (a frame at its video's mean
    appearance, standing still, or the first frame of a stream) carries no direction; it becomes
    the speed column's unit vector, the vector of a mean frame moving at the median speed."""
    v = np.asarray(v, dtype=np.float32)
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    out = (v / np.where(norms > 1e-12, norms, 1.0)).astype(np.float32)
    out[norms[:, 0] <= 1e-12] = np.eye(v.shape[1], dtype=np.float32)[-1]
    return out


def fit_transfer(raw: RawFeatures, anchors: Sequence[Anchor], config: TransferConfig, fps: float) -> TransferModel:
    """The training video's feature space and motion gate (``fps``: the video's, for the gate's
    lag search). The anchors are checked (two labels at least) but the axes come from all its
    frames: they describe the video, the anchors only name its parts."""
    return fit_transfer_on([(raw, anchors, fps)], config)


def fit_transfer_on(videos: Sequence[tuple[RawFeatures, Sequence[Anchor], float]], config: TransferConfig) -> TransferModel:
    """``fit_transfer`` over several training videos, each ``(raw features, anchors, fps)``. Each
    video's appearance is standardised by its own statistics (as every video is when embedded), and
    the principal axes are those of all their frames together: what tells scenes apart in all of
    them, not what tells one drive's places apart. The gate pools their frames too
    (``fit_motion_gate_on``; its lag counts frames of the first video). One video gives exactly
    the single-video fit."""
    if not videos:
        raise TransferError("a transfer run needs at least one training video")
    if len({a.label for _, anchors, _ in videos for a in anchors}) < 2:
        raise TransferError("the transfer preset needs anchors of at least two labels")
    for number, (raw, anchors, _) in enumerate(videos):
        if any(not 0 <= a.frame < raw.n_frames for a in anchors):
            where = "" if len(videos) == 1 else f" (training video {number + 1} of {len(videos)})"
            raise TransferError(f"an anchor lies outside the video's {raw.n_frames} frames{where}")
    if len(videos) == 1:
        appearance = videos[0][0].appearance
    else:
        appearance = np.concatenate([standardise(raw.appearance) for raw, _, _ in videos])
    width = appearance.shape[1]
    if config.ahead_weight > 0 and width % 2:
        raise TransferError(f"a run with ahead_weight > 0 needs the frame's and the lane ahead's appearance side by side "
                            f"(with_ahead), got {width} columns")
    frame_width = width // 2 if config.ahead_weight > 0 else width
    components = min(config.components, appearance.shape[0] - 1, frame_width)
    max_lag = int(round(config.gate_max_lag_s * videos[0][2]))
    gate = fit_motion_gate_on([(raw.motion, anchors, fps) for raw, anchors, fps in videos], config.motion_gate, max_lag)
    space = FeatureSpace.fit(appearance[:, :frame_width], components, config.motion_weight)
    if config.ahead_weight > 0:
        # Its own principal axes, so the frame's larger variance does not decide what of the lane
        # ahead is kept; one block-diagonal matrix, so every reader of `axes` (the stream too)
        # projects both at once: [frame axes, weight x lane-ahead axes, motion].
        ahead = FeatureSpace.fit(appearance[:, frame_width:], components, config.motion_weight).axes
        axes = np.zeros((width, space.axes.shape[1] + ahead.shape[1]))
        axes[:frame_width, :space.axes.shape[1]] = space.axes
        axes[frame_width:, space.axes.shape[1]:] = config.ahead_weight * ahead
        space = FeatureSpace(axes, space.motion_weight)
    return TransferModel(config, space, gate)


def save_transfer_checkpoint(path: str | os.PathLike, model: TransferModel, anchors: Sequence[Anchor],
                             n_frames: int) -> Path:
    """checkpoint.pt of a transfer run (torch.save through a temporary file)."""
    payload = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": asdict(model.config),
        "axes": torch.from_numpy(np.ascontiguousarray(model.space.axes)), "motion_weight": model.space.motion_weight,
        "anchors": [[int(a.frame), str(a.label)] for a in anchors], "n_frames": int(n_frames),
        "gate": None if model.gate is None else asdict(model.gate),
    }
    return save_checkpoint(Path(path), payload)


def is_transfer_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a transfer run (rather than an encoder's weights)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, pickle.UnpicklingError):  # missing, truncated, or not a torch file at all
        return False
    return isinstance(payload, dict) and payload.get("format") == CHECKPOINT_FORMAT


def load_transfer_checkpoint(path: str | os.PathLike) -> TransferModel:
    """The TransferModel saved by ``save_transfer_checkpoint``."""
    payload = read_versioned(path, CHECKPOINT_FORMAT, READABLE_VERSIONS, "transfer", TransferError)
    space = FeatureSpace(payload["axes"].numpy().astype(np.float64), float(payload["motion_weight"]))
    gate = payload.get("gate")
    config = dict(payload["config"])
    if payload["version"] < 2:  # before the motion gate: a run without one
        config["motion_gate"] = float("inf")
    if payload["version"] < 3:  # before the lane-ahead look: a run without it, whatever today's default
        config["ahead_weight"] = 0.0
    return TransferModel(TransferConfig(**config), space, None if gate is None else MotionGate(**gate))

