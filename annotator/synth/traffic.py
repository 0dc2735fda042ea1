"""Road users of the synthetic campus: the alerting ones of every AT segment, and the rest.

Every AT segment of the plan gets road users that step, ride, pull out or drive onto the
carriageway when it starts and leave it when it ends (``TrafficBuilder.at_event``); every other
road user stays off the carriageway or beyond DISTANT_TRAFFIC_M (``keep_distant``). The geometric
truth they imply is ``world.truth_labels``.
"""

from __future__ import annotations

import numpy as np

from .plan import AT, Kinematics, PlannedSegment
from .styles import CAR_COLORS, CLOTHES_COLORS, HAIR_COLORS, SKIN_COLORS
from .world import ALERT_Z_M, DISTANT_TRAFFIC_M, HALF_FOV_TAN, KERB_M, VIEW_M, Actor, RoadLayout, World, pick


def _person(rng: np.random.Generator, kind: str, f0: int, s, u, yaw, alerting: bool, stride: float) -> Actor:
    s = np.asarray(s, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    step = np.hypot(np.diff(s, prepend=s[:1]), np.diff(u, prepend=u[:1]))
    return Actor(
        kind=kind, f0=f0, s=s, u=u, yaw=np.broadcast_to(np.asarray(yaw, dtype=np.float64), s.shape).copy(),
        phase=np.cumsum(step) / stride * 2 * np.pi + rng.uniform(0, 2 * np.pi),
        color=pick(rng, CLOTHES_COLORS), color2=pick(rng, CLOTHES_COLORS), skin=pick(rng, SKIN_COLORS),
        hair=pick(rng, HAIR_COLORS), height=rng.uniform(1.55, 1.9), length=0.0, width=0.5, alerting=alerting,
    )


def _car(rng: np.random.Generator, f0: int, s, u, yaw, alerting: bool) -> Actor:
    van = rng.random() < 0.15
    s = np.asarray(s, dtype=np.float64)
    return Actor(
        kind="car", f0=f0, s=s, u=np.asarray(u, dtype=np.float64),
        yaw=np.broadcast_to(np.asarray(yaw, dtype=np.float64), s.shape).copy(), phase=np.zeros_like(s),
        color=pick(rng, CAR_COLORS), color2=(30, 34, 40), skin=(0, 0, 0), hair=(0, 0, 0),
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


class TrafficBuilder:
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
            self.layout.add_crosswalk(s_at)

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
        lay.force_strip(float(s.min()) - 4.0, float(s.max()) + 4.0, side)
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
        lay.add_side_road(s_i, -1)
        lay.add_side_road(s_i, 1)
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
        lay.add_side_road(s_turn, -1)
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
        lay.add_side_road(s_out, 1)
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


def keep_distant(world: World, actor: Actor) -> Actor | None:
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
