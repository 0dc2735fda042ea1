"""A vehicle track as one position per frame: resampling, gaps, and the frame nearest a point.

The track comes from an imported CSV (``formats.trajectory``) or from visual odometry
(``odometry.visual``); the map view shows it one point per frame.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..formats.trajectory import Trajectory


def resample_to_frames(traj: Trajectory, n_frames: int) -> np.ndarray:
    """(n_frames, 2) positions, one row per frame: samples where given, linear interpolation
    across gaps, NaN before the first and after the last sample (and for samples past n_frames).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    out = np.full((n_frames, 2), np.nan, dtype=np.float64)
    if len(traj.frames) == 0 or n_frames == 0:
        return out
    first, last = int(traj.frames[0]), min(int(traj.frames[-1]), n_frames - 1)
    if first > last:
        return out
    inside = np.arange(first, last + 1)
    for axis in range(2):
        out[first : last + 1, axis] = np.interp(inside, traj.frames, traj.xy[:, axis])
    return out


def trajectory_gaps(traj: Trajectory) -> list[tuple[int, int]]:
    """Runs of frames (start, end inclusive) between the first and last sample that have no sample."""
    frames = np.asarray(traj.frames)
    if frames.size < 2:
        return []
    jumps = np.flatnonzero(np.diff(frames) > 1)
    return [(int(frames[i]) + 1, int(frames[i + 1]) - 1) for i in jumps]


def nearest_frame(traj_xy: np.ndarray, point_xy: Sequence[float] | np.ndarray) -> int:
    """Index of the row of ``traj_xy`` (N, 2) closest to ``point_xy``; NaN rows are skipped.

    With ``traj_xy = resample_to_frames(...)`` the index is the frame. Ties go to the lowest index.
    Raises ValueError on wrong shapes, a non-finite point, or when every row is NaN.
    """
    xy = np.asarray(traj_xy, dtype=np.float64)
    point = np.asarray(point_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"traj_xy: expected shape (N, 2), got {xy.shape}")
    if point.shape != (2,) or not np.all(np.isfinite(point)):
        raise ValueError(f"point_xy: expected two finite numbers, got {point_xy!r}")
    d2 = np.sum((xy - point) ** 2, axis=1)
    d2[~np.isfinite(d2)] = np.inf
    if xy.shape[0] == 0 or not np.isfinite(d2).any():
        raise ValueError("traj_xy: no finite position to pick from")
    return int(np.argmin(d2))
