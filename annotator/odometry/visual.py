"""A 2-D vehicle track from the front-view video alone: monocular visual odometry (OpenCV).

Why: most footage comes without GPS, and the similarity-coloured map needs a track. Imported GPS
tracks (``annotator.formats.trajectory``) win whenever they exist; this is the fallback.

Method, per frame on a downscaled grey image (``work_width`` pixels wide, 320 by default):

1. Features: Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) detected on a *keyframe* and tracked
   frame to frame with pyramidal Lucas-Kanade, keeping a track only if tracking it back lands
   within ``FB_MAX_PX`` of where it started (forward-backward check).
2. Parallax rule: while the median displacement of the tracks from the keyframe is below
   ``min_parallax_px``, no pose is estimated (a stopped car gives no usable epipolar geometry);
   those frames are placed afterwards by linear interpolation between the keyframes around them,
   so a stop stays a stop. Once the displacement is large enough, the pose of the current frame
   relative to the keyframe is estimated and the current frame becomes the next keyframe. If the
   tracks fade (fewer than ``MIN_TRACKS``, at least ``MIN_STILL_TRACKS``) before any parallax
   built up, the car stood still: a motionless step, and fresh features from there.
3. Pose: ``cv2.findEssentialMat`` (RANSAC, threshold ``RANSAC_PX`` pixels). A pure rotation is
   tried first (Kabsch on the RANSAC inliers' viewing rays): if the tracks hardly move once it
   is removed (median under ``min_parallax_px / 2``), the step is a turn on the spot, since any
   translation fits the essential matrix then. Otherwise ``cv2.recoverPose`` gives R and t.
4. Planar car motion: the camera turns about the road's up axis (the angle-weighted mean of the
   rotation axes seen so far, starting from the camera's -y) and moves along the chord of its
   arc: the car's forward direction (the mean direction of travel on straight steps, starting
   from the camera's +z) turned by half the yaw. Only the yaw is kept from R; t only teaches the
   forward direction and tells forward from reverse. This is the non-holonomic constraint of a
   car, and it keeps a biased translation direction from bending the track.
5. Scale: monocular VO cannot know metres. Each step's inliers more than 5 % of the image
   height below the principal point are triangulated along the chord; the median height of the
   camera above them, in units of the step, sets the step's length in *camera heights* (the
   median, not a plane fit: cars and people ahead stand on the road). Step speeds without such
   points are interpolated from their neighbours, then a running median over
   ``SPEED_MEDIAN_STEPS`` steps smooths the 30 % scatter of single triangulations. Multiply by
   the camera's height in metres (about 1.2-1.6 m for a car) for metres; ``scale_unit`` says so.
6. Tracking lost (too few tracks or inliers, no essential matrix, e.g. a cut or a blacked-out
   frame): the previous step's yaw rate and speed are held over the frames since the keyframe,
   ``held`` lists those frames and a note says so.
7. Ground track: the steps are integrated in the road plane: map x is the car's first forward
   direction, map y points to its left, heading is counter-clockwise from map x (positive =
   turning left), unwrapped, 0 at frame 0.

Default focal length when unknown: a 70 degree horizontal field of view (dashcams and phone
cameras are typically 60-80 degrees), i.e. ``f = (width / 2) / tan(35 deg)`` = 0.714 width;
principal point at the image centre. Both can be given when known.

``similarity_align`` (Umeyama) and ``shape_error`` compare a track to a true one after the best
scale, rotation and translation; ``turn_agreement`` compares signed heading changes per turn.

One file of ~600 lines on purpose: the steps above share the per-step state, and splitting them
would scatter one algorithm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterator, Protocol, Sequence, runtime_checkable

import cv2
import numpy as np

from ..core.errors import UserError

DEFAULT_HFOV_DEG = 70.0
WORK_WIDTH = 320
MAX_CORNERS = 200
CORNER_QUALITY = 0.003
CORNER_MIN_DISTANCE_PX = 7
LK_WINDOW = (21, 21)
LK_LEVELS = 3
FB_MAX_PX = 1.0
MIN_PARALLAX_PX = 1.5
RANSAC_PX = 1.0
RANSAC_CONFIDENCE = 0.999
MIN_TRACKS = 25
MIN_STILL_TRACKS = 8  # with fewer tracks left than this, "no parallax" is not evidence of standing still
MIN_INLIERS = 20
MIN_INLIER_RATIO = 0.2
GROUND_MIN_POINTS = 12
SPEED_MEDIAN_STEPS = 9  # running median over this many keyframe steps
PRIOR_UP_RAD = 0.2  # the level-camera prior counts like this much turning about -y
PRIOR_FORWARD_STEPS = 5.0  # the looking-along-the-car prior counts like this many straight steps
SCALE_UNIT = "camera heights (unknown scale: multiply by the camera's height above the road in metres)"

Progress = Callable[[int, "int | None"], None]


class OdometryError(UserError):
    """Inputs that visual odometry cannot work with (too few frames, bad shapes or settings)."""


@runtime_checkable
class ResizingSource(Protocol):
    """A ``annotator.media.video.FrameSource``-like object: decodes frames scaled to given sizes."""

    width: int
    height: int

    def iter_resized(self, sizes: Sequence[tuple[int, int]]) -> Iterator[tuple[np.ndarray, ...]]:
        """One tuple of RGB frames per frame, one per size."""
        ...


@runtime_checkable
class IndexedSource(Protocol):
    """A ``annotator.media.framecache.FrameCache``-like object: frames by index."""

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        ...

    def display_frame(self, k: int) -> np.ndarray:
        """RGB frame ``k``."""
        ...


@dataclass(frozen=True, eq=False)  # eq=False: numpy arrays do not compare to a single bool
class VoResult:
    """A monocular VO track, one row per input frame.

    ``xy`` (N, 2) positions in ``scale_unit`` (map x = the car's first forward direction, map y
    to its left, (0, 0) at frame 0); ``heading`` (N,) radians, counter-clockwise (left turns
    positive), unwrapped, 0 at frame 0; ``n_tracked`` (N,) features tracked into each frame;
    ``inlier_ratio`` (N,) essential-matrix inliers / tracks at keyframes where a pose was
    estimated, NaN elsewhere; ``keyframe`` (N,) frames with a motion step of their own (the
    others are interpolated between keyframes, or held);
    ``held`` (start, end) inclusive runs of frames where tracking was lost and the previous
    motion was held; ``notes`` human-readable remarks for the UI (the first says the scale is
    unknown).
    """

    xy: np.ndarray
    heading: np.ndarray
    n_tracked: np.ndarray
    inlier_ratio: np.ndarray
    keyframe: np.ndarray
    held: list[tuple[int, int]]
    notes: list[str]
    fps: float
    focal_px: float
    principal_px: tuple[float, float]
    frame_size: tuple[int, int]  # (width, height) of the input frames
    scale_unit: str = SCALE_UNIT

    @property
    def n_frames(self) -> int:
        """Frames in the track."""
        return int(self.xy.shape[0])


def default_focal_px(width: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> float:
    """Focal length in pixels for an image ``width`` wide with horizontal field of view ``hfov_deg``."""
    if width <= 0:
        raise OdometryError(f"width: expected a positive number of pixels, got {width}")
    if not 1.0 <= hfov_deg <= 179.0:
        raise OdometryError(f"hfov_deg: expected a field of view in [1, 179] degrees, got {hfov_deg}")
    return 0.5 * width / math.tan(math.radians(0.5 * hfov_deg))


def _to_gray(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Grey uint8 at ``size`` (width, height) from an RGB or grey uint8 frame."""
    arr = np.asarray(frame)
    if arr.ndim == 3 and arr.shape[2] == 3:
        gray = cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY)
    elif arr.ndim == 2:
        gray = arr
    else:
        raise OdometryError(f"frame: expected (H, W, 3) RGB or (H, W) grey, got shape {arr.shape}")
    if gray.dtype != np.uint8:
        raise OdometryError(f"frame: expected uint8 pixels, got {gray.dtype}")
    if (gray.shape[1], gray.shape[0]) != size:
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return gray


def work_size(input_size: tuple[int, int], work_width: int) -> tuple[int, int]:
    """(width, height) of the grey working image: ``work_width`` wide (never upscaled), same aspect."""
    w_in, h_in = input_size
    ww = min(int(work_width), w_in)
    return ww, max(16, int(round(h_in * ww / w_in)))


def _frames_of(frames, work_width: int, step: int = 1
               ) -> tuple[Iterator[np.ndarray | None], tuple[int, int] | None, int | None]:
    """(iterator of frames, input size if known before decoding, frame count if known). Frames
    of an indexed source that ``step`` skips come as None: nothing reads them, so none is decoded."""
    if isinstance(frames, ResizingSource) and not isinstance(frames, np.ndarray):
        # Let the decoder scale straight to the working size (far cheaper than full-size RGB).
        size = (int(frames.width), int(frames.height))
        work = work_size(size, work_width)
        return (item[0] for item in frames.iter_resized([work])), size, getattr(frames, "frame_count_hint", None)
    if isinstance(frames, IndexedSource):
        n = int(frames.n_frames)
        return (frames.display_frame(k) if k % step == 0 else None for k in range(n)), None, n
    if isinstance(frames, np.ndarray):
        if frames.ndim not in (3, 4):
            raise OdometryError(f"frames: expected an (N, H, W[, 3]) array, got shape {frames.shape}")
        return iter(frames), None, int(frames.shape[0])
    return iter(frames), None, None


def _detect(gray: np.ndarray) -> np.ndarray:
    pts = cv2.goodFeaturesToTrack(gray, MAX_CORNERS, CORNER_QUALITY, CORNER_MIN_DISTANCE_PX, blockSize=7)
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def _track(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Boolean mask of points that track forward and back consistently; ``pts`` updated in place."""
    if len(pts) == 0:
        return np.zeros(0, bool)
    lk = dict(winSize=LK_WINDOW, maxLevel=LK_LEVELS,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts.reshape(-1, 1, 2), None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, fwd, None, **lk)
    fwd, back = fwd.reshape(-1, 2), back.reshape(-1, 2)
    h, w = cur.shape
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts, axis=1) < FB_MAX_PX)
    ok &= (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
    pts[:] = fwd
    return ok


def _rotate_about(axis: np.ndarray, angle: float, v: np.ndarray) -> np.ndarray:
    """``v`` rotated by ``angle`` radians about the unit ``axis`` (right-hand rule)."""
    rot, _ = cv2.Rodrigues((axis * angle).reshape(3, 1))
    return rot @ v


@dataclass
class _MotionFrame:
    """Running estimates, in camera coordinates, of the road's up direction and the car's forward
    direction (the camera may be mounted pitched or yawed a little). Priors: a level camera
    looking along the car (up = -y, forward = +z), weighted like PRIOR_* of evidence."""

    up_sum: np.ndarray = field(default_factory=lambda: np.array([0.0, -PRIOR_UP_RAD, 0.0]))
    forward_sum: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, PRIOR_FORWARD_STEPS]))

    @property
    def up(self) -> np.ndarray:
        """Unit up vector: the angle-weighted mean axis of the rotations seen so far."""
        return self.up_sum / np.linalg.norm(self.up_sum)

    @property
    def forward(self) -> np.ndarray:
        """Unit forward vector, orthogonal to ``up``: the mean direction of straight motion."""
        up = self.up
        f = self.forward_sum - up * float(self.forward_sum @ up)
        return f / np.linalg.norm(f)

    def yaw(self, rotation: np.ndarray) -> tuple[float, np.ndarray, float]:
        """(signed yaw about up, radians, positive = left; unit rotation axis; rotation angle) of
        the camera's turn from the keyframe, where ``rotation`` maps keyframe coordinates to the
        current camera's (x_new = R x_old + t)."""
        rvec, _ = cv2.Rodrigues(rotation.T)  # the camera's own turn, in keyframe coordinates
        rvec = rvec.ravel()
        angle = float(np.linalg.norm(rvec))
        axis = rvec / angle if angle > 0 else self.up
        return float(rvec @ self.up), axis, angle

    def learn(self, axis: np.ndarray, angle: float, centre_dir: np.ndarray | None) -> None:
        """Add one step's evidence: its rotation axis (turns) or its direction of travel (straight)."""
        if angle > math.radians(1.0):
            self.up_sum = self.up_sum + angle * (axis if axis @ self.up_sum > 0 else -axis)
        elif centre_dir is not None and centre_dir @ self.forward > 0.5:
            self.forward_sum = self.forward_sum + centre_dir


def _ground_height(p0: np.ndarray, p1: np.ndarray, rotation: np.ndarray, t: np.ndarray, k: np.ndarray,
                   up: np.ndarray, height: int) -> float | None:
    """Median height of the camera above the road, in units of |t|, or None.

    The tracks that start and end more than 5 % of the image height below the principal point
    are triangulated (keyframe camera, then ``[rotation | t]``); those in front of both cameras
    and below the keyframe camera count, and at least GROUND_MIN_POINTS must. The median, not
    a plane fit: cars and people ahead stand on the road, and a fitted plane follows them.
    """
    cy = float(k[1, 2])
    below = (p0[:, 1] > cy + 0.05 * height) & (p1[:, 1] > cy + 0.05 * height)
    if int(below.sum()) < GROUND_MIN_POINTS:
        return None
    proj0 = k @ np.hstack([np.eye(3), np.zeros((3, 1))])
    proj1 = k @ np.hstack([rotation, t.reshape(3, 1)])
    hom = cv2.triangulatePoints(proj0, proj1, p0[below].T.astype(np.float64), p1[below].T.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = (hom[:3] / hom[3]).T
    depth1 = (pts @ rotation.T + t)[:, 2]
    heights = -(pts @ up)
    keep = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0) & (depth1 > 0) & (heights > 0)
    if int(keep.sum()) < GROUND_MIN_POINTS:
        return None
    return float(np.median(heights[keep]))


def _pure_rotation(p0: np.ndarray, p1: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The rotation R (x_new = R x_old) that best maps the keyframe's viewing rays onto the current ones (Kabsch)."""
    k_inv = np.linalg.inv(k)
    b0 = np.column_stack([p0, np.ones(len(p0))]) @ k_inv.T
    b1 = np.column_stack([p1, np.ones(len(p1))]) @ k_inv.T
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    u, _, vt = np.linalg.svd(b1.T @ b0)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _derotated_parallax(p0: np.ndarray, p1: np.ndarray, rotation: np.ndarray, k: np.ndarray) -> float:
    """Median pixel displacement left once the rotation is removed (translation-only parallax)."""
    homography = k @ rotation @ np.linalg.inv(k)
    warped = cv2.perspectiveTransform(p0.reshape(-1, 1, 2).astype(np.float64), homography).reshape(-1, 2)
    return float(np.median(np.linalg.norm(p1 - warped, axis=1)))


@dataclass
class OdometryStep:
    """Motion from the previous keyframe to keyframe ``frame`` (``frames`` frames later), planar."""

    frame: int
    frames: int
    kind: str  # "pose" | "rotation" (no translation) | "still" (no motion) | "lost"
    yaw: float  # radians, positive = left; NaN when lost
    length: float  # camera heights; NaN when unknown (no ground found) or lost
    inlier_ratio: float  # NaN when lost


def _relative_step(p0: np.ndarray, p1: np.ndarray, k: np.ndarray, height: int, min_parallax_px: float,
                   motion: _MotionFrame, frame: int, frames: int) -> OdometryStep | None:
    """The planar motion of the current frame from the keyframe, or None when tracking is lost.

    Planar and non-holonomic: a car turns about the road's up axis and moves along the chord of
    its arc, i.e. along its forward direction turned by half the yaw. The essential matrix gives
    the rotation; its translation direction is only used to learn the forward direction (and
    to tell forward from reverse), because it is the less reliable half of the estimate.
    """
    e, mask = cv2.findEssentialMat(p0, p1, k, method=cv2.RANSAC, prob=RANSAC_CONFIDENCE, threshold=RANSAC_PX)
    if e is None or e.shape != (3, 3) or mask is None:
        return None
    ransac_in = mask.ravel() > 0
    # A turn on the spot (or a very slow car) is a pure rotation: every translation fits the
    # essential matrix then and recoverPose's depth test rejects most points, so try it first.
    if int(ransac_in.sum()) >= MIN_INLIERS:
        rot = _pure_rotation(p0[ransac_in], p1[ransac_in], k)
        if _derotated_parallax(p0[ransac_in], p1[ransac_in], rot, k) < 0.5 * min_parallax_px:
            yaw, axis, angle = motion.yaw(rot)
            motion.learn(axis, angle, None)
            return OdometryStep(frame, frames, "rotation", yaw, 0.0, float(ransac_in.mean()))
    _, rot, t, mask_pose = cv2.recoverPose(e, p0, p1, k, mask=mask.copy())
    inliers = mask_pose.ravel() > 0
    ratio = float(inliers.sum()) / len(p0)
    if int(inliers.sum()) < MIN_INLIERS or ratio < MIN_INLIER_RATIO:
        return None
    yaw, axis, angle = motion.yaw(rot)
    centre_dir = -(rot.T @ t.ravel())  # where the camera went, in keyframe coordinates (unit)
    motion.learn(axis, angle, centre_dir)
    up = motion.up
    chord = _rotate_about(up, 0.5 * yaw, motion.forward)
    if centre_dir @ chord < -0.5:
        chord = -chord  # reversing
    height_units = _ground_height(p0[inliers], p1[inliers], rot, -(rot @ chord), k, up, height)
    length = float("nan") if height_units is None else 1.0 / height_units
    return OdometryStep(frame, frames, "pose", yaw, length, ratio)


def _check_settings(fps, step, focal_px, principal_px, work_width, min_parallax_px) -> None:
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise OdometryError(f"fps: expected a positive frame rate, got {fps!r}")
    if not isinstance(step, (int, np.integer)) or step < 1:
        raise OdometryError(f"step: expected an integer >= 1, got {step!r}")
    if focal_px is not None and not (math.isfinite(focal_px) and focal_px > 0):
        raise OdometryError(f"focal_px: expected a positive number of pixels, got {focal_px!r}")
    if principal_px is not None and not (len(principal_px) == 2 and all(math.isfinite(v) for v in principal_px)):
        raise OdometryError(f"principal_px: expected two finite pixel coordinates (x, y), got {principal_px!r}")
    if not isinstance(work_width, (int, np.integer)) or work_width < 64:
        raise OdometryError(f"work_width: expected an integer >= 64 pixels, got {work_width!r}")
    if not (math.isfinite(min_parallax_px) and min_parallax_px > 0):
        raise OdometryError(f"min_parallax_px: expected a positive number of pixels, got {min_parallax_px!r}")


class OdometryStream:
    """:func:`estimate_trajectory` one frame at a time, for a camera or a video being decoded.

    ``push(frame)`` takes the next frame (RGB or grey uint8, any size; every frame, also those
    ``step`` skips) and returns the keyframe step it completed, if any: its ``frame``, the
    ``frames`` it spans, ``yaw`` (radians, left positive; NaN when tracking was lost) and
    ``length`` (camera heights; NaN when unknown). ``result()`` assembles the track of the frames
    pushed so far, exactly as :func:`estimate_trajectory` does for the same frames.
    """

    def __init__(self, fps: float, focal_px: float | None = None, step: int = 1, *,
                 principal_px: tuple[float, float] | None = None, input_size: tuple[int, int] | None = None,
                 work_width: int = WORK_WIDTH, min_parallax_px: float = MIN_PARALLAX_PX):
        _check_settings(fps, step, focal_px, principal_px, work_width, min_parallax_px)
        self.fps, self.step = float(fps), int(step)
        self.focal_px, self.principal_px = focal_px, principal_px
        self.input_size = input_size  # (width, height) of the frames; from the first frame when None
        self.work_width, self.min_parallax_px = int(work_width), float(min_parallax_px)
        self.steps: list[OdometryStep] = []
        self.n_frames = 0
        self._motion = _MotionFrame()
        self._n_tracked: list[int] = []
        self.work_size = (0, 0)
        self._k_work = np.eye(3)
        self._scale_px = 1.0
        self._key_frame = 0
        self._key_points = np.zeros((0, 2), np.float32)
        self._points = np.zeros((0, 2), np.float32)
        self._prev_gray: np.ndarray | None = None

    def _start(self, frame: np.ndarray) -> None:
        arr = np.asarray(frame)
        if arr.ndim not in (2, 3) or arr.shape[0] < 16 or arr.shape[1] < 16:
            raise OdometryError(f"frame 0: expected an image of at least 16x16 pixels, got shape {arr.shape}")
        if self.input_size is None:
            self.input_size = (int(arr.shape[1]), int(arr.shape[0]))
        w_in, h_in = self.input_size
        self.work_size = work_size(self.input_size, self.work_width)
        self._scale_px = scale = self.work_size[0] / w_in
        f_in = default_focal_px(w_in) if self.focal_px is None else float(self.focal_px)
        cx_in, cy_in = (0.5 * w_in, 0.5 * h_in) if self.principal_px is None else self.principal_px
        self._k_work = np.array([[f_in * scale, 0.0, cx_in * scale], [0.0, f_in * scale, cy_in * scale], [0.0, 0.0, 1.0]])

    def push(self, frame: np.ndarray | None) -> OdometryStep | None:
        """Take the next frame; the step it completed (a new keyframe), or None. A frame that
        ``step`` skips is not looked at and may be None."""
        index = self.n_frames
        if index % self.step != 0:
            self.n_frames += 1
            self._n_tracked.append(-1)  # not looked at: filled in from the neighbours
            return None
        if frame is None:
            raise OdometryError(f"frame {index}: expected an image (every {self.step}th frame is looked at), got None")
        if index == 0:
            self._start(frame)
        self.n_frames += 1
        gray = _to_gray(frame, self.work_size)
        if self._prev_gray is None:
            self._key_frame, self._key_points = index, _detect(gray)
            self._points, self._prev_gray = self._key_points.copy(), gray
            self._n_tracked.append(len(self._points))
            return None
        ok = _track(self._prev_gray, gray, self._points)
        self._key_points, self._points, self._prev_gray = self._key_points[ok], self._points[ok], gray
        self._n_tracked.append(len(self._points))
        p0, p1 = self._key_points.astype(np.float64), self._points.astype(np.float64)
        parallax = float(np.median(np.linalg.norm(p1 - p0, axis=1))) if len(p0) else 0.0
        enough_tracks = len(p0) >= MIN_TRACKS
        if enough_tracks and parallax < self.min_parallax_px:
            return None  # too little parallax: keep the keyframe and wait for more motion
        frames_since = index - self._key_frame
        if not enough_tracks and len(p0) >= MIN_STILL_TRACKS and parallax < self.min_parallax_px:
            # Tracks fade (traffic passing a stopped car) before any parallax built up: the car
            # stood still since the keyframe; start again from fresh features here.
            found = OdometryStep(index, frames_since, "still", 0.0, 0.0, float("nan"))
        else:
            found = None
            if enough_tracks:
                found = _relative_step(p0, p1, self._k_work, self.work_size[1], self.min_parallax_px, self._motion,
                                       index, frames_since)
            found = found or OdometryStep(index, frames_since, "lost", float("nan"), float("nan"), float("nan"))
        self.steps.append(found)
        self._key_frame, self._key_points = index, _detect(gray)
        self._points = self._key_points.copy()
        return found

    def result(self) -> VoResult:
        """The track of the frames pushed so far (the frames after the last keyframe held still)."""
        if self.n_frames < 2:
            raise OdometryError(f"frames: expected a video of at least 2 frames, got {self.n_frames}")
        focal = float(self._k_work[0, 0] / self._scale_px)
        principal = (float(self._k_work[0, 2] / self._scale_px), float(self._k_work[1, 2] / self._scale_px))
        return _assemble(self.steps, self._n_tracked, self.n_frames, self.step, self.fps, focal, principal,
                         self.input_size or (0, 0))


def estimate_trajectory(frames, fps: float, focal_px: float | None = None, step: int = 1,
                        progress: Progress | None = None, *, principal_px: tuple[float, float] | None = None,
                        work_width: int = WORK_WIDTH, min_parallax_px: float = MIN_PARALLAX_PX) -> VoResult:
    """Monocular VO track of a front-view video, one row per input frame (see the module docstring).

    ``frames``: an iterable of RGB (H, W, 3) or grey (H, W) uint8 frames, an (N, H, W[, 3])
    array, a ``FrameSource`` (decoded once, sequentially, scaled by the decoder) or a
    ``FrameCache`` (its display frames). ``focal_px`` and ``principal_px`` are in pixels of the
    input frames (default: 70 degree horizontal view, image centre). ``step``: use every
    step-th frame (the others are interpolated); ``progress(done, total_or_None)`` is called
    every 30 frames and at the end. ``work_width``: width in pixels of the grey working image;
    ``min_parallax_px`` is in those pixels. :class:`OdometryStream` does the same one frame at a time.
    """
    _check_settings(fps, step, focal_px, principal_px, work_width, min_parallax_px)
    iterator, input_size, total = _frames_of(frames, work_width, int(step))
    stream = OdometryStream(fps, focal_px, step, principal_px=principal_px, input_size=input_size,
                            work_width=work_width, min_parallax_px=min_parallax_px)
    for frame in iterator:
        stream.push(frame)
        if progress is not None and stream.n_frames % 30 == 0:
            progress(stream.n_frames, total)
    n = stream.n_frames
    if progress is not None and not (n % 30 == 0 and total == n):
        progress(n, n)  # the count is known now, whatever the source said before
    return stream.result()


def _step_speeds(steps: list[OdometryStep]) -> tuple[np.ndarray, int]:
    """Speed (camera heights per frame) of each step: measured where a ground was found,
    interpolated over steps without one, then a running median over SPEED_MEDIAN_STEPS steps
    (single triangulations scatter by about 30 %; a car's speed changes slowly). Lost steps get
    NaN here. Returns (speeds, number of steps whose speed was interpolated)."""
    speed = np.array([s.length / s.frames if s.kind != "lost" else np.nan for s in steps], dtype=np.float64)
    usable = np.array([s.kind != "lost" for s in steps], dtype=bool)
    known = usable & np.isfinite(speed)
    n_filled = int((usable & ~known).sum())
    if not known.any():
        speed[usable] = 1.0  # no ground anywhere: one camera height per frame, said in the notes
        return np.where(usable, speed, np.nan), n_filled
    idx = np.arange(len(steps))
    speed[usable] = np.interp(idx[usable], idx[known], speed[known])
    half = SPEED_MEDIAN_STEPS // 2
    used = np.flatnonzero(usable)
    vals = speed[used]
    smoothed = np.array([np.median(vals[max(0, i - half) : i + half + 1]) for i in range(len(vals))])
    out = np.full(len(steps), np.nan)
    out[used] = smoothed
    return out, n_filled


def track_from_steps(steps: Sequence[OdometryStep], n_frames: int, first_frame: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]], int]:
    """Positions (n, 2) and headings (n,) of frames ``first_frame`` .. ``first_frame + n - 1``,
    integrated from ``steps`` (in order, each ending after ``first_frame``) as
    :func:`estimate_trajectory` integrates them: (0, 0) and heading 0 at ``first_frame``, frames
    between keyframes interpolated, frames after the last one held still. Also the held runs of
    frames (tracking lost) and the number of steps whose speed was interpolated."""
    speeds, n_filled = _step_speeds(list(steps))
    key_frames, key_xy, key_heading = [first_frame], [np.zeros(2)], [0.0]
    heading, pos = 0.0, np.zeros(2)
    yaw_rate, speed = 0.0, 0.0  # per frame, of the last step that was not lost
    held: list[tuple[int, int]] = []
    for s, v in zip(steps, speeds):
        if s.kind == "lost":
            yaw, length = yaw_rate * s.frames, speed * s.frames  # hold the previous motion
            held.append((s.frame - s.frames + 1, s.frame))
        else:
            yaw, length = s.yaw, v * s.frames
            yaw_rate, speed = yaw / s.frames, v
        mid = heading + 0.5 * yaw  # a car moves along the chord of its arc
        pos = pos + length * np.array([math.cos(mid), math.sin(mid)])
        heading += yaw
        key_frames.append(s.frame)
        key_xy.append(pos.copy())
        key_heading.append(heading)
    kf = np.asarray(key_frames, dtype=np.float64)
    kxy = np.asarray(key_xy)
    all_frames = np.arange(first_frame, first_frame + n_frames)
    # Frames after the last keyframe had too little parallax: the car is taken as stopped there.
    xy = np.column_stack([np.interp(all_frames, kf, kxy[:, 0]), np.interp(all_frames, kf, kxy[:, 1])])
    headings = np.interp(all_frames, kf, np.asarray(key_heading))
    return xy, headings, held, n_filled


def _assemble(steps: list[OdometryStep], n_tracked_raw: list[int], n: int, step: int, fps: float, focal: float,
              principal: tuple[float, float], input_size: tuple[int, int]) -> VoResult:
    """Integrate the planar steps into per-keyframe positions and headings, then fill every frame."""
    xy, headings, held, n_filled = track_from_steps(steps, n)
    all_frames = np.arange(n)
    tracked = np.asarray(n_tracked_raw, dtype=np.int64)
    if step > 1:
        looked = np.flatnonzero(tracked >= 0)
        tracked = np.round(np.interp(all_frames, looked, tracked[looked])).astype(np.int64)
    ratio = np.full(n, np.nan)
    keyframe = np.zeros(n, dtype=bool)
    keyframe[0] = True
    for s in steps:
        keyframe[s.frame] = s.kind != "lost"
        ratio[s.frame] = s.inlier_ratio
    notes = [f"scale unknown: positions are in {SCALE_UNIT}"]
    if held:
        shown = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in held[:10])
        more = f" and {len(held) - 10} more runs" if len(held) > 10 else ""
        notes.append(f"tracking lost at frames {shown}{more}: the previous motion was held there")
    usable = sum(1 for s in steps if s.kind != "lost")
    if usable and n_filled == usable:
        notes.append("no road surface found to set the scale: every step is one camera height per frame")
    elif n_filled:
        notes.append(f"{n_filled} of {usable} steps found no road surface: their speed was interpolated")
    return VoResult(xy=xy, heading=headings, n_tracked=tracked, inlier_ratio=ratio, keyframe=keyframe, held=held,
                    notes=notes, fps=fps, focal_px=focal, principal_px=principal, frame_size=input_size)

# ----------------------------------------------------------------------------------------------
# comparison with a true track


def _check_tracks(est_xy, true_xy) -> tuple[np.ndarray, np.ndarray]:
    est = np.asarray(est_xy, dtype=np.float64)
    true = np.asarray(true_xy, dtype=np.float64)
    for name, arr in (("est_xy", est), ("true_xy", true)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{name}: expected finite positions, found NaN or inf")
    if est.shape != true.shape:
        raise ValueError(f"est_xy {est.shape} and true_xy {true.shape}: expected the same number of points")
    if est.shape[0] < 2:
        raise ValueError(f"est_xy: expected at least 2 points, got {est.shape[0]}")
    return est, true


def similarity_align(est_xy, true_xy) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Best scale, rotation and translation mapping ``est_xy`` onto ``true_xy`` (least squares, Umeyama 1991).

    Returns (aligned_xy, scale, rotation (2, 2), translation (2,)) with aligned = scale * est @ R.T + t.
    Reflections are excluded (a mirrored track would hide a wrong turn direction). A track with
    no extent (all points equal) gets scale 0: it aligns to the true track's centroid.
    """
    est, true = _check_tracks(est_xy, true_xy)
    mu_e, mu_t = est.mean(axis=0), true.mean(axis=0)
    de, dt = est - mu_e, true - mu_t
    var_e = float((de ** 2).sum() / len(est))
    cov = dt.T @ de / len(est)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(2)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[1, 1] = -1.0
    rotation = u @ sign @ vt
    scale = 0.0 if var_e == 0 else float(np.trace(np.diag(d) @ sign) / var_e)
    translation = mu_t - scale * rotation @ mu_e
    aligned = scale * est @ rotation.T + translation
    return aligned, scale, rotation, translation


def track_length(xy) -> float:
    """Length of a polyline (N, 2): the sum of its step lengths."""
    arr = np.asarray(xy, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"xy: expected shape (N, 2), got {arr.shape}")
    return float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())


def shape_error(est_xy, true_xy) -> float:
    """RMS distance between the similarity-aligned ``est_xy`` and ``true_xy``, divided by the true track's length."""
    est, true = _check_tracks(est_xy, true_xy)
    length = track_length(true)
    if length == 0:
        raise ValueError("true_xy: the true track has zero length; expected a track that moves")
    aligned, *_ = similarity_align(est, true)
    return float(np.sqrt(np.mean(np.sum((aligned - true) ** 2, axis=1))) / length)


@dataclass(frozen=True)
class TurnCheck:
    """Signed heading change (radians, positive = left) over frames ``start``..``end``, true and estimated."""

    start: int
    end: int
    true_change: float
    est_change: float

    @property
    def agrees(self) -> bool:
        """Same turn direction (signs equal)."""
        return (self.true_change > 0) == (self.est_change > 0) and self.est_change != 0


def turn_agreement(est_heading, true_heading, turns: Sequence[tuple[int, int]]) -> list[TurnCheck]:
    """Per turn segment (start, end inclusive frames): the signed heading change, true vs estimated.

    Headings are radians, counter-clockwise, per frame, and unwrapped (no jumps of 2 pi).
    """
    est = np.asarray(est_heading, dtype=np.float64)
    true = np.asarray(true_heading, dtype=np.float64)
    if est.ndim != 1 or est.shape != true.shape:
        raise ValueError(f"est_heading {est.shape} and true_heading {true.shape}: expected two (N,) arrays")
    out = []
    for start, end in turns:
        if not 0 <= start <= end < len(est):
            raise ValueError(f"turn {start}..{end}: expected 0 <= start <= end < {len(est)}")
        out.append(TurnCheck(int(start), int(end), float(true[end] - true[start]), float(est[end] - est[start])))
    return out
