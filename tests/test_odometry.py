"""Monocular visual odometry: alignment and error measures on tiny tracks, and VO on clips rendered
here with a true pinhole camera (textured ground plane and boxes), plus one synthetic-drive turn."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from annotator.odometry.visual import (
    OdometryError,
    TurnCheck,
    default_focal_px,
    estimate_trajectory,
    shape_error,
    similarity_align,
    track_length,
    turn_agreement,
)

CAMERA_HEIGHT_M = 1.45


@dataclass(frozen=True)
class PinholeClip:
    """Grey frames of a drive through a static 3-D scene, with the camera's true path."""

    frames: np.ndarray  # (N, H, W) uint8
    xy: np.ndarray  # (N, 2) metres; x = the first view direction, y = to its left
    heading: np.ndarray  # (N,) radians, counter-clockwise (left turns positive)
    focal_px: float
    turns: list[tuple[int, int]]  # (start, end) frames of each turn


def camera_path(n: int, fps: float, speed: float, turn: tuple[int, int], turn_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(xy, heading) of a car at constant ``speed`` turning by ``turn_deg`` evenly over frames turn[0]..turn[1]."""
    rate = np.zeros(n)
    rate[turn[0] : turn[1] + 1] = math.radians(turn_deg) / (turn[1] - turn[0] + 1)
    heading = np.concatenate([[0.0], np.cumsum(rate[:-1])])
    mid = heading[:-1] + 0.5 * rate[:-1]  # the car moves along the chord of each step's arc
    step = speed / fps
    xy = np.zeros((n, 2))
    xy[1:, 0] = np.cumsum(step * np.cos(mid))
    xy[1:, 1] = np.cumsum(step * np.sin(mid))
    return xy, heading


def render_pinhole_clip(n: int = 75, fps: float = 15.0, speed: float = 6.0, turn: tuple[int, int] = (25, 60),
                        turn_deg: float = 60.0, width: int = 320, height: int = 180, seed: int = 0) -> PinholeClip:
    """A true pinhole rendering (focal 0.6 width, principal point at the centre, no lens distortion).

    World: camera frame of frame 0 (x right, y down, z forward); a textured ground plane 1.45 m
    below the camera, drawn with its plane-to-image homography, and textured boxes 5-9 m either
    side of the path, their faces drawn far to near with their own homographies (a face with a
    corner closer than 0.5 m is left out). The sky beyond 60 m is flat grey.
    """
    rng = np.random.default_rng(seed)
    xy, heading = camera_path(n, fps, speed, turn, turn_deg)
    f = 0.6 * width
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    res, side = 0.05, 2400  # ground texture: 5 cm texels, 120 m square
    coarse = rng.integers(0, 256, (side // 16, side // 16)).astype(np.float32)
    fine = rng.integers(0, 256, (side // 4, side // 4)).astype(np.float32)
    ground = 0.6 * cv2.resize(coarse, (side, side), interpolation=cv2.INTER_CUBIC)
    ground += 0.4 * cv2.resize(fine, (side, side), interpolation=cv2.INTER_CUBIC)
    ground = np.clip(ground, 0, 255).astype(np.uint8)
    centre_x, centre_y = xy.mean(axis=0)
    x0, z0 = -centre_y - side * res / 2, centre_x - side * res / 2  # world x = -map y, world z = map x
    boxes = []
    for j in range(0, n, 3):
        for sign in (-1, 1):
            lateral = sign * rng.uniform(5.0, 9.0)
            hd = heading[j]
            px, py = xy[j] + lateral * np.array([math.sin(hd), -math.cos(hd)]) + rng.uniform(-1, 1, 2)
            texture = cv2.resize(rng.integers(0, 256, (8, 8)).astype(np.uint8), (64, 64), interpolation=cv2.INTER_CUBIC)
            boxes.append((np.array([-py, 0.0, px]), rng.uniform(1.0, 2.5), rng.uniform(1.5, 5.0), texture))
    frames = np.empty((n, height, width), np.uint8)
    sky_rows = int(math.ceil(height / 2 + f * CAMERA_HEIGHT_M / 60.0))
    texture_corners = np.array([[0, 63], [63, 63], [63, 0], [0, 0]], np.float32)
    for j in range(n):
        hd = heading[j]
        r_wc = np.array([[math.cos(hd), 0, -math.sin(hd)], [0, 1, 0], [math.sin(hd), 0, math.cos(hd)]])
        cam = np.array([-xy[j, 1], 0.0, xy[j, 0]])
        plane = np.array([[res, 0, x0], [0, 0, CAMERA_HEIGHT_M], [0, res, z0]])
        plane[:, 2] -= cam
        img = cv2.warpPerspective(ground, k @ r_wc.T @ plane, (width, height), flags=cv2.INTER_LINEAR)
        img[:sky_rows] = 170
        faces = []
        for centre, size, box_h, texture in boxes:
            h = size / 2
            corners = [centre + np.array([dx, 0.0, dz]) for dx, dz in ((-h, -h), (h, -h), (h, h), (-h, h))]
            for i in range(4):
                a, b = corners[i], corners[(i + 1) % 4]
                quad = np.array([a, b, b, a]) + np.array([[0, CAMERA_HEIGHT_M, 0]] * 2 + [[0, CAMERA_HEIGHT_M - box_h, 0]] * 2)
                in_cam = (quad - cam) @ r_wc
                if (in_cam[:, 2] < 0.5).any():
                    continue
                uv = in_cam @ k.T
                faces.append((float(np.linalg.norm(quad.mean(axis=0) - cam)), (uv[:, :2] / uv[:, 2:]).astype(np.float32),
                              texture))
        for _, uv, texture in sorted(faces, key=lambda item: -item[0]):
            m = cv2.getPerspectiveTransform(texture_corners, uv)
            cv2.warpPerspective(texture, m, (width, height), dst=img, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_TRANSPARENT)
        frames[j] = img
    return PinholeClip(frames, xy, heading, f, [turn])


# ---------------------------------------------------------------------------------------------
# similarity alignment, shape error, turn agreement: exact numbers on tiny tracks


def test_similarity_align_recovers_scale_rotation_translation_exactly():
    est = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 2.0]])
    angle = math.radians(30.0)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    true = 2.5 * est @ rot.T + np.array([3.0, -1.0])
    aligned, scale, rotation, translation = similarity_align(est, true)
    assert scale == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(rotation, rot, atol=1e-12)
    np.testing.assert_allclose(translation, [3.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(aligned, true, atol=1e-12)
    assert shape_error(est, true) == pytest.approx(0.0, abs=1e-12)


def test_shape_error_of_a_known_residual():
    # True track (0,0) (2,0) (4,0), length 4; the estimate bends the middle point up by 3.
    # By hand: centred est (-2,-1) (0,2) (2,-1), variance 14/3; covariance with the centred true
    # track diag(8/3, 0) -> rotation I, scale (8/3)/(14/3) = 4/7, translation (2,0) - 4/7 (2,1);
    # residuals (6/7,-4/7) (0,8/7) (-6/7,-4/7): mean square 8/7.
    true = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    est = np.array([[0.0, 0.0], [2.0, 3.0], [4.0, 0.0]])
    aligned, scale, rotation, translation = similarity_align(est, true)
    assert scale == pytest.approx(4.0 / 7.0, abs=1e-12)
    np.testing.assert_allclose(rotation, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(translation, [6.0 / 7.0, -4.0 / 7.0], atol=1e-12)
    np.testing.assert_allclose(aligned, [[6 / 7, -4 / 7], [2.0, 8 / 7], [22 / 7, -4 / 7]], atol=1e-12)
    assert shape_error(est, true) == pytest.approx(math.sqrt(8.0 / 7.0) / 4.0, abs=1e-12)
    assert track_length(true) == 4.0


def test_similarity_align_excludes_reflections():
    # A mirrored L: the best proper rotation cannot undo the mirror, so the error stays > 0.
    true = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    mirrored = true * np.array([1.0, -1.0])
    _, _, rotation, _ = similarity_align(mirrored, true)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    assert shape_error(mirrored, true) > 0.1


def test_similarity_align_of_a_point_track_gives_scale_zero():
    aligned, scale, _, translation = similarity_align(np.ones((3, 2)), np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]]))
    assert scale == 0.0
    np.testing.assert_allclose(aligned, [[1.0, 1.0]] * 3)
    np.testing.assert_allclose(translation, [1.0, 1.0])


@pytest.mark.parametrize("est, true, message", [
    (np.zeros((3, 3)), np.zeros((3, 2)), r"est_xy: expected shape \(N, 2\)"),
    (np.zeros((3, 2)), np.zeros((4, 2)), "the same number of points"),
    (np.array([[0.0, np.nan], [1.0, 1.0]]), np.zeros((2, 2)), "est_xy: expected finite"),
    (np.zeros((1, 2)), np.zeros((1, 2)), "at least 2 points"),
])
def test_alignment_rejects_bad_tracks(est, true, message):
    with pytest.raises(ValueError, match=message):
        similarity_align(est, true)


def test_shape_error_needs_a_moving_true_track():
    with pytest.raises(ValueError, match="zero length"):
        shape_error(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros((2, 2)))


def test_turn_agreement_signed_changes():
    true = np.array([0.0, 0.5, 1.0, 1.0, 0.2])
    est = np.array([0.0, 0.3, 0.6, 0.7, 0.8])
    checks = turn_agreement(est, true, [(0, 2), (3, 4)])
    assert checks[0] == TurnCheck(0, 2, 1.0, 0.6)
    assert checks[0].agrees
    assert checks[1].true_change == pytest.approx(-0.8)
    assert checks[1].est_change == pytest.approx(0.1)
    assert not checks[1].agrees
    with pytest.raises(ValueError, match=r"turn 3\.\.5: expected 0 <= start <= end < 5"):
        turn_agreement(est, true, [(3, 5)])


def test_default_focal_is_a_70_degree_view():
    assert default_focal_px(640) == pytest.approx(320.0 / math.tan(math.radians(35.0)))
    assert default_focal_px(640) == pytest.approx(457.01, abs=0.01)
    with pytest.raises(OdometryError, match="hfov_deg"):
        default_focal_px(640, 0.5)


# ---------------------------------------------------------------------------------------------
# VO on rendered clips


@pytest.fixture(scope="module")
def left_turn_clip() -> PinholeClip:
    return render_pinhole_clip()


def test_vo_on_a_pinhole_left_turn(left_turn_clip):
    clip = left_turn_clip
    result = estimate_trajectory(clip.frames, 15.0, focal_px=clip.focal_px)
    assert result.n_frames == len(clip.frames)
    (check,) = turn_agreement(result.heading, clip.heading, clip.turns)
    assert check.true_change == pytest.approx(math.radians(60.0) * 35 / 36)
    assert check.agrees and check.est_change > 0
    assert abs(check.est_change / check.true_change - 1.0) < 0.15
    error = shape_error(result.xy, clip.xy)
    assert error < 0.05  # target 0.10; measured 0.0087 here
    assert result.notes[0].startswith("scale unknown")
    assert result.held == []
    assert result.keyframe.all()  # 0.4 m a frame: every frame has enough parallax
    assert (result.n_tracked >= 100).all()
    assert np.nanmedian(result.inlier_ratio) > 0.7
    # The step length is in camera heights: 0.4 m a frame / 1.45 m, to within the triangulation's scatter.
    speed = track_length(result.xy) / (len(clip.frames) - 1)
    assert 0.4 / CAMERA_HEIGHT_M * 0.7 < speed < 0.4 / CAMERA_HEIGHT_M * 1.3


def test_vo_on_a_pinhole_right_turn_with_the_default_focal_and_step_2():
    clip = render_pinhole_clip(turn_deg=-60.0, seed=1)
    result = estimate_trajectory(list(clip.frames), 15.0, step=2)
    (check,) = turn_agreement(result.heading, clip.heading, clip.turns)
    assert check.agrees and check.est_change < 0
    # The default 70 degree focal is longer than the true 0.6 width (80 degrees): turns look smaller.
    assert 0.6 < check.est_change / check.true_change < 1.0
    assert shape_error(result.xy, clip.xy) < 0.10
    assert not result.keyframe[1::2].any()  # odd frames were skipped and interpolated
    assert result.n_tracked[1] == round(0.5 * (result.n_tracked[0] + result.n_tracked[2]))


def test_a_still_camera_stays_put_and_progress_is_reported():
    clip = render_pinhole_clip(n=4)
    frames = np.repeat(clip.frames[:1], 20, axis=0)
    seen: list[tuple[int, int | None]] = []
    result = estimate_trajectory(frames, 10.0, progress=lambda done, total: seen.append((done, total)))
    np.testing.assert_array_equal(result.xy, np.zeros((20, 2)))
    np.testing.assert_array_equal(result.heading, np.zeros(20))
    assert result.keyframe.tolist() == [True] + [False] * 19  # no parallax: no pose of their own
    assert seen == [(20, 20)]
    seen.clear()
    estimate_trajectory((f for f in np.repeat(frames, 2, axis=0)[:31]), 10.0, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(30, None), (31, 31)]  # a generator has no length until it ends


def test_lost_tracking_holds_the_previous_motion(left_turn_clip):
    clip = left_turn_clip
    noise = np.random.default_rng(5).integers(0, 256, clip.frames.shape[1:], dtype=np.uint8)
    frames = np.concatenate([clip.frames[:10], noise[None], clip.frames[11:20]])
    result = estimate_trajectory(frames, 15.0, focal_px=clip.focal_px)
    assert result.held and result.held[0][0] <= 10 <= result.held[0][1]
    assert any("tracking lost" in note for note in result.notes)
    steps = np.linalg.norm(np.diff(result.xy, axis=0), axis=1)
    assert steps[9] == pytest.approx(steps[8], rel=1e-6)  # the frame into the noise moves like the one before


def test_rgb_frames_from_a_frame_cache_like_source(left_turn_clip):
    rgb = np.repeat(left_turn_clip.frames[:30, :, :, None], 3, axis=3)

    class Cache:
        n_frames = 30

        def display_frame(self, k: int) -> np.ndarray:
            return rgb[k]

    from_cache = estimate_trajectory(Cache(), 15.0, focal_px=left_turn_clip.focal_px)
    from_grey = estimate_trajectory(left_turn_clip.frames[:30], 15.0, focal_px=left_turn_clip.focal_px)
    np.testing.assert_allclose(from_cache.xy, from_grey.xy, atol=1e-9)
    assert from_cache.frame_size == (320, 180)
    assert from_cache.focal_px == left_turn_clip.focal_px
    assert from_cache.principal_px == (160.0, 90.0)


def test_a_frame_cache_like_source_decodes_only_the_frames_the_step_looks_at(left_turn_clip):
    rgb = np.repeat(left_turn_clip.frames[:30, :, :, None], 3, axis=3)
    asked: list[int] = []

    class Cache:
        n_frames = 30

        def display_frame(self, k: int) -> np.ndarray:
            asked.append(k)
            return rgb[k]

    from_cache = estimate_trajectory(Cache(), 15.0, focal_px=left_turn_clip.focal_px, step=3)
    every = estimate_trajectory(iter(rgb), 15.0, focal_px=left_turn_clip.focal_px, step=3)
    assert asked == list(range(0, 30, 3))  # a JPEG decode saved on each skipped frame
    assert np.array_equal(from_cache.xy, every.xy) and np.array_equal(from_cache.heading, every.heading)


def test_an_h264_file_through_frame_source_scaled_by_the_decoder(left_turn_clip, tmp_path):
    from annotator.media.video import open_source
    from annotator.media.videowrite import write_h264

    clip = left_turn_clip
    path = tmp_path / "turn.mp4"
    write_h264(path, (np.repeat(f[:, :, None], 3, axis=2) for f in clip.frames), 15.0, crf=18)
    result = estimate_trajectory(open_source(path), 15.0, focal_px=clip.focal_px, work_width=240)
    assert result.n_frames == len(clip.frames)
    assert result.frame_size == (320, 180)
    assert result.focal_px == pytest.approx(clip.focal_px)  # reported in the input's pixels
    (check,) = turn_agreement(result.heading, clip.heading, clip.turns)
    assert check.agrees and abs(check.est_change / check.true_change - 1.0) < 0.15
    assert shape_error(result.xy, clip.xy) < 0.05


def test_vo_on_a_synthetic_drive_turn():
    """The project's synthetic renderer: part1 seed 2 (12 s), frames 40-129, a left turn of 45 degrees at 66-112.

    That renderer pans the picture by the same number of pixels everywhere in a turn (f per
    radian), where a pinhole camera's rotation moves points at the edges (1 + (x/f)^2) times as
    far, so turn angles come out wrong by up to about 20 % (bench/odometry.py); directions and
    shape are right.
    """
    from annotator.synth.drive import DriveConfig, render_drive

    drive = render_drive(DriveConfig(seed=2, route="part1", minutes=0.2))
    kin = drive.world.kin
    assert [(s.start, s.end, s.event) for s in drive.world.segments if s.label == "TR"] == [(66, 112, "left")]
    frames = drive.frames_array(40, 130)
    result = estimate_trajectory(frames, drive.fps, focal_px=0.6 * 640, principal_px=(320.0, 151.0))
    (check,) = turn_agreement(result.heading, kin.heading[40:130], [(26, 72)])
    assert check.agrees and check.est_change > 0
    assert 0.6 < check.est_change / check.true_change < 1.3  # measured 0.99
    assert shape_error(result.xy, np.column_stack([kin.x, kin.y])[40:130]) < 0.10  # measured 0.029


@pytest.mark.parametrize("kwargs, message", [
    (dict(fps=0.0), "fps: expected a positive frame rate"),
    (dict(fps=15.0, step=0), "step: expected an integer >= 1"),
    (dict(fps=15.0, focal_px=-3.0), "focal_px: expected a positive number"),
    (dict(fps=15.0, work_width=10), "work_width: expected an integer >= 64"),
    (dict(fps=15.0, principal_px=(1.0,)), "principal_px: expected two finite"),
])
def test_bad_settings_are_rejected(kwargs, message):
    with pytest.raises(OdometryError, match=message):
        estimate_trajectory(np.zeros((3, 32, 32), np.uint8), **kwargs)


def test_bad_frames_are_rejected():
    with pytest.raises(OdometryError, match="at least 2 frames, got 1"):
        estimate_trajectory(np.zeros((1, 32, 32), np.uint8), 15.0)
    with pytest.raises(OdometryError, match=r"frame 0: expected an image of at least 16x16 pixels"):
        estimate_trajectory([np.zeros((8, 8), np.uint8)] * 3, 15.0)
    with pytest.raises(OdometryError, match="expected uint8 pixels"):
        estimate_trajectory([np.zeros((32, 32), np.float32)] * 3, 15.0)
