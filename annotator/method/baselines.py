"""Baselines that learn nothing: label a frame like the nearest anchor-window frame.

The learned method trains on windows [k_i, k_i + delta] after each anchor. These baselines use the
same windows and the same labels but no learning: each query frame takes the label of the
training-window frame nearest to it in a fixed, raw feature space, either

- ``"pixels"``: the frame shrunk to a tiny colour image (default 16x9) with area averaging, or
- ``"hist"``: a joint RGB colour histogram (default 4x4x4 bins, normalised to sum 1),

with Euclidean distance. They measure how much of a task raw appearance already solves: a
dataset on which they do well does not need semantics.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import cv2
import numpy as np

from ..core.anchors import Anchor, sorted_anchors, window_bounds
from ..core.errors import ScenemarkError

FEATURES = ("pixels", "hist")


class BaselineInputError(ScenemarkError, ValueError):
    """Frames, anchors or options handed to a baseline are not what it expects."""


def _check_frames(name: str, frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise BaselineInputError(f"{name}: expected a (N, H, W, 3) uint8 array, got {frames.dtype} {frames.shape}")
    if len(frames) == 0:
        raise BaselineInputError(f"{name}: no frames")
    return frames


def anchor_windows(anchors: Iterable[Anchor], n_frames: int, delta: int) -> list[tuple[int, int, str]]:
    """Windows (first, last inclusive, label): [k_i, k_i + delta], cut before the next anchor and
    at the end of the video."""
    if delta < 0:
        raise BaselineInputError(f"delta {delta}: expected an integer >= 0")
    ordered = sorted_anchors(anchors)
    for a in ordered:
        if not 0 <= a.frame < n_frames:
            raise BaselineInputError(f"anchor at frame {a.frame} is outside the training frames (0..{n_frames - 1})")
    bounds = window_bounds([a.frame for a in ordered], n_frames, delta)
    return [(first, last, a.label) for (first, last), a in zip(bounds, ordered)]


def frame_features(frames: np.ndarray, feature: str = "pixels", pixel_size: tuple[int, int] = (16, 9),
                   hist_bins: int = 4) -> np.ndarray:
    """Raw features per frame, (N, D) float64: tiny image (``pixel_size`` = width, height; values
    0..1) or a joint RGB histogram of ``hist_bins`` per channel (each row sums to 1)."""
    frames = _check_frames("frames", frames)
    if feature == "pixels":
        w, h = pixel_size
        if w < 1 or h < 1:
            raise BaselineInputError(f"pixel_size {pixel_size}: expected positive (width, height)")
        out = np.empty((len(frames), h * w * 3), dtype=np.float64)
        for i, f in enumerate(frames):
            small = f if f.shape[:2] == (h, w) else cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
            out[i] = small.reshape(-1) / 255.0
        return out
    if feature == "hist":
        if not 1 <= hist_bins <= 64:
            raise BaselineInputError(f"hist_bins {hist_bins}: expected 1..64")
        q = (frames.reshape(len(frames), -1, 3).astype(np.int64) * hist_bins) // 256  # bin per channel
        code = (q[..., 0] * hist_bins + q[..., 1]) * hist_bins + q[..., 2]
        n_bins = hist_bins ** 3
        counts = np.stack([np.bincount(c, minlength=n_bins) for c in code]).astype(np.float64)
        return counts / counts.sum(axis=1, keepdims=True)
    raise BaselineInputError(f"feature {feature!r}: expected one of {FEATURES}")


def nearest_rows(queries: np.ndarray, references: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Index of the nearest reference row (Euclidean) for every query row; ties go to the lowest index."""
    ref_sq = np.einsum("ij,ij->i", references, references)
    out = np.empty(len(queries), dtype=np.int64)
    for start in range(0, len(queries), chunk):
        q = queries[start : start + chunk]
        # |q - r|^2 up to the |q|^2 term, which does not change the argmin.
        d = ref_sq[None, :] - 2.0 * (q @ references.T)
        out[start : start + chunk] = np.argmin(d, axis=1)
    return out


def nearest_window_baseline(train_frames: np.ndarray, anchors: Iterable[Anchor], codes: Sequence[str],
                            query_frames: np.ndarray, delta: int, feature: str = "pixels",
                            pixel_size: tuple[int, int] = (16, 9), hist_bins: int = 4) -> np.ndarray:
    """Label every query frame (index into ``codes``, int64) with the label of the nearest frame
    of the anchor windows [k_i, k_i + delta] of ``train_frames``."""
    train_frames = _check_frames("train_frames", train_frames)
    query_frames = _check_frames("query_frames", query_frames)
    index = {c: i for i, c in enumerate(codes)}
    windows = anchor_windows(anchors, len(train_frames), delta)
    if not windows:
        raise BaselineInputError("anchors: expected at least one anchor")
    frame_ids, labels = [], []
    for first, last, label in windows:
        if label not in index:
            raise BaselineInputError(f"anchor at frame {first}: unknown label {label!r}; expected one of {list(codes)}")
        frame_ids.extend(range(first, last + 1))
        labels.extend([index[label]] * (last - first + 1))
    train = frame_features(train_frames[np.asarray(frame_ids)], feature, pixel_size, hist_bins)
    query = frame_features(query_frames, feature, pixel_size, hist_bins)
    return np.asarray(labels, dtype=np.int64)[nearest_rows(query, train)]
