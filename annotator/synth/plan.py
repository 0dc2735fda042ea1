"""What happens in a synthetic drive: the label schedule, the car's motion and the driver's anchors.

The schedule is the ground truth. Everything rendered later is made to agree with it: turns have
curvature exactly on TR frames (stepping in within one frame), alerting road users are on the
carriageway close ahead exactly on AT frames.

Segment lengths (seconds): SR 4-8, TR 3-5.5, AT 3-6 (about five seconds on average; the
paper's driver marked 242 anchors in 20 minutes). Shorter segments would give more distinct
events per drive but let a nearest-anchor-window baseline score higher on the training drive
(its windows would cover more of each segment). Successive segments always differ; after a turn
or an alert the car returns to SR with probability 0.5, otherwise the other non-SR category
follows directly: straight road keeps about 40-50 % of the frames.

Speed: SR 6.5-9.5 m/s, TR 4-6 m/s. In AT the car stops (creeps at most AT_MAX_TRAVEL_M) for road
users crossing or walking on the road, and follows at 2-4 m/s behind a cyclist or a car that
pulled out in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.anchors import Anchor, Segment

SR, TR, AT = "SR", "TR", "AT"
CODES: tuple[str, ...] = (SR, TR, AT)

SEGMENT_SECONDS: dict[str, tuple[float, float]] = {SR: (4.0, 8.0), TR: (3.0, 5.5), AT: (3.0, 6.0)}
BACK_TO_SR = 0.5
AT_EVENTS: tuple[str, ...] = ("ped_cross", "ped_along", "cyclist_ahead", "car_cutin", "car_cross")
AT_EVENT_WEIGHTS: tuple[float, ...] = (0.3, 0.15, 0.2, 0.17, 0.18)
FOLLOWING_EVENTS = ("cyclist_ahead", "car_cutin")  # the car keeps moving behind the road user
TURN_DEGREES = (45.0, 120.0)
TURN_CURVATURE = (0.035, 0.08)  # 1/m: radius 12-29 m, a campus corner
# Speeds (m/s): campus driving, slower in turns, crawling when alerted.
SPEED = {SR: (6.5, 9.5), TR: (4.0, 6.0), AT: (0.3, 1.2)}
FOLLOW_SPEED = (2.0, 4.0)
AT_MAX_TRAVEL_M = 4.0  # the car (nearly) stops during an AT segment: road users stay close ahead
MIN_SPEED = 0.3
# The simulated driver's reaction: anchors come this long after the true change.
REACTION_S = (0.2, 0.6)
REACTION_JITTER_S = 0.03
MAX_SHARE = 0.55  # no category may exceed this share of a drive of a minute or more


@dataclass(frozen=True)
class PlannedSegment:
    """Frames ``start``..``end`` (inclusive) have ``label``; ``event`` says what happens."""

    label: str
    start: int
    end: int
    event: str  # SR: "straight"; TR: "left" | "right"; AT: one of AT_EVENTS

    @property
    def length(self) -> int:
        """Number of frames."""
        return self.end - self.start + 1


@dataclass(frozen=True)
class Kinematics:
    """The car's motion per frame: position on the route and in the plane."""

    speed: np.ndarray  # m/s
    curvature: np.ndarray  # 1/m, positive = turning left
    s: np.ndarray  # arc length driven, m
    heading: np.ndarray  # rad, counter-clockwise from +x, unwrapped
    x: np.ndarray  # m
    y: np.ndarray  # m


def _next_label(rng: np.random.Generator, previous: str) -> str:
    if previous == SR:
        return TR if rng.random() < 0.45 else AT
    if rng.random() < BACK_TO_SR:
        return SR
    return AT if previous == TR else TR


def schedule_segments(rng: np.random.Generator, n_frames: int, fps: float) -> list[PlannedSegment]:
    """Random label schedule covering ``n_frames``; starts with straight road.

    Drives of 30 s or more contain every label and (from a minute on) no label over MAX_SHARE;
    the schedule is re-drawn from the same generator until it does, so it stays deterministic.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    min_len = int(round(SEGMENT_SECONDS[TR][0] * fps))
    for _ in range(200):
        segments = _draw_schedule(rng, n_frames, fps, min_len)
        counts = {c: 0 for c in CODES}
        for seg in segments:
            counts[seg.label] += seg.length
        if n_frames >= 30 * fps and min(counts.values()) == 0:
            continue
        if n_frames >= 60 * fps and max(counts.values()) > MAX_SHARE * n_frames:
            continue
        return segments
    raise RuntimeError("could not draw a label schedule with every category; drive too short?")


def _draw_schedule(rng: np.random.Generator, n_frames: int, fps: float, min_len: int) -> list[PlannedSegment]:
    segments: list[PlannedSegment] = []
    label, start = SR, 0
    while start < n_frames:
        lo, hi = SEGMENT_SECONDS[label]
        length = max(1, int(round(rng.uniform(lo, hi) * fps)))
        end = min(start + length, n_frames) - 1
        # A remainder too short to be a segment of its own joins the last one.
        if n_frames - 1 - end < min_len:
            end = n_frames - 1
        if label == SR:
            event = "straight"
        elif label == TR:
            event = "left" if rng.random() < 0.5 else "right"
        else:
            event = str(rng.choice(AT_EVENTS, p=AT_EVENT_WEIGHTS))
        segments.append(PlannedSegment(label, start, end, event))
        start = end + 1
        label = _next_label(rng, label)
    return segments


def frame_labels(segments: list[PlannedSegment], n_frames: int) -> np.ndarray:
    """Per-frame label index into CODES (int64)."""
    out = np.full(n_frames, -1, dtype=np.int64)
    for seg in segments:
        out[seg.start : seg.end + 1] = CODES.index(seg.label)
    if (out < 0).any():
        raise ValueError("segments do not cover every frame")
    return out


def _smooth(values: np.ndarray, width: int) -> np.ndarray:
    """Hann-window moving average with edge padding (keeps the length)."""
    if width < 3:
        return values.copy()
    window = np.hanning(width + 2)[1:-1]
    window /= window.sum()
    padded = np.pad(values, width // 2 + 1, mode="edge")
    out = np.convolve(padded, window, mode="same")
    return out[width // 2 + 1 : width // 2 + 1 + len(values)]


def plan_kinematics(rng: np.random.Generator, segments: list[PlannedSegment], n_frames: int, fps: float) -> Kinematics:
    """Speed and curvature per frame, integrated to arc length, heading and x/y.

    Turns: curvature is constant on TR frames (60 % of it on the first and last TR frame), drawn
    in TURN_CURVATURE and adjusted so the heading changes by 45-120 degrees over the segment.
    Directions are drawn so the route does not spiral (a turn against the accumulated heading is
    more likely). SR and AT frames get a
    slow curvature drift of at most 0.0006 1/m: straight to the eye, not to the ruler.
    """
    dt = 1.0 / fps
    target = np.zeros(n_frames)
    for seg in segments:
        following = seg.label == AT and seg.event in FOLLOWING_EVENTS
        lo, hi = FOLLOW_SPEED if following else SPEED[seg.label]
        v = rng.uniform(lo, hi)
        if seg.label == AT and not following:
            v = min(v, AT_MAX_TRAVEL_M / (seg.length * dt))
        target[seg.start : seg.end + 1] = v
    speed = np.maximum(_smooth(target, int(round(1.2 * fps))), MIN_SPEED)
    # AT segments must stay short in distance even after smoothing pulled the speed up at their edges.
    for seg in segments:
        if seg.label == AT and seg.event not in FOLLOWING_EVENTS:
            sl = slice(seg.start, seg.end + 1)
            travel = speed[sl].sum() * dt
            if travel > AT_MAX_TRAVEL_M:
                speed[sl] *= AT_MAX_TRAVEL_M / travel

    drift = _smooth(rng.normal(0.0, 1.0, n_frames), int(round(4 * fps)))
    drift = 0.0006 * drift / max(1e-9, float(np.abs(drift).max()))
    curvature = drift.copy()
    net_heading = 0.0
    for seg in segments:
        if seg.label != TR:
            continue
        # Prefer turning back towards the initial direction, like a route through a city grid.
        towards_zero = -np.sign(net_heading) if net_heading != 0 else (1 if seg.event == "left" else -1)
        direction = towards_zero if rng.random() < 0.5 + min(0.4, abs(net_heading) / np.pi) else -towards_zero
        sl = slice(seg.start, seg.end + 1)
        profile = np.ones(seg.length)
        if seg.length >= 3:
            profile[0] = profile[-1] = 0.6
        distance = float((speed[sl] * profile).sum() * dt)
        angle = float(np.clip(rng.uniform(*TURN_CURVATURE) * distance, *np.deg2rad(TURN_DEGREES)))
        curvature[sl] = direction * angle / distance * profile
        net_heading += direction * angle
    s = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    dheading = curvature * speed * dt
    heading = np.concatenate([[0.0], np.cumsum(dheading[:-1])])
    mid = heading + 0.5 * dheading  # midpoint rule for the step from frame k to k+1
    x = np.concatenate([[0.0], np.cumsum((speed * np.cos(mid) * dt)[:-1])])
    y = np.concatenate([[0.0], np.cumsum((speed * np.sin(mid) * dt)[:-1])])
    return Kinematics(speed=speed, curvature=curvature, s=s, heading=heading, x=x, y=y)


def turn_directions(segments: list[PlannedSegment], kin: Kinematics) -> list[PlannedSegment]:
    """The segments with TR events renamed to the direction actually driven ("left"/"right")."""
    out = []
    for seg in segments:
        if seg.label == TR:
            mid = (seg.start + seg.end) // 2
            seg = PlannedSegment(seg.label, seg.start, seg.end, "left" if kin.curvature[mid] > 0 else "right")
        out.append(seg)
    return out


def driver_anchors(rng: np.random.Generator, segments: Sequence[Segment | PlannedSegment], fps: float) -> list[Anchor]:
    """The simulated driver's anchors: frame 0, then one per true change after a reaction delay.

    The delay is uniform in REACTION_S plus N(0, REACTION_JITTER_S) jitter (clipped at 4 sigma), at
    least one frame, and
    never reaches the next change (the anchor stays inside the segment it names).
    """
    anchors = [Anchor(0, segments[0].label)]
    for seg in segments[1:]:
        jitter = float(np.clip(rng.normal(0.0, REACTION_JITTER_S), -4 * REACTION_JITTER_S, 4 * REACTION_JITTER_S))
        delay_s = rng.uniform(*REACTION_S) + jitter
        delay = max(1, int(round(delay_s * fps)))
        frame = min(seg.start + delay, seg.end)
        anchors.append(Anchor(frame, seg.label))
    return anchors


def max_reaction_frames(fps: float) -> int:
    """Upper bound on an anchor's delay after its true change, in frames (for checks)."""
    return max(1, int(round((REACTION_S[1] + 4 * REACTION_JITTER_S) * fps)))
