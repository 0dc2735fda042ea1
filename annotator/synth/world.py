"""The synthetic campus along one drive: road layout, roadside objects and road users.

Coordinates: ``s`` is arc length along the route (metres), ``u`` the lateral offset from the road's
centre line (metres, positive to the right). The car drives in the right lane. The carriageway is
|u| < half width ``w(s)``; beyond it, per side, an optional parking/bike strip, a kerb, a sidewalk
and then buildings, trees, hedges or a lake.

Alerting traffic is defined geometrically: a road user whose footprint overlaps the carriageway,
no farther than ALERT_Z_M ahead and inside the camera's field of view. Every AT segment of the
plan gets road users that do exactly that during the segment (they step, ride, pull out or drive
onto the carriageway when it starts and leave it when it ends); every other road user stays off
the carriageway or far away (oncoming and leading traffic beyond DISTANT_TRAFFIC_M).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .plan import AT, CODES, TR, Kinematics, PlannedSegment, plan_kinematics, schedule_segments, turn_directions
from .styles import CAR_COLORS, CLOTHES_COLORS, HAIR_COLORS, RGB, SKIN_COLORS, ZoneStyle

DS = 0.1  # ground texture resolution along the road, m
DU = 0.1  # and across it
U_MAX = 26.0  # ground texture covers |u| <= U_MAX; beyond, its edge texels repeat
VIEW_M = 130.0  # objects are drawn up to this far ahead
TEXTURE_AHEAD_M = 220.0  # the ground texture runs this far past the last position
KERB_M = 0.15
SIDE_ROAD_HALF_M = 3.5
ZONE_BLEND_M = 25.0  # styles cross-fade over +-this around a zone boundary
ALERT_Z_M = 16.0  # road users on the carriageway closer than this are alerting
DISTANT_TRAFFIC_M = 36.0  # non-alerting traffic on the carriageway stays farther than this
CAMERA_HEIGHT_M = 1.45
FOCAL_PER_WIDTH = 0.6  # focal length in pixels per image width (about 80 degrees horizontal view)
HALF_FOV_TAN = 0.5 / FOCAL_PER_WIDTH

SIDE_TYPES = ("building", "trees", "open", "hedge", "lake", "wall")
CENTRE_LINES = ("dashed", "solid", "none")


@dataclass(frozen=True)
class Building:
    """A block beside the road: facade plane at ``u_near``, back at ``u_far`` (same sign = side)."""

    s0: float
    s1: float
    u_near: float
    u_far: float
    height: float
    color: RGB
    window: RGB
    floor_h: float  # 0: no windows (hedges, walls)
    bay_w: float
    fill: tuple[float, float]
    roof: RGB | None  # pitched roof colour, None: flat
    layer: int  # 0 buildings and what stands behind hedges/walls, 1 hedges and walls


@dataclass(frozen=True)
class Tree:
    """A roadside tree: trunk to ``trunk_h``, canopy of ``radius`` (or a pine)."""

    s: float
    u: float
    trunk_h: float
    radius: float
    color: RGB
    trunk: RGB
    pine: bool
    layer: int  # 0: behind a hedge/wall (drawn with the buildings), 2: with everything else


@dataclass(frozen=True)
class Pole:
    """A street lamp on the sidewalk, its arm reaching over the road."""

    s: float
    u: float
    height: float
    color: RGB


@dataclass(frozen=True)
class ParkedCar:
    """A car parked in a strip, along the road."""

    s: float
    u: float
    length: float
    width: float
    height: float
    color: RGB


@dataclass
class Actor:
    """A road user over frames ``f0 .. f0+len(s)-1``: position, heading, looks, alerting or not."""

    kind: str  # "pedestrian" | "cyclist" | "car"
    f0: int
    s: np.ndarray  # float64 per frame
    u: np.ndarray
    yaw: np.ndarray  # direction of travel in the (s, u) plane, rad: 0 = +s, +pi/2 = +u
    phase: np.ndarray  # gait / pedal phase, rad
    color: RGB  # shirt or car body
    color2: RGB  # trousers or second colour
    skin: RGB
    hair: RGB
    height: float  # person height, or car height
    length: float  # car length (m), unused for people
    width: float
    alerting: bool  # part of an AT event (checked to be on the carriageway only during it)

    @property
    def f1(self) -> int:
        """One past the last frame."""
        return self.f0 + len(self.s)

    def half_extents(self, j: int) -> tuple[float, float]:
        """Half extents (along s, along u) of the axis-aligned footprint at local index ``j``."""
        if self.kind == "pedestrian":
            return 0.25, 0.25
        length = 1.8 if self.kind == "cyclist" else self.length
        width = 0.6 if self.kind == "cyclist" else self.width
        c, sn = abs(np.cos(self.yaw[j])), abs(np.sin(self.yaw[j]))
        return 0.5 * (length * c + width * sn), 0.5 * (length * sn + width * c)


@dataclass
class RoadLayout:
    """Per-row road geometry on a regular grid of ``s`` (spacing DS, first row at ``s0``)."""

    s0: float
    half_width: np.ndarray  # (R,)
    strip: np.ndarray  # (2, R): [left, right] strip widths
    sidewalk: np.ndarray  # (2, R)
    side_type: np.ndarray  # (2, R) index into SIDE_TYPES
    centre: np.ndarray  # (R,) index into CENTRE_LINES
    zone_a: np.ndarray  # (R,) zone index
    zone_b: np.ndarray  # (R,) zone index being blended in
    zone_t: np.ndarray  # (R,) weight of zone_b
    side_road: np.ndarray  # (2, R) bool
    crosswalk: np.ndarray  # (R,) bool

    @property
    def rows(self) -> int:
        """Rows of the grid."""
        return len(self.half_width)

    def row(self, s: np.ndarray | float) -> np.ndarray:
        """Row index of arc length ``s`` (clipped into the grid)."""
        r = np.round((np.asarray(s, dtype=np.float64) - self.s0) / DS).astype(np.int64)
        return np.clip(r, 0, self.rows - 1)

    def w(self, s: np.ndarray | float) -> np.ndarray:
        """Carriageway half width at ``s``."""
        return self.half_width[self.row(s)]

    def outer_edge(self, side: int, s: np.ndarray | float) -> np.ndarray:
        """|u| where the kerb begins on ``side`` (-1 left, +1 right): carriageway plus strip."""
        r = self.row(s)
        return self.half_width[r] + self.strip[(side + 1) // 2, r]

    def sidewalk_mid(self, side: int, s: np.ndarray | float, frac: float = 0.5) -> np.ndarray:
        """|u| of a line on the sidewalk of ``side`` at fraction ``frac`` of its width."""
        r = self.row(s)
        i = (side + 1) // 2
        return self.half_width[r] + self.strip[i, r] + KERB_M + frac * self.sidewalk[i, r]


@dataclass
class World:
    """Everything needed to render a drive and to check its ground truth."""

    fps: float
    n_frames: int
    zones: tuple[ZoneStyle, ...]
    layout: RoadLayout
    kin: Kinematics
    lateral: np.ndarray  # camera offset right of the centre line, per frame
    labels: np.ndarray  # truth, index into CODES per frame
    segments: list[PlannedSegment]
    buildings: list[Building]
    trees: list[Tree]
    poles: list[Pole]
    parked: list[ParkedCar]
    actors: list[Actor]
    brightness: np.ndarray  # slow cloud-shadow brightness factor per frame
    texture_seed: int


def _pick(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def _jitter_color(rng: np.random.Generator, color: RGB, amount: float) -> RGB:
    f = 1.0 + rng.uniform(-amount, amount)
    return tuple(int(np.clip(c * f + rng.uniform(-6, 6), 0, 255)) for c in color)  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------
# road layout


def _zone_boundaries(kin: Kinematics, n_zones: int) -> list[float]:
    """Arc lengths where zone j+1 begins: equal shares of the drive's time."""
    n = len(kin.s)
    return [float(kin.s[min(n - 1, (j * n) // n_zones)]) for j in range(1, n_zones)]


def build_layout(rng: np.random.Generator, zones: tuple[ZoneStyle, ...], kin: Kinematics) -> RoadLayout:
    """Sections of 25-90 m with their own cross-section and roadside type, per zone style."""
    s0 = -10.0
    s_end = float(kin.s[-1]) + TEXTURE_AHEAD_M
    rows = int(np.ceil((s_end - s0) / DS)) + 1
    s_grid = s0 + DS * np.arange(rows)
    bounds = _zone_boundaries(kin, len(zones))
    zone_idx = np.searchsorted(np.asarray(bounds), s_grid, side="right")
    zone_a = zone_idx.copy()
    zone_b = zone_idx.copy()
    zone_t = np.zeros(rows)
    for j, b in enumerate(bounds):
        near = np.abs(s_grid - b) < ZONE_BLEND_M
        zone_a[near] = j
        zone_b[near] = j + 1
        zone_t[near] = (s_grid[near] - (b - ZONE_BLEND_M)) / (2 * ZONE_BLEND_M)

    half_width = np.zeros(rows)
    strip = np.zeros((2, rows))
    sidewalk = np.zeros((2, rows))
    side_type = np.zeros((2, rows), dtype=np.int64)
    centre = np.zeros(rows, dtype=np.int64)
    r = 0
    while r < rows:
        style = zones[int(zone_idx[r])]
        n = int(rng.uniform(25.0, 90.0) / DS)
        sl = slice(r, min(rows, r + n))
        half_width[sl] = rng.uniform(*style.half_width)
        centre[sl] = rng.choice(3, p=style.centre_line)
        names = [t for t, _ in style.side_types]
        weights = np.array([wt for _, wt in style.side_types])
        for i in range(2):
            strip[i, sl] = 2.2 if rng.random() < style.strip_prob else 0.0
            sidewalk[i, sl] = rng.uniform(*style.sidewalk_width)
            side_type[i, sl] = SIDE_TYPES.index(str(rng.choice(names, p=weights / weights.sum())))
        r += n
    # Widths change gradually over 10 m (a carriageway never steps).
    k = int(10.0 / DS)
    kernel = np.ones(k) / k
    half_width = np.convolve(np.pad(half_width, k, mode="edge"), kernel, mode="same")[k:-k]
    return RoadLayout(
        s0=s0, half_width=half_width, strip=strip, sidewalk=sidewalk, side_type=side_type, centre=centre,
        zone_a=zone_a, zone_b=zone_b, zone_t=zone_t,
        side_road=np.zeros((2, rows), dtype=bool), crosswalk=np.zeros(rows, dtype=bool),
    )


def _add_side_road(layout: RoadLayout, s: float, side: int) -> None:
    rows = layout.row(np.array([s - SIDE_ROAD_HALF_M, s + SIDE_ROAD_HALF_M]))
    layout.side_road[(side + 1) // 2, rows[0] : rows[1] + 1] = True


def _add_crosswalk(layout: RoadLayout, s: float) -> None:
    rows = layout.row(np.array([s - 2.0, s + 2.0]))
    layout.crosswalk[rows[0] : rows[1] + 1] = True


def _force_strip(layout: RoadLayout, s_from: float, s_to: float, side: int) -> None:
    rows = layout.row(np.array([s_from, s_to]))
    layout.strip[(side + 1) // 2, rows[0] : rows[1] + 1] = 2.2


# ----------------------------------------------------------------------------------------------
# road users


def _person(rng: np.random.Generator, kind: str, f0: int, s, u, yaw, alerting: bool, stride: float) -> Actor:
    s = np.asarray(s, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    step = np.hypot(np.diff(s, prepend=s[:1]), np.diff(u, prepend=u[:1]))
    return Actor(
        kind=kind, f0=f0, s=s, u=u, yaw=np.broadcast_to(np.asarray(yaw, dtype=np.float64), s.shape).copy(),
        phase=np.cumsum(step) / stride * 2 * np.pi + rng.uniform(0, 2 * np.pi),
        color=_pick(rng, CLOTHES_COLORS), color2=_pick(rng, CLOTHES_COLORS), skin=_pick(rng, SKIN_COLORS),
        hair=_pick(rng, HAIR_COLORS), height=rng.uniform(1.55, 1.9), length=0.0, width=0.5, alerting=alerting,
    )


def _car(rng: np.random.Generator, f0: int, s, u, yaw, alerting: bool) -> Actor:
    van = rng.random() < 0.15
    s = np.asarray(s, dtype=np.float64)
    return Actor(
        kind="car", f0=f0, s=s, u=np.asarray(u, dtype=np.float64),
        yaw=np.broadcast_to(np.asarray(yaw, dtype=np.float64), s.shape).copy(), phase=np.zeros_like(s),
        color=_pick(rng, CAR_COLORS), color2=(30, 34, 40), skin=(0, 0, 0), hair=(0, 0, 0),
        height=1.95 if van else 1.45, length=5.0 if van else 4.4, width=1.85, alerting=alerting,
    )


def _frames_between(t0: float, t1: float, fps: float, n_frames: int) -> np.ndarray:
    """Frame indices k with t0 <= k/fps <= t1, clipped to the drive."""
    k0 = max(0, int(np.ceil(t0 * fps - 1e-9)))
    k1 = min(n_frames - 1, int(np.floor(t1 * fps + 1e-9)))
    return np.arange(k0, k1 + 1)


def lateral_profile(tk: np.ndarray, t_in: float, t_out: float, d_lane: float, d_side: float,
                    v_lat: float) -> np.ndarray:
    """Depth ``d`` of a footprint inside the carriageway edge at times ``tk``: d_side (< 0, off
    the carriageway), rising at ``v_lat`` through 0 at t_in to d_lane, falling through 0 at t_out.
    A short stay moves faster sideways, so that the way in and the way out never overlap."""
    v_lat = max(v_lat, 2.0 * d_lane / (0.9 * (t_out - t_in)))
    times = [t_in - (-d_side) / v_lat, t_in, t_in + d_lane / v_lat, t_out - d_lane / v_lat, t_out,
             t_out + (-d_side) / v_lat]
    return np.interp(tk, times, [d_side, 0.0, d_lane, d_lane, 0.0, d_side])


class _EventBuilder:
    """Creates the alerting road users of AT segments and the non-alerting traffic."""

    def __init__(self, rng: np.random.Generator, layout: RoadLayout, kin: Kinematics, fps: float, n_frames: int):
        self.rng, self.layout, self.kin, self.fps, self.n = rng, layout, kin, fps, n_frames
        self.actors: list[Actor] = []
        self.reserved: list[tuple[int, float, float]] = []  # (side, s0, s1) kept free of parked cars

    def _reserve_both(self, s: float, half: float) -> None:
        """No parked cars within +-half of s on either side: they would hide the road user."""
        self.reserved += [(-1, s - half, s + half), (1, s - half, s + half)]

    def _min_view_z(self, seg: PlannedSegment, side: int) -> float:
        """Closest distance at which a road user at the carriageway edge on ``side`` is in view."""
        s = self.kin.s[seg.start : seg.end + 1]
        w = float(self.layout.w(s).max())
        e = 0.5 * float(self.layout.w(s).min()) - 0.3  # the camera's lateral offset, minus its drift
        return abs(side * w - e) / HALF_FOV_TAN + 0.6

    def t(self, k) -> np.ndarray:
        """Time in seconds of frame(s) ``k``."""
        return np.asarray(k, dtype=np.float64) / self.fps

    # --- AT events -------------------------------------------------------------------------
    def at_event(self, seg: PlannedSegment) -> None:
        """Road users that make ``seg`` alerting; longer segments may get a second, different
        event strictly inside the first one (more road users to learn from, same truth)."""
        builders = {
            "ped_cross": self.ped_cross,
            "ped_along": self.ped_along,
            "cyclist_ahead": self.cyclist_ahead,
            "car_cutin": self.car_cutin,
            "car_cross": self.car_cross,
        }
        builders[seg.event](seg)
        rng = self.rng
        if seg.length >= 4 * self.fps and rng.random() < 0.5:
            kind = str(rng.choice([e for e in ("ped_cross", "car_cross", "ped_along") if e != seg.event]))
            slack = seg.length - int(2.5 * self.fps)
            lead = int(rng.integers(int(0.3 * self.fps), max(int(0.3 * self.fps) + 1, slack // 2 + 1)))
            tail = int(rng.integers(int(0.3 * self.fps), max(int(0.3 * self.fps) + 1, slack - lead + 1)))
            inner = PlannedSegment(AT, seg.start + lead, seg.end - tail, kind)
            builders[kind](inner, extra_m=rng.uniform(2.0, 4.0))

    def _travel(self, seg: PlannedSegment) -> float:
        return float(self.kin.s[seg.end] - self.kin.s[seg.start])

    def _crossing(self, seg: PlannedSegment, s_at: float, side_in: int, t_in: float, t_out: float,
                  half_u: float, kind: str, speed_extra: float = 0.0) -> None:
        """A person (or cyclist) crossing at fixed ``s_at`` from ``side_in``; on the carriageway
        (footprint overlapping |u| < w) exactly for t_in < t < t_out."""
        lay, rng = self.layout, self.rng
        edge = float(lay.w(s_at)) + half_u
        v = 2 * edge / (t_out - t_in)
        start_u = float(lay.sidewalk_mid(side_in, s_at, rng.uniform(0.3, 0.9)))
        end_u = float(lay.sidewalk_mid(-side_in, s_at, rng.uniform(0.3, 0.9)))
        t_start = t_in - max(0.0, start_u - edge) / v - rng.uniform(0.0, 1.5)
        t_end = t_out + max(0.0, end_u - edge) / v
        ks = _frames_between(t_start, t_end, self.fps, self.n)
        tk = self.t(ks)
        # Before and after the crossing they stand or walk along the sidewalk.
        u = side_in * edge - side_in * v * (tk - t_in)
        u = np.where(side_in * u > start_u, side_in * start_u, u)
        u = np.where(-side_in * u > end_u, -side_in * end_u, u)
        s = np.full(len(ks), s_at)
        yaw = np.full(len(ks), -side_in * np.pi / 2)
        if kind == "pedestrian":
            self.actors.append(_person(rng, "pedestrian", int(ks[0]), s, u, yaw, True, stride=1.3))
        else:
            self.actors.append(_person(rng, "cyclist", int(ks[0]), s, u, yaw, True, stride=2.1))

    def ped_cross(self, seg: PlannedSegment, extra_m: float = 0.0) -> None:
        """One to three pedestrians cross the road ahead (the car stops for them)."""
        rng = self.rng
        z0 = min(ALERT_Z_M - 1.0, self._travel(seg) + max(rng.uniform(7.0, 8.5), self._min_view_z(seg, -1)) + extra_m)
        s_at = float(self.kin.s[seg.start]) + z0
        self._reserve_both(s_at, 7.0)
        t_in, t_out = (seg.start - 0.5) / self.fps, (seg.end + 0.5) / self.fps
        side = 1 if rng.random() < 0.5 else -1
        self._crossing(seg, s_at, side, t_in, t_out, 0.25, "pedestrian")
        span = t_out - t_in
        for _ in range(int(rng.choice(3, p=[0.15, 0.45, 0.4]))):
            d_in, d_out = rng.uniform(0.1, 0.35) * span, rng.uniform(0.05, 0.25) * span
            companion_side = side if rng.random() < 0.7 else -side
            self._crossing(seg, s_at + rng.uniform(-1.2, 1.8), companion_side, t_in + d_in, t_out - d_out,
                           0.25, "pedestrian")
        if rng.random() < 0.5:
            _add_crosswalk(self.layout, s_at)

    def ped_along(self, seg: PlannedSegment, extra_m: float = 0.0) -> None:
        """A pedestrian steps onto the road, walks along it in the lane ahead and steps off."""
        rng, lay = self.rng, self.layout
        side = 1 if rng.random() < 0.65 else -1
        direction = 1 if rng.random() < 0.6 else -1
        v_walk = rng.uniform(0.9, 1.4)
        t_in, t_out = (seg.start - 0.5) / self.fps, (seg.end + 0.5) / self.fps
        ks = _frames_between(t_in - 2.5, t_out + 2.5, self.fps, self.n)
        tk = self.t(ks)
        inside = (ks >= seg.start) & (ks <= seg.end)
        z_min = max(rng.uniform(5.5, 7.5), self._min_view_z(seg, side)) + extra_m
        # Walking towards the car shortens the gap on top of the car's creep; if the pedestrian
        # would start beyond the alert distance, they walk the car's way (or stand) instead.
        for direction, v_walk in ((direction, v_walk), (1, v_walk), (1, 0.0)):
            g = direction * v_walk * tk - self.kin.s[ks]
            if np.ptp(g[inside]) + z_min < ALERT_Z_M - 1.5:
                break
        s_p0 = z_min - g[inside].min()
        s = s_p0 + direction * v_walk * tk
        self._reserve_both(float(s[inside].mean()), 10.0)
        w = lay.w(s)
        d_lane = rng.uniform(1.3, 2.0)  # well inside the lane, not along the kerb
        d_side = -float((lay.outer_edge(side, s) - w).max() + KERB_M + 0.6)
        d = lateral_profile(tk, t_in, t_out, d_lane, d_side, 1.2)
        u = side * (w + 0.25 - d)
        yaw = np.where(direction > 0, 0.0, np.pi)
        self.actors.append(_person(rng, "pedestrian", int(ks[0]), s, u, yaw, True, stride=1.3))

    def cyclist_ahead(self, seg: PlannedSegment, extra_m: float = 0.0) -> None:
        """A cyclist swerves from the roadside into the lane ahead, rides there, and swerves out."""
        rng, lay, kin = self.rng, self.layout, self.kin
        side = 1 if rng.random() < 0.8 else -1
        t_in, t_out = (seg.start - 0.5) / self.fps, (seg.end + 0.5) / self.fps
        ks = _frames_between(t_in - 2.0, t_out + 3.0, self.fps, self.n)
        tk = self.t(ks)
        z_b = max(rng.uniform(5.5, 8.0), self._min_view_z(seg, side)) + extra_m
        z_a = z_b + rng.uniform(0.5, 2.5)
        z = np.interp(tk, [t_in, t_out], [z_a, z_b])
        s = kin.s[ks] + z
        self._reserve_both(float(s[(tk >= t_in) & (tk <= t_out)].mean()), 12.0)
        # Before: riding at 4 m/s towards the point where it swerves in; after: riding on at its speed.
        before, after = tk < t_in, tk > t_out
        k_in = int(np.argmax(~before))
        s[before] = s[k_in] - 4.0 * (t_in - tk[before])
        if after.any():
            k_out = int(np.argmax(after)) - 1
            v_out = max(3.0, float(kin.speed[ks[k_out]]))
            s[after] = s[k_out] + v_out * (tk[after] - tk[k_out])
        w = lay.w(s)
        d_lane = 0.3 + 0.5 * float(w.min()) + rng.uniform(-0.3, 0.2)
        d_side = -(float((lay.outer_edge(side, s) - w).max()) + KERB_M + 0.5)
        d = lateral_profile(tk, t_in, t_out, d_lane, d_side, 2.2)
        u = side * (w + 0.3 - d)
        self.actors.append(_person(rng, "cyclist", int(ks[0]), s, u, np.zeros(len(ks)), True, stride=2.1))
        if rng.random() < 0.4:
            # A second cyclist a little ahead, joining later and leaving earlier (inside the segment).
            d2 = lateral_profile(tk, t_in + 0.4, t_out - 0.4, d_lane + 0.7, d_side, 2.2)
            u2 = side * (w + 0.3 - d2)
            self.actors.append(_person(rng, "cyclist", int(ks[0]), s + rng.uniform(1.5, 3.0), u2,
                                       np.zeros(len(ks)), True, stride=2.1))

    def car_cutin(self, seg: PlannedSegment, extra_m: float = 0.0) -> None:
        """A car pulls out of the parking strip into the lane ahead, drives there, and pulls in again."""
        rng, lay, kin = self.rng, self.layout, self.kin
        side = 1
        t_in, t_out = (seg.start - 0.5) / self.fps, (seg.end + 0.5) / self.fps
        ks = _frames_between(t_in - 3.0, t_out + 4.0, self.fps, self.n)
        tk = self.t(ks)
        inside = (ks >= seg.start) & (ks <= seg.end)
        # Speed: parked, accelerates to the car's crawl speed, parks again after pulling in.
        v_follow = float(kin.speed[seg.start : seg.end + 1].mean())
        v = np.interp(tk, [t_in - 1.6, t_in + 0.4, t_out - 0.2, t_out + 1.8], [0.0, v_follow, v_follow, 0.0])
        s_rel = np.concatenate([[0.0], np.cumsum(v[:-1] / self.fps)])
        z_target = rng.uniform(8.5, 11.0) + extra_m
        s_park = kin.s[seg.start] + z_target - s_rel[int(np.argmax(inside))]
        s = s_park + s_rel
        _force_strip(lay, float(s.min()) - 4.0, float(s.max()) + 4.0, side)
        self.reserved.append((side, float(s.min()) - 5.0, float(s.max()) + 5.0))
        w = lay.w(s)
        car = _car(rng, int(ks[0]), s, np.zeros_like(s), np.zeros_like(s), True)
        half_u = 0.5 * car.width
        d_lane = 0.5 * float(w.min()) + half_u - 0.2
        d_side = half_u - 1.1  # parked with its centre 1.1 m outside the carriageway edge
        d = lateral_profile(tk, t_in, t_out, d_lane, d_side, 1.3)
        # Heading follows the path; the footprint's lateral half extent grows with the heading, so
        # place the centre where the footprint's inner edge is exactly ``d`` inside the carriageway.
        yaw = np.zeros_like(s)
        for _ in range(4):
            car.yaw = yaw
            hu = np.array([car.half_extents(j)[1] for j in range(len(s))])
            u = side * (w + hu - d)
            yaw = np.where(v > 0.3, np.clip(np.arctan2(np.gradient(u), np.gradient(s) + 1e-6), -0.25, 0.25), 0.0)
        car.u = u
        self.actors.append(car)

    def car_cross(self, seg: PlannedSegment, extra_m: float = 0.0) -> None:
        """One or two cars cross an intersection ahead, covering the whole segment between them."""
        rng, lay = self.rng, self.layout
        z0 = min(ALERT_Z_M - 1.0, self._travel(seg) + max(rng.uniform(7.5, 9.5), self._min_view_z(seg, -1) + 1.0) + extra_m)
        s_i = float(self.kin.s[seg.start]) + z0
        _add_side_road(lay, s_i, -1)
        _add_side_road(lay, s_i, 1)
        t_in, t_out = (seg.start - 0.5) / self.fps, (seg.end + 0.5) / self.fps
        span = t_out - t_in
        if span <= 3.6:
            plans = [(1 if rng.random() < 0.5 else -1, t_in, t_out)]
        else:
            first = 1 if rng.random() < 0.5 else -1
            cut = rng.uniform(0.5, 0.6) * span
            plans = [(first, t_in, t_in + cut + rng.uniform(0.3, 0.8)), (-first, t_in + cut, t_out)]
        for from_side, a, b in plans:
            s_lane = s_i + (-1.5 if from_side < 0 else 1.5)  # right-hand traffic on the side road
            car = _car(rng, 0, [0.0], [0.0], [0.0], True)
            edge = float(lay.w(s_lane)) + 0.5 * car.length
            v = 2 * edge / (b - a)
            ks = _frames_between(a - 30.0 / v, b + 30.0 / v, self.fps, self.n)
            tk = self.t(ks)
            car.f0 = int(ks[0])
            car.u = from_side * edge - from_side * v * (tk - a)
            car.s = np.full(len(ks), s_lane)
            car.yaw = np.full(len(ks), -from_side * np.pi / 2)
            car.phase = np.zeros(len(ks))
            self.actors.append(car)

    # --- non-alerting traffic -------------------------------------------------------------
    def sidewalk_people(self, zones_of_s) -> None:
        """Pedestrians walking or waiting on the sidewalks, cyclists riding at the roadside."""
        rng, kin = self.rng, self.kin
        s_lo, s_hi = float(kin.s[0]) - 20.0, float(kin.s[-1]) + VIEW_M
        s_at = s_lo
        while s_at < s_hi:
            style = zones_of_s(s_at)
            s_at += rng.exponential(100.0 / style.pedestrian_rate)
            side = 1 if rng.random() < 0.5 else -1
            standing = rng.random() < 0.08
            speed = 0.0 if standing else rng.uniform(0.8, 1.6) * (1 if rng.random() < 0.5 else -1)
            frac = rng.uniform(0.15, 0.45) if standing else rng.uniform(0.3, 0.9)
            self._along_sidewalk(s_at, side, speed, frac, "pedestrian")
        s_at = s_lo
        while s_at < s_hi:
            style = zones_of_s(s_at)
            s_at += rng.exponential(100.0 / style.cyclist_rate)
            side = 1 if rng.random() < 0.6 else -1
            self._along_sidewalk(s_at, side, rng.uniform(3.0, 5.0), rng.uniform(0.4, 0.8), "cyclist")

    def _along_sidewalk(self, s_start: float, side: int, speed: float, frac: float, kind: str) -> None:
        kin = self.kin
        tk = self.t(np.arange(self.n))
        s = s_start + speed * tk
        z = s - kin.s
        visible = np.flatnonzero((z > -3.0) & (z < VIEW_M))
        if len(visible) == 0:
            return
        ks = np.arange(visible[0], visible[-1] + 1)
        s = s[ks]
        u = side * self.layout.sidewalk_mid(side, s, frac)
        # Keep people on their own side even where the road widens under them.
        u = side * np.maximum(side * u, self.layout.outer_edge(side, s) + KERB_M + 0.3)
        yaw = 0.0 if speed >= 0 else np.pi
        stride = 1.3 if kind == "pedestrian" else 2.1
        actor = _person(self.rng, kind, int(ks[0]), s, u, np.full(len(ks), yaw), False, stride)
        if speed == 0:
            actor.phase[:] = 0.0
        self.actors.append(actor)

    def distant_traffic(self) -> None:
        """Oncoming cars that turn off into a side road far ahead, and cars that pull out far ahead
        and drive away: on the carriageway, but never closer than DISTANT_TRAFFIC_M."""
        rng = self.rng
        t_total = self.n / self.fps
        t_at = rng.uniform(2.0, 8.0)
        while t_at < t_total:
            k_turn = min(self.n - 1, int(t_at * self.fps))
            if rng.random() < 0.65:
                self._oncoming(k_turn)
            else:
                self._leading(k_turn)
            t_at += rng.uniform(6.0, 16.0)

    def _oncoming(self, k_turn: int) -> None:
        rng, lay, kin = self.rng, self.layout, self.kin
        s_turn = float(kin.s[k_turn]) + rng.uniform(DISTANT_TRAFFIC_M + 10.0, DISTANT_TRAFFIC_M + 22.0)
        _add_side_road(lay, s_turn, -1)
        v = rng.uniform(6.0, 9.0)
        w = float(lay.w(s_turn))
        t_turn = k_turn / self.fps
        ks = _frames_between(t_turn - 10.0, t_turn + 3.0, self.fps, self.n)
        tk = self.t(ks)
        # Approach along the left lane towards -s, then turn left (their right) into the side road.
        approach = tk <= t_turn
        s = np.where(approach, s_turn + v * (t_turn - tk), s_turn)
        lane_u = -0.5 * w
        turn = np.clip((tk - t_turn) / 1.4, 0.0, 1.0)
        u = np.where(approach, lane_u, lane_u - (w + 10.0) * turn ** 1.5)
        s = np.where(approach, s, s_turn - 1.5 * np.sin(turn * np.pi / 2))
        yaw = np.where(approach, np.pi, np.pi + turn * np.pi / 2)
        z = s - kin.s[ks]
        keep = z < VIEW_M + 5
        if not keep.any():
            return
        ks, s, u, yaw = ks[keep], s[keep], u[keep], yaw[keep]
        ks = np.arange(ks[0], ks[0] + len(ks))
        self.actors.append(_car(rng, int(ks[0]), s, u, yaw, False))

    def _leading(self, k_out: int) -> None:
        rng, lay, kin = self.rng, self.layout, self.kin
        s_out = float(kin.s[k_out]) + rng.uniform(DISTANT_TRAFFIC_M + 14.0, DISTANT_TRAFFIC_M + 30.0)
        _add_side_road(lay, s_out, 1)
        w = float(lay.w(s_out))
        t_out = k_out / self.fps
        ks = _frames_between(t_out - 1.0, t_out + 20.0, self.fps, self.n)
        tk = self.t(ks)
        turn = np.clip((tk - (t_out - 1.0)) / 1.6, 0.0, 1.0)
        # Faster than the car will ever drive in the next 20 s: it can only pull away.
        v = float(kin.speed[k_out : k_out + int(20 * self.fps) + 1].max()) + 2.5
        s = s_out + np.where(turn < 1.0, 2.0 * turn, 2.0 + v * (tk - (t_out + 0.6)))
        u = 0.5 * w + (w + 8.0) * (1.0 - turn) ** 1.5
        yaw = -0.5 * np.pi * (1.0 - turn)
        z = s - kin.s[ks]
        keep = z < VIEW_M + 5
        if not keep.any():
            return
        end = int(np.flatnonzero(keep)[-1]) + 1
        self.actors.append(_car(rng, int(ks[0]), s[:end], u[:end], yaw[:end], False))


# ----------------------------------------------------------------------------------------------
# static roadside objects


def _blocked(layout: RoadLayout, side: int, s0: float, s1: float) -> bool:
    rows = layout.row(np.array([s0, s1]))
    return bool(layout.side_road[(side + 1) // 2, rows[0] : rows[1] + 1].any())


def build_statics(rng: np.random.Generator, layout: RoadLayout, zones: tuple[ZoneStyle, ...],
                  s_hi: float) -> tuple[list[Building], list[Tree], list[Pole], list[ParkedCar]]:
    """Buildings, hedges, walls, trees, street lamps and parked cars along both sides."""
    buildings: list[Building] = []
    trees: list[Tree] = []
    poles: list[Pole] = []
    parked: list[ParkedCar] = []
    rows = layout.rows
    st = layout.side_type

    def style_at(s: float) -> ZoneStyle:
        r = int(layout.row(s))
        return zones[int(layout.zone_b[r] if layout.zone_t[r] > 0.5 else layout.zone_a[r])]

    def back_of(side: int, s_from: float, s_to: float) -> float:
        """|u| where the sidewalk ends, the widest over [s_from, s_to]."""
        return float(layout.sidewalk_mid(side, np.linspace(s_from, s_to, 8), 1.0).max())

    def add_tree(s: float, u: float, style: ZoneStyle, layer: int) -> None:
        radius = rng.uniform(*style.canopy_radius)
        trees.append(Tree(s, u, rng.uniform(2.0, 3.6), radius, _jitter_color(rng, _pick(rng, style.canopy_colors), 0.12),
                          style.trunk_color, bool(rng.random() < style.pine_share), layer))

    for i, side in ((0, -1), (1, 1)):
        # Runs of one side type form a section.
        change = np.flatnonzero(np.diff(st[i]) != 0) + 1
        starts = np.r_[0, change]
        ends = np.r_[change, rows]
        for r0, r1 in zip(starts, ends):
            s0 = layout.s0 + r0 * DS
            s1 = min(layout.s0 + r1 * DS, s_hi)
            if s1 <= s0:
                continue
            kind = SIDE_TYPES[int(st[i, r0])]
            style = style_at(0.5 * (s0 + s1))
            tree_rate = style.tree_rate if kind == "trees" else style.tree_rate * 0.25
            if kind == "building":
                s = s0 + rng.uniform(0.0, 6.0)
                while s < s1 - 8.0:
                    length = rng.uniform(14.0, 40.0)
                    e = min(s + length, s1)
                    if not _blocked(layout, side, s - 1.0, e + 1.0):
                        near = back_of(side, s, e) + rng.uniform(*style.building_setback)
                        buildings.append(Building(
                            s, e, side * near, side * (near + rng.uniform(*style.building_depth)),
                            rng.uniform(*style.building_height), _jitter_color(rng, _pick(rng, style.facade_colors), 0.08),
                            _pick(rng, style.window_colors), style.floor_height, style.bay_width, style.window_fill,
                            style.roof_color if style.pitched_roofs and rng.random() < 0.7 else None, 0))
                    s = e + rng.uniform(3.0, 12.0)
            elif kind in ("hedge", "wall"):
                hedge = kind == "hedge"
                color = _jitter_color(rng, (70, 112, 58) if hedge else style.wall_color, 0.1)
                height = rng.uniform(0.8, 1.3) if hedge else rng.uniform(1.7, 2.4)
                s = s0
                while s < s1 - 2.0:
                    e = min(s1, s + rng.uniform(20.0, 60.0))
                    if not _blocked(layout, side, s, e):
                        near = back_of(side, s, e) + 0.3
                        buildings.append(Building(s, e, side * near, side * (near + 0.7), height, color, color,
                                                  0.0, 1.0, (0.0, 0.0), None, 1))
                    s = e + rng.uniform(2.0, 6.0)
                # Trees behind the hedge or wall peek over it.
                n = rng.poisson(style.tree_rate * (s1 - s0) / 100.0)
                for ts in rng.uniform(s0, s1, n):
                    if not _blocked(layout, side, ts - 3, ts + 3):
                        add_tree(float(ts), side * (back_of(side, ts - 3, ts + 3) + rng.uniform(2.0, 6.0)), style, 0)
            if kind == "trees" and rng.random() < 0.5:
                # An avenue: regular trees at the sidewalk's outer edge.
                spacing = rng.uniform(7.0, 11.0)
                for ts in np.arange(s0 + rng.uniform(0, spacing), s1, spacing):
                    if not _blocked(layout, side, ts - 3, ts + 3):
                        add_tree(float(ts), side * float(layout.sidewalk_mid(side, ts, 0.85)), style, 2)
            if kind not in ("hedge", "wall"):
                n = rng.poisson(tree_rate * (s1 - s0) / 100.0)
                for ts in rng.uniform(s0, s1, n):
                    if not _blocked(layout, side, ts - 3, ts + 3):
                        add_tree(float(ts), side * (back_of(side, ts - 3, ts + 3)
                                                    + rng.uniform(0.8, 4.0 if kind != "lake" else 1.2)), style, 2)
        # Parked cars fill strips.
        has_strip = layout.strip[i] > 0
        s = layout.s0 + 2.0
        while s < s_hi:
            style = style_at(s)
            s += rng.exponential(100.0 / style.parked_rate) + 5.5
            if s >= s_hi:
                break
            r = int(layout.row(s))
            r_lo, r_hi = layout.row(np.array([s - 2.6, s + 2.6]))
            if not has_strip[r_lo : r_hi + 1].all() or _blocked(layout, side, s - 3.0, s + 3.0):
                continue
            van = rng.random() < 0.15
            u = side * (layout.half_width[r] + 1.1 + rng.uniform(-0.1, 0.1))
            parked.append(ParkedCar(s, u, 5.0 if van else 4.4, 1.85, 1.95 if van else 1.45,
                                    _pick(rng, CAR_COLORS)))
    # Street lamps on the right at the kerb, on the left now and then.
    for side, share in ((1, 1.0), (-1, 0.4)):
        s = layout.s0
        while s < s_hi:
            style = style_at(s)
            if style.pole_spacing <= 0:
                break
            s += style.pole_spacing * rng.uniform(0.85, 1.15)
            if rng.random() < share and not _blocked(layout, side, s - 1, s + 1):
                poles.append(Pole(s, side * float(layout.outer_edge(side, s) + KERB_M + 0.35), rng.uniform(6.5, 8.0),
                                  style.pole_color))
    buildings.sort(key=lambda b: b.s0)
    trees.sort(key=lambda t: t.s)
    poles.sort(key=lambda p: p.s)
    parked.sort(key=lambda c: c.s)
    return buildings, trees, poles, parked


# ----------------------------------------------------------------------------------------------
# truth from geometry


def in_view_on_carriageway(world: World, actor: Actor, j: int) -> bool:
    """Is ``actor`` (local frame index ``j``) an alert: on the carriageway, close ahead, in view?"""
    k = actor.f0 + j
    s, u = float(actor.s[j]), float(actor.u[j])
    hs, hu = actor.half_extents(j)
    z_near = s - hs - float(world.kin.s[k])
    z_far = s + hs - float(world.kin.s[k])
    if z_far <= 0.5 or z_near > ALERT_Z_M:
        return False
    w = float(world.layout.w(s))
    if abs(u) - hu >= w:
        return False
    # The part on the carriageway must be inside the horizontal field of view.
    lo, hi = max(u - hu, -w), min(u + hu, w)
    z = max(z_near, 0.5)
    e = float(world.lateral[k])
    bend = 0.5 * float(world.kin.curvature[k]) * z * z
    x_lo, x_hi = (lo - e - bend) / z, (hi - e - bend) / z
    return x_hi > -HALF_FOV_TAN and x_lo < HALF_FOV_TAN


def alert_frames(world: World, actors: list[Actor] | None = None) -> np.ndarray:
    """Boolean per frame: some road user is an alert (see ``in_view_on_carriageway``)."""
    out = np.zeros(world.n_frames, dtype=bool)
    for actor in world.actors if actors is None else actors:
        for j in range(len(actor.s)):
            k = actor.f0 + j
            if not out[k] and in_view_on_carriageway(world, actor, j):
                out[k] = True
    return out


def truth_labels(world: World) -> np.ndarray:
    """Truth per frame from the scene itself: TR where the car turns, else AT where some road
    user is an alert, else SR."""
    labels = np.full(world.n_frames, CODES.index("SR"), dtype=np.int64)
    labels[alert_frames(world)] = CODES.index(AT)
    for seg in world.segments:
        if seg.label == TR:
            labels[seg.start : seg.end + 1] = CODES.index(TR)
    return labels


def _keep_distant(world: World, actor: Actor) -> Actor | None:
    """Cut a non-alerting road user off at the first frame it would come close on the carriageway."""
    for j in range(len(actor.s)):
        k = actor.f0 + j
        hs, hu = actor.half_extents(j)
        on_road = abs(float(actor.u[j])) - hu < float(world.layout.w(actor.s[j]))
        if on_road and float(actor.s[j]) - hs - float(world.kin.s[k]) < DISTANT_TRAFFIC_M:
            if j == 0:
                return None
            for name in ("s", "u", "yaw", "phase"):
                setattr(actor, name, getattr(actor, name)[:j])
            return actor
    return actor


def build_world(seed: np.random.SeedSequence, zones: tuple[ZoneStyle, ...], n_frames: int, fps: float) -> World:
    """Plan, layout, road users and roadside objects of one drive; truth from the scene geometry.

    Raises RuntimeError if the geometric truth strays from the plan by more than a few frames at a
    segment boundary (a generator bug, never a user error).
    """
    r_plan, r_kin, r_layout, r_events, r_statics, r_misc = (np.random.default_rng(s) for s in seed.spawn(6))
    segments = schedule_segments(r_plan, n_frames, fps)
    kin = plan_kinematics(r_kin, segments, n_frames, fps)
    segments = turn_directions(segments, kin)
    layout = build_layout(r_layout, zones, kin)

    def style_of_s(s: float) -> ZoneStyle:
        return zones[int(layout.zone_a[int(layout.row(s))])]

    events = _EventBuilder(r_events, layout, kin, fps, n_frames)
    for seg in segments:
        if seg.label == AT:
            events.at_event(seg)
    events.distant_traffic()
    events.sidewalk_people(style_of_s)
    # Side roads and crosswalks where nothing happens: neither may give a category away.
    s_hi = float(kin.s[-1]) + VIEW_M + 10.0
    s = r_misc.uniform(20.0, 80.0)
    while s < s_hi:
        _add_side_road(layout, s, 1 if r_misc.random() < 0.5 else -1)
        s += r_misc.uniform(60.0, 180.0)
    s = r_misc.uniform(40.0, 120.0)
    while s < s_hi:
        _add_crosswalk(layout, s)
        s += r_misc.uniform(90.0, 260.0)
    buildings, trees, poles, parked = build_statics(r_statics, layout, zones, s_hi)
    parked = [c for c in parked
              if not any(np.sign(c.u) == side and c.s + 0.5 * c.length >= lo and c.s - 0.5 * c.length <= hi
                         for side, lo, hi in events.reserved)]
    drift = r_misc.normal(0.0, 1.0, n_frames)
    k = max(3, int(5 * fps))
    drift = np.convolve(np.pad(drift, k, mode="edge"), np.hanning(k) / np.hanning(k).sum(), mode="same")[k:-k]
    drift = 0.25 * drift / max(1e-9, float(np.abs(drift).max()))
    lateral = 0.5 * layout.w(kin.s) + drift
    bright = r_misc.normal(0.0, 1.0, n_frames + 2 * int(12 * fps))
    # Clouds passing the sun: brightness wanders by up to +-20 % over a few seconds, in every category.
    kb = int(4 * fps)
    bright = np.convolve(bright, np.hanning(kb) / np.hanning(kb).sum(), mode="same")[int(12 * fps): int(12 * fps) + n_frames]
    brightness = 1.0 + 0.2 * bright / max(1e-9, float(np.abs(bright).max()))
    world = World(
        fps=fps, n_frames=n_frames, zones=zones, layout=layout, kin=kin, lateral=lateral,
        labels=np.zeros(n_frames, dtype=np.int64), segments=segments, buildings=buildings, trees=trees,
        poles=poles, parked=parked, actors=[], brightness=brightness,
        texture_seed=int(r_misc.integers(2**31)),
    )
    kept = []
    for actor in events.actors:
        if not actor.alerting:
            actor = _keep_distant(world, actor)
        if actor is not None and len(actor.s):
            kept.append(actor)
    world.actors = kept
    world.labels = truth_labels(world)
    _check_against_plan(world)
    return world


BOUNDARY_SLACK_FRAMES = 8


def _check_against_plan(world: World) -> None:
    planned = np.zeros(world.n_frames, dtype=bool)
    boundaries = []
    for seg in world.segments:
        if seg.label == AT:
            planned[seg.start : seg.end + 1] = True
            boundaries += [seg.start, seg.end + 1]
    actual = world.labels == CODES.index(AT)
    bad = np.flatnonzero(planned != actual)
    if len(bad) and boundaries:
        distance = np.abs(bad[:, None] - np.asarray(boundaries)[None, :]).min(axis=1)
        bad = bad[distance > BOUNDARY_SLACK_FRAMES]
    if len(bad):
        raise RuntimeError(f"synthetic drive: alert geometry disagrees with the plan at frames {bad[:10].tolist()}")
