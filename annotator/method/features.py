"""Per-frame feature vectors of the ``transfer`` preset: what a frame looks like, and how the car moves.

A video's *raw* features are computed once (``server.runs.pipeline`` caches them beside the frame
cache) and are independent of any anchors:

- ``appearance`` (N, backbone.FEATURE_DIM): the frozen ImageNet backbone's features of every
  frame (computed every ``stride``-th frame and linearly interpolated between: scene categories
  change over seconds, not frames);
- ``motion`` (N, 2): the visual odometry's heading rate in degrees per second and its speed (in
  the odometry's unknown scale), both averaged over a centred ``MOTION_WINDOW_SECONDS``.

Turning is motion, not appearance: on the MetaDrive drives the odometry's heading rate correlates
with the simulator's at 0.93-0.99, while frozen appearance features learnt on one map do not carry
to another (docs/method.md section 7).

``FeatureSpace`` turns raw features into the vectors a run compares. It is fitted on the training
video: each video's appearance is standardised by *that video's own* mean and deviation (which
takes out most of what differs between two roads: light, colours, the camera), then projected on
the training video's first ``components`` principal axes and whitened; the motion columns are
|heading rate| / TURN_RATE_SCALE and speed / the video's median speed, times ``motion_weight``.
Everything here is a pure function of numpy arrays (torch only for a large SVD).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..core.errors import UserError

MOTION_WINDOW_SECONDS = 1.0
TURN_RATE_SCALE = 8.0  # degrees per second: a heading rate this fast counts as one unit
FEATURE_FPS = 10.0  # appearance is computed at about this rate and interpolated between
RANDOMIZED_SVD_ABOVE = 256  # matrices whose smaller side exceeds 4 k + this get the randomized SVD


class FeatureError(UserError):
    """Features of the wrong shape, or a feature space that cannot be fitted."""


def feature_stride(fps: float, per_second: float = FEATURE_FPS) -> int:
    """Every how many frames the backbone looks at a video of ``fps`` (1 at or below ``per_second``)."""
    if not fps > 0:
        raise FeatureError(f"fps: expected a positive frame rate, got {fps!r}")
    return max(1, int(round(fps / per_second)))


def sample_frames(n_frames: int, stride: int) -> np.ndarray:
    """The frames the backbone looks at: every ``stride``-th, and always the last one."""
    if n_frames < 1 or stride < 1:
        raise FeatureError(f"expected at least one frame and a stride >= 1, got {n_frames} frames, stride {stride}")
    picked = np.arange(0, n_frames, stride)
    return picked if picked[-1] == n_frames - 1 else np.append(picked, n_frames - 1)


def interpolate_rows(picked: np.ndarray, values: np.ndarray, n_frames: int) -> np.ndarray:
    """Rows known at frames ``picked`` (increasing, first 0 and last n - 1), linearly filled in between."""
    picked = np.asarray(picked)
    values = np.asarray(values, dtype=np.float32)
    if values.shape[0] != picked.shape[0] or picked[0] != 0 or picked[-1] != n_frames - 1:
        raise FeatureError(f"interpolate_rows: {picked.shape[0]} frames for {values.shape[0]} rows over {n_frames} frames")
    if picked.shape[0] == n_frames:
        return values
    upper = np.searchsorted(picked, np.arange(n_frames), side="left")
    upper = np.clip(upper, 1, picked.shape[0] - 1)
    lower = upper - 1
    span = (picked[upper] - picked[lower]).astype(np.float32)
    t = ((np.arange(n_frames) - picked[lower]) / span).astype(np.float32)[:, None]
    return (1 - t) * values[lower] + t * values[upper]


def centred_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` frames along axis 0, the ends repeating the edge values."""
    x = np.asarray(x, dtype=np.float64)
    if window <= 1 or x.shape[0] == 0:
        return x.copy()
    before, after = window // 2, window - 1 - window // 2
    padded = np.concatenate([np.repeat(x[:1], before, 0), x, np.repeat(x[-1:], after, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(x[:1]), padded]), axis=0)
    return (c[window:] - c[:-window]) / window


def motion_features(heading_rad: np.ndarray, xy: np.ndarray, fps: float,
                    window_seconds: float = MOTION_WINDOW_SECONDS) -> np.ndarray:
    """(N, 2) float32: heading rate (degrees per second, left positive) and speed (units per second),
    each averaged over a centred window of ``window_seconds``, from a track's headings and positions."""
    heading = np.asarray(heading_rad, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    if heading.ndim != 1 or xy.shape != (heading.shape[0], 2) or heading.shape[0] < 2:
        raise FeatureError(f"motion_features: expected N >= 2 headings and (N, 2) positions, got {heading.shape} and {xy.shape}")
    rate = np.degrees(np.gradient(np.nan_to_num(heading))) * fps
    step = np.linalg.norm(np.diff(np.nan_to_num(xy), axis=0), axis=1)
    speed = np.concatenate([step[:1], step]) * fps
    window = max(1, int(round(window_seconds * fps)))
    return centred_mean(np.stack([rate, speed], axis=1), window).astype(np.float32)


def standardise(x: np.ndarray) -> np.ndarray:
    """Each column minus its mean over the video, divided by its deviation (constant columns -> 0)."""
    x = np.asarray(x, dtype=np.float64)
    sd = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(sd > 1e-8, sd, 1.0)


@dataclass(frozen=True)
class FeatureSpace:
    """The training video's principal axes and the weights that make raw features comparable vectors."""

    axes: np.ndarray  # (D_appearance, components): projection and whitening in one matrix
    motion_weight: float

    @property
    def dim(self) -> int:
        """Length of one frame's vector: the components plus the two motion columns."""
        return int(self.axes.shape[1]) + 2

    @classmethod
    def fit(cls, appearance: np.ndarray, components: int, motion_weight: float) -> "FeatureSpace":
        """Fitted on the training video's appearance (N, D): its first ``components`` principal axes."""
        a = standardise(_checked(appearance, "appearance"))
        if not 1 <= components <= min(a.shape):
            raise FeatureError(f"components: expected 1 to {min(a.shape)} for {a.shape[0]} frames of {a.shape[1]} features, "
                               f"got {components}")
        if not motion_weight >= 0:
            raise FeatureError(f"motion_weight: expected a number >= 0, got {motion_weight!r}")
        singular, axes = principal_axes(a, components)
        scale = singular / np.sqrt(a.shape[0])
        return cls(axes / np.where(scale > 1e-8, scale, 1.0), float(motion_weight))

    def vectors(self, appearance: np.ndarray, motion: np.ndarray) -> np.ndarray:
        """(N, dim) float32 vectors of one video (any video: each is standardised by its own statistics)."""
        a = standardise(_checked(appearance, "appearance"))
        m = np.asarray(motion, dtype=np.float64)
        if a.shape[1] != self.axes.shape[0] or m.shape != (a.shape[0], 2):
            raise FeatureError(f"expected (N, {self.axes.shape[0]}) appearance and (N, 2) motion, got {a.shape} and {m.shape}")
        median_speed = float(np.median(np.abs(m[:, 1])))
        moving = np.stack([np.abs(m[:, 0]) / TURN_RATE_SCALE, m[:, 1] / (median_speed if median_speed > 1e-8 else 1.0)], 1)
        return np.concatenate([a @ self.axes, self.motion_weight * moving], axis=1).astype(np.float32)


def principal_axes(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest singular values of the (centred) ``x`` (N, D) and their right singular vectors
    (D, k). Small matrices get the exact SVD; large ones torch's randomized one (Halko et al.),
    seeded so a video always gets the same axes: for 2700 x 2560 frames of features the exact SVD
    took 47 s on the loaded 2-core box, the randomized 0.4 s, and on two drives' real features its
    top 32 singular values and axes matched the exact ones to 5 decimals."""
    if min(x.shape) <= 4 * k + RANDOMIZED_SVD_ABOVE:
        _, singular, vt = np.linalg.svd(x, full_matrices=False)
        return singular[:k], vt[:k].T
    with torch.random.fork_rng():  # leave the caller's random stream alone
        torch.manual_seed(0)
        _, singular, v = torch.svd_lowrank(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)), q=k + 32, niter=6)
    return singular[:k].numpy(), v[:, :k].numpy()


def _checked(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[0] < 2 or not np.isfinite(x).all():
        raise FeatureError(f"{name}: expected a finite (N >= 2, D) array, got shape {x.shape}")
    return x
