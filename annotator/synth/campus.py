"""One drive's synthetic campus, built: road layout, roadside objects, road users and the truth.

``build_world`` plans the drive (``plan``), lays out the road section by section in the zones'
styles, adds the road users (``traffic``) and the buildings, trees, lamps and parked cars beside
the road, and takes the truth from the scene geometry (``world.truth_labels``), checked against
the plan.
"""

from __future__ import annotations

import numpy as np

from .plan import AT, CODES, Kinematics, plan_kinematics, schedule_segments, turn_directions
from .styles import CAR_COLORS, ZoneStyle
from .traffic import TrafficBuilder, keep_distant
from .world import (
    DS,
    KERB_M,
    SIDE_TYPES,
    TEXTURE_AHEAD_M,
    VIEW_M,
    ZONE_BLEND_M,
    Building,
    ParkedCar,
    Pole,
    RoadLayout,
    Tree,
    World,
    jitter_color,
    pick,
    truth_labels,
)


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
        trees.append(Tree(s, u, rng.uniform(2.0, 3.6), radius, jitter_color(rng, pick(rng, style.canopy_colors), 0.12),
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
                            rng.uniform(*style.building_height), jitter_color(rng, pick(rng, style.facade_colors), 0.08),
                            pick(rng, style.window_colors), style.floor_height, style.bay_width, style.window_fill,
                            style.roof_color if style.pitched_roofs and rng.random() < 0.7 else None, 0))
                    s = e + rng.uniform(3.0, 12.0)
            elif kind in ("hedge", "wall"):
                hedge = kind == "hedge"
                color = jitter_color(rng, (70, 112, 58) if hedge else style.wall_color, 0.1)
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
                                    pick(rng, CAR_COLORS)))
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

    events = TrafficBuilder(r_events, layout, kin, fps, n_frames)
    for seg in segments:
        if seg.label == AT:
            events.at_event(seg)
    events.distant_traffic()
    events.sidewalk_people(style_of_s)
    # Side roads and crosswalks where nothing happens: neither may give a category away.
    s_hi = float(kin.s[-1]) + VIEW_M + 10.0
    s = r_misc.uniform(20.0, 80.0)
    while s < s_hi:
        layout.add_side_road(s, 1 if r_misc.random() < 0.5 else -1)
        s += r_misc.uniform(60.0, 180.0)
    s = r_misc.uniform(40.0, 120.0)
    while s < s_hi:
        layout.add_crosswalk(s)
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
            actor = keep_distant(world, actor)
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
