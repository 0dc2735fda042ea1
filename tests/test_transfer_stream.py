"""The transfer preset's stream: motion rows, running statistics and the odometry one frame at a
time, each against the offline arithmetic it stands in for (exact numbers on small inputs)."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.method.backbone import FEATURE_DIM
from annotator.method.features import FeatureSpace, motion_features, standardise
from annotator.method.transfer import RawFeatures, TransferConfig, TransferModel, unit_rows
from annotator.method.transfer_stream import (
    StreamError,
    StreamingMotion,
    TransferLabeler,
    VideoStatistics,
    _RunningStatistics,
    motion_window,
)
from annotator.odometry.visual import OdometryStep, OdometryStream, estimate_trajectory, track_from_steps


def _steps(n_frames: int, seed: int = 0) -> list[OdometryStep]:
    """Keyframe steps of 1-6 frames over ``n_frames``: turns, straights, steps without a ground
    speed (NaN length), lost steps, a still one, and a long stop with no keyframe at the end."""
    rng = np.random.default_rng(seed)
    steps, frame = [], 0
    while True:
        frames = int(rng.integers(1, 7))
        if frame + frames >= n_frames - 25:  # the last 25 frames: no keyframe (a car standing)
            return steps
        frame += frames
        kind = rng.choice(["pose"] * 8 + ["lost", "still"])
        yaw = float(rng.normal(0, 0.05)) if kind == "pose" else (0.0 if kind == "still" else float("nan"))
        length = float(rng.uniform(0.2, 1.5)) * frames if kind == "pose" and rng.random() > 0.3 else (
            0.0 if kind == "still" else float("nan"))
        steps.append(OdometryStep(frame, frames, str(kind), yaw, length, 0.5))


def _offline_motion(steps: list[OdometryStep], n: int, fps: float) -> np.ndarray:
    xy, heading, _, _ = track_from_steps(steps, n)
    return motion_features(heading, xy, fps)


@pytest.mark.parametrize("fps", [10.0, 15.0, 30.0])
def test_motion_rows_of_a_finished_stream_equal_the_offline_ones(fps) -> None:
    n = 400
    steps = _steps(n, seed=int(fps))
    by_frame = {s.frame: s for s in steps}
    motion = StreamingMotion(fps)
    for k in range(n):
        motion.push(by_frame.get(k))
    offline = _offline_motion(steps, n, fps)
    rows = np.stack([motion.row(t) for t in range(n)])
    assert np.allclose(rows, offline, rtol=0, atol=1e-4)
    assert (rows[-8:] == 0).all()  # the standing car at the end: still, as offline


def test_motion_rows_made_during_the_stream_are_final_once_the_lookahead_holds_every_step() -> None:
    fps, n = 10.0, 300
    steps = _steps(n, seed=3)
    by_frame = {s.frame: s for s in steps}
    offline = _offline_motion(steps, n, fps)
    _, after = motion_window(fps)
    lookahead = after + 1 + 6 * 5  # the next keyframe and the speed median's four usable steps after it
    motion, rows = StreamingMotion(fps), {}
    for k in range(n):
        motion.push(by_frame.get(k))
        t = k - lookahead
        if t >= 0:
            rows[t] = motion.row(t)
            motion.drop_before(t + 1)
    last_step = steps[-1].frame
    final = [t for t in rows if t + after + 1 + 30 <= last_step]
    assert len(final) > 200
    assert np.allclose(np.stack([rows[t] for t in final]), offline[final], rtol=0, atol=1e-4)


def test_dropping_old_steps_never_changes_a_later_row() -> None:
    fps, n = 10.0, 3000
    steps = _steps(n, seed=5)
    by_frame = {s.frame: s for s in steps}
    kept, dropped = StreamingMotion(fps), StreamingMotion(fps)
    for k in range(n):
        kept.push(by_frame.get(k))
        dropped.push(by_frame.get(k))
        if k >= 40:
            dropped.drop_before(k - 40)
            if k % 97 == 0:
                assert np.array_equal(kept.row(k - 40), dropped.row(k - 40))
    assert len(dropped._steps) < len(kept._steps) // 2  # it did forget


def test_streaming_motion_refuses_frames_it_has_not_seen_and_misplaced_steps() -> None:
    motion = StreamingMotion(10.0)
    motion.push(None)
    with pytest.raises(StreamError, match="frame 1: expected one of the 1 frames"):
        motion.row(1)
    with pytest.raises(StreamError, match="ending at frame 5 was pushed as frame 1"):
        motion.push(OdometryStep(5, 5, "pose", 0.0, 1.0, 1.0))
    with pytest.raises(StreamError, match="positive frame rate"):
        StreamingMotion(0.0)


def test_running_statistics_equal_numpy_over_the_rows_so_far() -> None:
    rows = np.random.default_rng(0).normal(size=(50, 4))
    stats = _RunningStatistics(4)
    for k, row in enumerate(rows, start=1):
        stats.add_row(row)
        stats.add_speed(-row[0])
        assert np.allclose(stats.mean, rows[:k].mean(0)) and np.allclose(stats.sd, rows[:k].std(0))
        assert stats.median_speed == pytest.approx(np.median(np.abs(rows[:k, 0])))
    expected = standardise(rows)
    assert np.allclose((rows - stats.mean) / stats.sd, expected)


def test_the_running_median_speed_keeps_a_bounded_recent_window() -> None:
    speeds = np.random.default_rng(3).uniform(0, 10, 40)
    stats = _RunningStatistics(1, speed_frames=7)
    for k, v in enumerate(speeds, start=1):
        stats.add_speed(v)
        assert stats.median_speed == pytest.approx(np.median(speeds[max(0, k - 7):k]))
    assert len(stats._speeds) == 7


def test_video_statistics_are_those_the_feature_space_standardises_by() -> None:
    rng = np.random.default_rng(1)
    raw = RawFeatures(rng.normal(size=(20, 6)).astype(np.float32), rng.normal(size=(20, 2)).astype(np.float32), 1)
    stats = VideoStatistics.of(raw)
    a = raw.appearance.astype(np.float64)
    assert np.allclose((a - stats.mean) / stats.sd, standardise(a))
    assert stats.median_speed == pytest.approx(float(np.median(np.abs(raw.motion[:, 1]))))


def test_the_odometry_one_frame_at_a_time_gives_the_offline_track() -> None:
    # A textured scene sliding and turning: enough corners and parallax for real steps.
    rng = np.random.default_rng(2)
    world = (rng.random((400, 800)) * 255).astype(np.uint8)
    frames = [np.ascontiguousarray(world[60 + k // 3: 60 + k // 3 + 180, 100 + 2 * k: 100 + 2 * k + 320]) for k in range(60)]
    offline = estimate_trajectory(frames, 10.0, step=2)
    stream = OdometryStream(10.0, step=2)
    completed = [s for s in (stream.push(f) for f in frames) if s is not None]
    online = stream.result()
    assert completed == stream.steps and len(completed) > 5
    assert np.array_equal(online.xy, offline.xy) and np.array_equal(online.heading, offline.heading)
    assert online.notes == offline.notes


def test_a_zero_vector_becomes_the_mean_moving_frame_and_others_keep_their_direction() -> None:
    v = np.array([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0]], np.float32)
    z = unit_rows(v)
    assert np.allclose(z, [[0.6, 0.0, 0.8], [0.0, 0.0, 1.0]]) and z.dtype == np.float32


@pytest.mark.parametrize("frames", [1, 2, 5])
def test_a_stream_of_a_few_frames_labels_each_of_them(frames) -> None:
    rng = np.random.default_rng(frames)
    space = FeatureSpace(rng.normal(size=(FEATURE_DIM, 4)) / 50, 3.0)
    centroids = rng.normal(size=(3, space.dim))
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    stream = TransferLabeler(TransferModel(TransferConfig(precision="fp32", ahead_weight=0.0), space), centroids,
                            ("SR", "TR", "AT")).stream(10.0, 5)
    got = []
    for _ in range(frames):
        got += stream.push(rng.integers(0, 256, (224, 224, 3), dtype=np.uint8), rng.integers(0, 256, (90, 160), dtype=np.uint8))
    got += stream.finish()
    assert [f for f, _ in got] == list(range(frames))
    assert all(s.shape == (3,) and np.isfinite(s).all() for _, s in got)
    with pytest.raises(StreamError, match="expected a uint8 \\(H, W, 3\\) RGB model frame"):
        stream.push(np.zeros((224, 224), np.uint8), np.zeros((90, 160), np.uint8))
