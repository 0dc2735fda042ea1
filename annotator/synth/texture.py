"""Baked appearance of a drive: the ground as one long texture in road coordinates, and a sky
panorama per zone.

The ground texture holds everything painted on or lying on the ground (asphalt, strips, kerbs,
sidewalks, grass, water, lane marks, crosswalks, repairs and the shadows of trees, buildings and
parked cars), so a frame's whole ground is a single gather. It is stored as a stack of mip levels
along the road (each halving the resolution along ``s``) so distant rows do not shimmer.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .styles import ZoneStyle
from .world import DS, DU, KERB_M, SIDE_TYPES, U_MAX, World

MIP_LEVELS = 10

# ground materials
ASPHALT, STRIP, KERB, KERB2, SIDEWALK, VERGE, PAINT, WATER, PLAZA, ZEBRA, PATCH = range(11)
N_MATERIALS = 11


@dataclass
class GroundTexture:
    """Mip stack of the ground, packed RGBX as uint32 in one array: level k's rows start at offsets[k]."""

    packed: np.ndarray  # (rows_total * cols,) uint32
    cols: int
    offsets: tuple[int, ...]
    rows: tuple[int, ...]  # rows per level
    s0: float


def _palette(style: ZoneStyle) -> np.ndarray:
    """(N_MATERIALS, 3) float32 RGB for one zone, under the zone's light (colour temperature)."""
    pal = np.zeros((N_MATERIALS, 3), dtype=np.float32)
    pal[ASPHALT] = style.asphalt
    pal[STRIP] = style.strip_color
    pal[KERB] = style.kerb_colors[0]
    pal[KERB2] = style.kerb_colors[1]
    pal[SIDEWALK] = style.sidewalk
    pal[VERGE] = style.verge
    pal[PAINT] = style.lane_mark
    pal[WATER] = (70, 110, 130)
    pal[PLAZA] = 0.5 * (np.asarray(style.sidewalk, dtype=np.float32) + np.asarray(style.verge, dtype=np.float32))
    pal[ZEBRA] = (228, 228, 224)
    pal[PATCH] = 0.82 * np.asarray(style.asphalt, dtype=np.float32)
    return pal * np.asarray(style.light_gain, dtype=np.float32)[None, :]


def _smooth_noise(rng: np.random.Generator, rows: int, cols: int, cell_rows: int, cell_cols: int) -> np.ndarray:
    small = rng.normal(0.0, 1.0, (max(2, rows // cell_rows + 2), max(2, cols // cell_cols + 2))).astype(np.float32)
    return cv2.resize(small, (cols, rows), interpolation=cv2.INTER_CUBIC)


def build_ground(world: World) -> GroundTexture:
    """Bake the drive's ground texture (see module docstring)."""
    rng = np.random.default_rng(world.texture_seed)
    lay = world.layout
    rows = lay.rows
    cols = int(round(2 * U_MAX / DU)) + 1
    u = (-U_MAX + DU * np.arange(cols)).astype(np.float32)
    au = np.abs(u)[None, :]
    right = (u >= 0)[None, :]
    s = (lay.s0 + DS * np.arange(rows)).astype(np.float64)

    def per_side(a: np.ndarray) -> np.ndarray:
        return np.where(right, a[1][:, None], a[0][:, None])

    w = lay.half_width[:, None].astype(np.float32)
    e1 = w + per_side(lay.strip).astype(np.float32)
    e2 = e1 + KERB_M
    e3 = e2 + per_side(lay.sidewalk).astype(np.float32)
    stype = per_side(lay.side_type)
    mat = np.full((rows, cols), VERGE, dtype=np.uint8)
    mat[stype == SIDE_TYPES.index("building")] = PLAZA
    mat[(stype == SIDE_TYPES.index("lake")) & (au > e3 + 1.5)] = WATER
    mat[au < e3] = SIDEWALK
    kerb_alt = ((s // 0.5) % 2 == 1)[:, None]
    mat[au < e2] = KERB
    mat[(au < e2) & (au >= e1) & kerb_alt] = KERB2
    mat[au < e1] = STRIP
    mat[au < w] = ASPHALT
    # Repaired patches on the carriageway.
    patch = np.zeros((rows, cols), dtype=np.uint8)
    s_len = rows * DS
    for _ in range(int(s_len / 100.0 * 3)):
        r0 = int(rng.integers(rows))
        c0 = int(rng.integers(cols))
        cv2.rectangle(patch, (c0, r0), (c0 + int(rng.uniform(5, 30)), r0 + int(rng.uniform(10, 60))), 1, -1)
    mat[(patch > 0) & (mat == ASPHALT)] = PATCH
    side_road = per_side(lay.side_road) & (au >= w)
    mat[side_road] = ASPHALT
    # Lane marks: centre line (dashed 3 m on 6 m off, or solid), edge lines where the zone has them.
    centre_rows = (lay.centre == 1) | ((lay.centre == 0) & ((s % 9.0) < 3.0))
    mat[centre_rows[:, None] & (au < 0.07)] = PAINT
    edge_zone = np.array([z.edge_lines for z in world.zones])[lay.zone_a]
    edge = edge_zone[:, None] & (np.abs(au - (w - 0.28)) < 0.07) & ~side_road.any(axis=1, keepdims=True)
    mat[edge] = PAINT
    zebra = lay.crosswalk[:, None] & (au < w - 0.3) & ((np.mod(u, 1.0) < 0.5)[None, :])
    mat[zebra] = ZEBRA

    # Colour per row: the zone palettes blended across zone boundaries.
    pals = np.stack([_palette(z) for z in world.zones])  # (Z, M, 3)
    tex = np.empty((rows, cols, 3), dtype=np.float32)
    blend_t = lay.zone_t.astype(np.float32)
    key = np.stack([lay.zone_a, lay.zone_b, (blend_t > 0)], axis=1)
    runs = np.flatnonzero(np.any(key[1:] != key[:-1], axis=1)) + 1
    for r0, r1 in zip(np.r_[0, runs], np.r_[runs, rows]):
        za, zb = int(lay.zone_a[r0]), int(lay.zone_b[r0])
        if blend_t[r0] == 0:
            tex[r0:r1] = pals[za][mat[r0:r1]]
        else:  # cross-fade between two zones' palettes, row by row
            tt = blend_t[r0:r1, None, None]
            tex[r0:r1] = (1 - tt) * pals[za][mat[r0:r1]] + tt * pals[zb][mat[r0:r1]]

    # Brightness: grain, blotches, sidewalk tile seams, water ripples.
    noise_amp = np.array([z.asphalt_noise for z in world.zones], dtype=np.float32)[lay.zone_a][:, None]
    # Grain correlated over ~3 texels: per-texel noise would be blocky up close, and costly to encode.
    grain = cv2.GaussianBlur(rng.normal(0.0, 1.0, (rows, cols)).astype(np.float32), (0, 0), 1.2) * 2.2
    blotch = _smooth_noise(rng, rows, cols, 40, 12)
    is_asphalt = (mat == ASPHALT) | (mat == PATCH)
    amp = np.where(is_asphalt, noise_amp, 0.045)
    light = 1.0 + amp * grain + 0.05 * blotch
    grass = (mat == VERGE)
    light += grass * (0.08 * _smooth_noise(rng, rows, cols, 8, 4))
    rr, cc = np.nonzero(mat == SIDEWALK)
    seam = ((s[rr] % 0.6) < 0.07) | (np.mod(np.abs(u[cc]) - e2[rr, cc], 0.6) < 0.07)
    light[rr[seam], cc[seam]] *= 0.86
    rr, cc = np.nonzero(mat == WATER)
    ripple = np.sin(s[rr] * 3.1 + np.sin(u[cc] * 0.7) * 2.0) > 0.85
    light[rr[ripple], cc[ripple]] *= 1.25

    # Shadows of trees, buildings and parked cars.
    shade_mask = np.zeros((rows, cols), dtype=np.uint8)

    def col(uu: float) -> float:
        return (uu + U_MAX) / DU

    def row(ss: float) -> float:
        return (ss - lay.s0) / DS

    def zone_at(ss: float) -> ZoneStyle:
        return world.zones[int(lay.zone_a[int(lay.row(ss))])]

    for tree in world.trees:
        sun = zone_at(tree.s).sun_side
        cu = tree.u - sun * 0.6 * (tree.trunk_h + tree.radius)
        cs = tree.s + 1.5
        cv2.ellipse(shade_mask, (int(col(cu)), int(row(cs))),
                    (max(1, int(1.15 * tree.radius / DU)), max(1, int(1.35 * tree.radius / DS))), 0, 0, 360, 255, -1)
    for b in world.buildings:
        sun = zone_at(b.s0).sun_side
        if np.sign(b.u_near) != sun:
            continue  # this side's facades face the sun: their shadows fall behind them
        reach = min(0.45 * b.height, 9.0)
        u_in = b.u_near - sun * reach
        c_a, c_b = sorted((col(u_in), col(b.u_near)))
        cv2.rectangle(shade_mask, (int(c_a), int(row(b.s0))), (int(c_b), int(row(b.s1))), 255, -1)
    for car in world.parked:
        cv2.rectangle(shade_mask, (int(col(car.u - 1.05)), int(row(car.s - 2.4))),
                      (int(col(car.u + 1.05)), int(row(car.s + 2.4))), 200, -1)
    shade_mask = cv2.GaussianBlur(shade_mask, (0, 0), sigmaX=4.0, sigmaY=6.0)
    strength = np.array([z.shade_strength for z in world.zones], dtype=np.float32)[lay.zone_a][:, None]
    light *= 1.0 - (1.0 - strength) * (shade_mask.astype(np.float32) / 255.0)

    tex *= light[:, :, None]
    np.clip(tex, 0, 255, out=tex)
    level = np.zeros((rows, cols, 4), dtype=np.uint8)
    level[..., :3] = tex.astype(np.uint8)
    return _pack_mips(level, lay.s0)


def _pack_mips(level0: np.ndarray, s0: float) -> GroundTexture:
    """Halve the resolution along ``s`` level by level (box filter); far levels are also blurred
    across the road, where one pixel spans several texels."""
    levels = [level0]
    current = level0
    for k in range(1, MIP_LEVELS):
        if current.shape[0] % 2:
            current = np.concatenate([current, current[-1:]], axis=0)
        current = cv2.resize(current, (current.shape[1], current.shape[0] // 2), interpolation=cv2.INTER_AREA)
        if k >= 6:
            current = cv2.blur(current, (3, 1))
        levels.append(current)
    cols = level0.shape[1]
    offsets, rows, acc = [], [], 0
    for lv in levels:
        offsets.append(acc)
        rows.append(lv.shape[0])
        acc += lv.shape[0]
    packed = np.concatenate([np.ascontiguousarray(lv).view(np.uint32).reshape(-1) for lv in levels])
    return GroundTexture(packed=packed, cols=cols, offsets=tuple(offsets), rows=tuple(rows), s0=s0)


def build_sky(style: ZoneStyle, seed: int, width: int, horizon: int, focal: float, height: int) -> np.ndarray:
    """Sky with clouds and a skyline, a full 360 degrees wide, plus ``width`` wrapped columns.

    Shape (horizon + 1, P + width, 4) uint8 RGBX with P = round(2 pi focal), under the zone's
    light: shifting the window by focal * heading makes the background sweep with the car's yaw.
    """
    rng = np.random.default_rng(seed)
    pano_w = int(round(2 * np.pi * focal))
    rows = horizon + 1
    t = (np.arange(rows, dtype=np.float32) / max(1, rows - 1))[:, None, None] ** 1.4
    top = np.asarray(style.sky_top, dtype=np.float32)
    bottom = np.asarray(style.sky_horizon, dtype=np.float32)
    sky = np.broadcast_to((1 - t) * top + t * bottom, (rows, pano_w, 3)).copy()
    scale = height / 360.0
    # Clouds: soft white blobs.
    cloud = np.zeros((rows, pano_w), dtype=np.float32)
    for _ in range(int(style.cloudiness * 40)):
        cx = rng.uniform(0, pano_w)
        cy = rng.uniform(0.05, 0.7) * rows
        for dx in (-pano_w, 0, pano_w):
            cv2.ellipse(cloud, (int(cx + dx), int(cy)), (int(rng.uniform(30, 110) * scale) + 1, int(rng.uniform(6, 18) * scale) + 1),
                        0, 0, 360, float(rng.uniform(0.4, 0.9)), -1)
    cloud = cv2.GaussianBlur(cloud, (0, 0), sigmaX=max(1.0, 9 * scale))
    sky += cloud[:, :, None] * (np.float32(245) - sky) * 0.8
    # Skyline silhouettes near the horizon, two layers (the farther one hazier).
    haze = np.asarray(style.haze, dtype=np.float32)
    base = np.asarray(style.skyline_color, dtype=np.float32)
    for layer, mix in ((0, 0.55), (1, 0.25)):
        color = tuple(float(c) for c in (mix * haze + (1 - mix) * base))
        mask = np.zeros((rows, pano_w), dtype=np.uint8)
        if style.skyline == "city":
            x = 0.0
            while x < pano_w:
                bw = rng.uniform(18, 70) * scale
                bh = rng.uniform(4, 26 if layer == 0 else 16) * scale
                if rng.random() < 0.8:
                    cv2.rectangle(mask, (int(x), int(rows - 1 - bh)), (int(x + bw), rows - 1), 255, -1)
                x += bw + rng.uniform(0, 20) * scale
        else:
            xs = np.arange(pano_w, dtype=np.float64)
            prof = np.zeros(pano_w)
            for harmonic in (1, 2, 3, 5, 8):
                prof += rng.uniform(0.3, 1.0) / harmonic * np.sin(2 * np.pi * harmonic * xs / pano_w + rng.uniform(0, 2 * np.pi))
            prof = (prof - prof.min()) / max(1e-9, np.ptp(prof))
            hgt = (6 + (22 if layer == 0 else 12) * prof) * scale
            bumps = 2.5 * scale * np.abs(np.sin(xs / (6.0 * scale + 1e-9) + rng.uniform(0, 6)))
            hgt = hgt + bumps
            top_rows = np.clip(rows - 1 - hgt, 0, rows - 1).astype(np.int64)
            yy = np.arange(rows)[:, None]
            mask[yy >= top_rows[None, :]] = 255
        sky[mask > 0] = color
    sky = np.clip(sky * np.asarray(style.light_gain, dtype=np.float32), 0, 255).astype(np.uint8)
    sky = np.concatenate([sky, np.zeros((rows, pano_w, 1), dtype=np.uint8)], axis=2)
    return np.ascontiguousarray(np.concatenate([sky, sky[:, :width]], axis=1))
