"""The synthetic campus along one drive: road layout, roadside objects and road users, and the
truth their geometry implies. ``campus.build_world`` builds it (road users: ``traffic``); the
renderer (``render``, ``texture``) draws it.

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

from .plan import AT, CODES, TR, Kinematics, PlannedSegment
from .styles import RGB, ZoneStyle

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

    def add_side_road(self, s: float, side: int) -> None:
        """A side road joining on ``side`` (-1 left, +1 right) at ``s``."""
        rows = self.row(np.array([s - SIDE_ROAD_HALF_M, s + SIDE_ROAD_HALF_M]))
        self.side_road[(side + 1) // 2, rows[0] : rows[1] + 1] = True

    def add_crosswalk(self, s: float) -> None:
        """A zebra crossing centred on ``s``."""
        rows = self.row(np.array([s - 2.0, s + 2.0]))
        self.crosswalk[rows[0] : rows[1] + 1] = True

    def force_strip(self, s_from: float, s_to: float, side: int) -> None:
        """A parking/bike strip on ``side`` over ``s_from``..``s_to``."""
        rows = self.row(np.array([s_from, s_to]))
        self.strip[(side + 1) // 2, rows[0] : rows[1] + 1] = 2.2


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


def pick(rng: np.random.Generator, items):
    """One of ``items``, uniformly."""
    return items[int(rng.integers(len(items)))]


def jitter_color(rng: np.random.Generator, color: RGB, amount: float) -> RGB:
    """``color`` brightened or darkened by up to ``amount`` (a fraction), plus a little noise."""
    f = 1.0 + rng.uniform(-amount, amount)
    return tuple(int(np.clip(c * f + rng.uniform(-6, 6), 0, 255)) for c in color)  # type: ignore[return-value]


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
