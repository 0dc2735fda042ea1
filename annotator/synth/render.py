"""Render frames of a synthetic drive: a pinhole camera over a curved road (OpenCV and numpy).

Projection: a point at arc length ``s``, lateral ``u`` and height ``h`` is ``z = s - s_car``
ahead and ``X = u - e - kappa z^2 / 2`` to the right of the camera axis (``e``: the camera's
lateral offset, ``kappa``: the road's curvature at the car, so a turn bends the whole road and
everything beside it), and lands at ``x = cx + f X / z``, ``y = horizon + f (H_cam - h) / z``.
The sky panorama is shifted by ``f * heading``: in a turn the background sweeps sideways.

Frames are drawn into an RGBX buffer (the ground is one gather of packed texels straight into
it); sprites use scalar arithmetic, since per-object numpy calls would cost more than drawing.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .styles import RGB
from .texture import GroundTexture, build_ground, build_sky
from .world import CAMERA_HEIGHT_M, DS, DU, FOCAL_PER_WIDTH, U_MAX, VIEW_M, Actor, Building, World

SHIFT = 4  # sub-pixel bits for OpenCV drawing
ONE = 1 << SHIFT
NEAR_M = 0.8
GROUND_FAR_M = 215.0
AA = cv2.LINE_AA


def _fog(z: float) -> float:
    return min(0.85, max(0.0, (z - 30.0) / 170.0))


class Renderer:
    """Draws frame ``k`` of a World at ``width`` x ``height``; deterministic, no state between frames."""

    def __init__(self, world: World, width: int, height: int):
        self.world = world
        self.w, self.h = width, height
        self.f = FOCAL_PER_WIDTH * width
        self.cx = 0.5 * width
        self.yh = int(round(0.42 * height))
        self.hc = CAMERA_HEIGHT_M
        self.line_scale = max(1.0, width / 640.0)
        self.ground: GroundTexture = build_ground(world)
        self.skies = [build_sky(z, world.texture_seed + 17 * i, width, self.yh, self.f, height)
                      for i, z in enumerate(world.zones)]
        self.pano_w = self.skies[0].shape[1] - width
        # Per ground row: distance, mip level, packed-row offset of that level.
        ys = np.arange(self.yh + 1, height, dtype=np.float64)
        self.z_rows = self.f * self.hc / (ys - self.yh)
        footprint = self.z_rows ** 2 / (self.f * self.hc)  # metres of road per pixel row
        n_levels = len(self.ground.offsets)
        self.levels = np.clip(np.floor(np.log2(np.maximum(footprint / DS, 1.0))), 0, n_levels - 1).astype(np.int64)
        self.level_offsets = np.asarray(self.ground.offsets, dtype=np.int64)[self.levels]
        self.level_rows = np.asarray(self.ground.rows, dtype=np.int64)[self.levels]
        xs = (np.arange(width, dtype=np.float64) + 0.5 - self.cx) / self.f
        self.lateral_grid = (self.z_rows[:, None] * xs[None, :] / DU).astype(np.float32)
        fog = np.array([_fog(z) for z in self.z_rows], dtype=np.float32)
        fog[self.z_rows > GROUND_FAR_M] = 1.0
        self.n_fog = int(np.count_nonzero(fog > 0.01))
        self.fog_rows = fog[: self.n_fog, None, None]
        self.building_windows = [self._window_pattern(i, b) for i, b in enumerate(world.buildings)]
        self.b_s0 = np.array([b.s0 for b in world.buildings], dtype=np.float64)
        self.b_s1 = np.array([b.s1 for b in world.buildings], dtype=np.float64)
        self.tree_s = np.array([t.s for t in world.trees], dtype=np.float64)
        self.pole_s = np.array([p.s for p in world.poles], dtype=np.float64)
        self.car_s = np.array([c.s for c in world.parked], dtype=np.float64)
        self.actor_f0 = np.array([a.f0 for a in world.actors], dtype=np.int64)
        self.actor_f1 = np.array([a.f1 for a in world.actors], dtype=np.int64)

    def _window_pattern(self, i: int, b: Building) -> np.ndarray:
        """Which windows of building ``i`` reflect the sky (a fixed pattern per building)."""
        if b.floor_h <= 0:
            return np.zeros((0, 0), dtype=bool)
        rng = np.random.default_rng(self.world.texture_seed + 1000 + i)
        floors = max(1, int((b.height - 1.0) / b.floor_h))
        bays = max(1, int((b.s1 - b.s0) / b.bay_w))
        return rng.random((floors, bays)) < 0.22

    # ------------------------------------------------------------------------------------------
    def render(self, k: int) -> np.ndarray:
        """The RGB frame ``k`` (H, W, 3) uint8."""
        world = self.world
        if not 0 <= k < world.n_frames:
            raise ValueError(f"frame {k} is outside the drive (0..{world.n_frames - 1})")
        s_car = float(world.kin.s[k])
        r = int(world.layout.row(s_car))
        za, zb, zt = int(world.layout.zone_a[r]), int(world.layout.zone_b[r]), float(world.layout.zone_t[r])
        self.s_car, self.e, self.kappa = s_car, float(world.lateral[k]), float(world.kin.curvature[k])
        ga = np.asarray(world.zones[za].light_gain)
        gb = np.asarray(world.zones[zb].light_gain)
        self.gain = tuple(float(x) for x in ga * (1 - zt) + gb * zt)
        haze = (np.asarray(world.zones[za].haze) * ga * (1 - zt) + np.asarray(world.zones[zb].haze) * gb * zt)
        self.haze = tuple(float(x) for x in haze)
        self.sun_side = world.zones[zb if zt > 0.5 else za].sun_side
        img = np.empty((self.h, self.w, 4), dtype=np.uint8)
        self._sky(img, float(world.kin.heading[k]), za, zb, zt)
        self._ground(img)
        self._objects(img, k)
        rgb = cv2.cvtColor(img, cv2.COLOR_RGBA2RGB)
        return cv2.convertScaleAbs(rgb, alpha=float(world.brightness[k]))

    def _sky(self, img: np.ndarray, heading: float, za: int, zb: int, zt: float) -> None:
        start = int(round(-heading * self.f)) % self.pano_w
        top = img[: self.yh + 1]
        a = self.skies[za][:, start : start + self.w]
        if zt > 0.0 and zb != za:
            cv2.addWeighted(a, 1.0 - zt, self.skies[zb][:, start : start + self.w], zt, 0.0, dst=top)
        else:
            top[...] = a

    def _ground(self, img: np.ndarray) -> None:
        g = self.ground
        z = self.z_rows
        # Texel column of each pixel: u = X + e + kappa z^2 / 2.
        shift = ((self.e + 0.5 * self.kappa * z * z + U_MAX) / DU + 0.5).astype(np.float32)
        cols = (self.lateral_grid + shift[:, None]).astype(np.int32)
        np.clip(cols, 0, g.cols - 1, out=cols)
        srow = np.floor((self.s_car + z - g.s0) / DS).astype(np.int64)
        rows = np.clip(srow >> self.levels, 0, self.level_rows - 1) + self.level_offsets
        cols += (rows * g.cols).astype(np.int32)[:, None]
        out = img[self.yh + 1 :]
        g.packed.take(cols, out=out.view(np.uint32).reshape(len(z), self.w))
        n = self.n_fog
        if n:
            band = out[:n]
            a = self.fog_rows
            hz = np.array(self.haze + (0.0,), dtype=np.float32)
            band[...] = (band * (1 - a) + hz * a).astype(np.uint8)

    # ------------------------------------------------------------------------------------------
    def _col(self, color: RGB, z: float, shade: float = 1.0) -> tuple[float, float, float]:
        """A surface colour as seen: zone light, shading, then haze with distance."""
        a = _fog(z)
        b = 1.0 - a
        g, hz = self.gain, self.haze
        return (min(255.0, color[0] * g[0] * shade) * b + hz[0] * a,
                min(255.0, color[1] * g[1] * shade) * b + hz[1] * a,
                min(255.0, color[2] * g[2] * shade) * b + hz[2] * a)

    def _pt(self, z: float, u: float, h: float, bend_z: float) -> tuple[int, int]:
        """One road point in OpenCV fixed point; the bend uses ``bend_z`` (rigid objects)."""
        x = u - self.e - 0.5 * self.kappa * bend_z * bend_z
        return (int((self.cx + self.f * x / z) * ONE), int((self.yh + self.f * (self.hc - h) / z) * ONE))

    def _proj(self, z: np.ndarray, u: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Many road points (each bent at its own distance) in fixed point, shape (..., 2) int32."""
        x = u - self.e - 0.5 * self.kappa * z * z
        px = (self.cx + self.f * x / z) * ONE
        py = (self.yh + self.f * (self.hc - h) / z) * ONE
        return np.stack([px, py], axis=-1).astype(np.int32)

    def _poly(self, img: np.ndarray, pts, color) -> None:
        cv2.fillPoly(img, [np.asarray(pts, dtype=np.int32)], color, AA, SHIFT)

    def _objects(self, img: np.ndarray, k: int) -> None:
        world, s_car = self.world, self.s_car
        lo, hi = s_car + NEAR_M, s_car + VIEW_M
        far_items: list[tuple[float, int, int]] = []
        hedges: list[tuple[float, int, int]] = []
        near_items: list[tuple[float, int, int]] = []
        for i in np.flatnonzero((self.b_s1 > lo) & (self.b_s0 < hi)).tolist():
            b = world.buildings[i]
            (hedges if b.layer == 1 else far_items).append((max(b.s0, lo) - s_car, 0, i))
        a, b_ = np.searchsorted(self.tree_s, [lo, hi]).tolist()
        for i in range(a, b_):
            t = world.trees[i]
            (far_items if t.layer == 0 else near_items).append((t.s - s_car, 1, i))
        a, b_ = np.searchsorted(self.pole_s, [lo, hi]).tolist()
        for i in range(a, b_):
            near_items.append((world.poles[i].s - s_car, 2, i))
        a, b_ = np.searchsorted(self.car_s, [lo + 2.2, hi]).tolist()
        for i in range(a, b_):
            near_items.append((world.parked[i].s - 2.2 - s_car, 3, i))
        for i in np.flatnonzero((self.actor_f0 <= k) & (self.actor_f1 > k)).tolist():
            actor = world.actors[i]
            j = k - actor.f0
            hs, _ = actor.half_extents(j)
            z = float(actor.s[j]) - hs - s_car
            if NEAR_M < z < VIEW_M:
                near_items.append((z, 4, i))
        for group in (far_items, hedges, near_items):
            group.sort(key=lambda item: -item[0])
            for _, kind, i in group:
                if kind == 0:
                    self._building(img, world.buildings[i], i)
                elif kind == 1:
                    self._tree(img, world.trees[i])
                elif kind == 2:
                    self._pole(img, world.poles[i])
                elif kind == 3:
                    c = world.parked[i]
                    self._car(img, c.s, c.u, 0.0, c.length, c.width, c.height, c.color)
                else:
                    self._actor(img, world.actors[i], k)

    # ------------------------------------------------------------------------------------------
    def _building(self, img: np.ndarray, b: Building, index: int) -> None:
        s_car, kappa = self.s_car, self.kappa
        a = max(b.s0, s_car + NEAR_M)
        end = min(b.s1, s_car + VIEW_M)
        if end <= a:
            return
        n = 1 if abs(kappa) < 2e-3 else max(1, int(math.ceil((end - a) / max(2.0, math.sqrt(0.8 / abs(kappa))))))
        z = np.linspace(a, end, n + 1) - s_car
        zm = float(z.mean())
        lit = (1.0 if b.u_near > 0 else -1.0) != self.sun_side  # a left facade faces right, towards a sun on the right
        base = np.full_like(z, b.u_near)
        bottom = self._proj(z, base, np.zeros_like(z))
        top = self._proj(z, base, np.full_like(z, b.height))
        if max(int(bottom[:, 0].max()), int(top[:, 0].max())) < 0 or min(int(bottom[:, 0].min()), int(top[:, 0].min())) > self.w * ONE:
            return
        rh = min(4.0, 0.35 * abs(b.u_far - b.u_near))
        mid = 0.5 * (b.u_near + b.u_far)
        if b.s0 >= s_car + NEAR_M:
            z0 = b.s0 - s_car
            end_face = [self._pt(z0, b.u_near, 0.0, z0), self._pt(z0, b.u_far, 0.0, z0),
                        self._pt(z0, b.u_far, b.height, z0), self._pt(z0, b.u_near, b.height, z0)]
            self._poly(img, end_face, self._col(b.color, z0, 0.7))
            if b.roof is not None:
                gable = [self._pt(z0, b.u_near, b.height, z0), self._pt(z0, b.u_far, b.height, z0),
                         self._pt(z0, mid, b.height + rh, z0)]
                self._poly(img, gable, self._col(b.color, z0, 0.62))
        if b.floor_h <= 0 and b.height < self.hc:
            far_edge = self._proj(z, np.full_like(z, b.u_far), np.full_like(z, b.height))
            self._poly(img, np.concatenate([top, far_edge[::-1]]), self._col(b.color, zm, 1.12))
        self._poly(img, np.concatenate([bottom, top[::-1]]), self._col(b.color, zm, 1.0 if lit else 0.8))
        if b.roof is not None:
            ridge = self._proj(z, np.full_like(z, mid), np.full_like(z, b.height + rh))
            self._poly(img, np.concatenate([top, ridge[::-1]]), self._col(b.roof, zm))
        if b.floor_h > 0 and a - s_car < 85.0:
            self._windows(img, b, index, a, end, lit)

    def _windows(self, img: np.ndarray, b: Building, index: int, a: float, end: float, lit: bool) -> None:
        pattern = self.building_windows[index]
        floors, bays = pattern.shape
        fw, fh = b.fill
        bay_s0 = b.s0 + b.bay_w * (np.arange(bays) + 0.5 * (1 - fw))
        bay_s1 = bay_s0 + fw * b.bay_w
        bi = np.flatnonzero((bay_s0 >= a) & (bay_s1 <= end))
        if not len(bi):
            return
        floor_h0 = 1.0 + b.floor_h * (np.arange(floors) + 0.5 * (1 - fh))
        floor_h1 = floor_h0 + fh * b.floor_h
        s0g, h0g = np.meshgrid(bay_s0[bi], floor_h0)
        s1g, h1g = np.meshgrid(bay_s1[bi], floor_h1)
        zs = np.stack([s0g, s1g, s1g, s0g], axis=-1) - self.s_car
        hs = np.stack([h0g, h0g, h1g, h1g], axis=-1)
        polys = self._proj(zs, np.full_like(zs, b.u_near), hs).reshape(-1, 4, 2)
        flags = pattern[:, bi].reshape(-1)
        zm = float(zs.mean())
        shade = 1.0 if lit else 0.85
        if (~flags).any():
            cv2.fillPoly(img, list(polys[~flags]), self._col(b.window, zm, shade), cv2.LINE_8, SHIFT)
        if flags.any():
            cv2.fillPoly(img, list(polys[flags]), self._col((170, 190, 210), zm, shade), cv2.LINE_8, SHIFT)

    # ------------------------------------------------------------------------------------------
    def _tree(self, img: np.ndarray, t) -> None:
        z = t.s - self.s_car
        fx, fy = self._pt(z, t.u, 0.0, z)
        scale = self.f / z * ONE
        r = t.radius * scale
        if fx + 2 * r < 0 or fx - 2 * r > self.w * ONE:
            return
        tw = max(0.5 * ONE, 0.16 * scale)
        top_y = fy - t.trunk_h * scale
        self._poly(img, [(fx - tw, fy), (fx + tw, fy), (fx + tw, top_y), (fx - tw, top_y)], self._col(t.trunk, z))
        if t.pine:
            for lo_f, hi_f, wf, shade in ((0.0, 2.2, 1.0, 0.8), (1.0, 2.9, 0.7, 0.95)):
                y0, y1 = top_y - lo_f * r, top_y - hi_f * r
                self._poly(img, [(fx - wf * r, y0), (fx + wf * r, y0), (fx, y1)], self._col(t.color, z, shade))
            return
        cy = top_y - 0.65 * r
        blobs = ((0.0, 0.0, 1.0, 1.0),) if z > 70 else (
            (-0.45, 0.2, 0.72, 0.82), (0.45, 0.2, 0.72, 0.9), (0.0, 0.0, 1.0, 1.0), (0.2, -0.35, 0.55, 1.12))
        for dx, dy, rf, shade in blobs:
            cv2.circle(img, (int(fx + dx * r), int(cy + dy * r)), max(ONE, int(rf * r)), self._col(t.color, z, shade),
                       -1, AA, SHIFT)

    def _pole(self, img: np.ndarray, p) -> None:
        z = p.s - self.s_car
        foot = self._pt(z, p.u, 0.0, z)
        if foot[0] < -self.w * ONE or foot[0] > 2 * self.w * ONE:
            return
        head = self._pt(z, p.u, p.height, z)
        color = self._col(p.color, z)
        thick = max(1, int(round(self.f * 0.14 / z)))
        cv2.line(img, foot, head, color, thick, AA, SHIFT)
        arm = self._pt(z, p.u - math.copysign(1.4, p.u), p.height - 0.2, z)
        cv2.line(img, head, arm, color, max(1, thick // 2), AA, SHIFT)
        lamp = int(max(ONE, 0.25 * self.f / z * ONE))
        cv2.rectangle(img, (arm[0] - lamp, arm[1]), (arm[0] + lamp, arm[1] + lamp // 2 + ONE),
                      self._col((220, 220, 200), z), -1, AA, SHIFT)

    # ------------------------------------------------------------------------------------------
    def _car(self, img: np.ndarray, s: float, u: float, yaw: float, length: float, width: float, height: float,
             color: RGB) -> None:
        zc = s - self.s_car
        if zc - 0.5 * length < NEAR_M:
            return
        test_x, _ = self._pt(zc, u, 0.5, zc)
        if test_x < -0.6 * self.w * ONE or test_x > 1.6 * self.w * ONE:
            return
        cf, sf = math.cos(yaw), math.sin(yaw)
        # Camera-frame (z, X) of the centre; a car is rigid, so it is bent at its centre distance.
        cxm = u - self.e - 0.5 * self.kappa * zc * zc

        def corners(front: float, rear: float, hw: float) -> list[tuple[float, float]]:
            # (z, X) of front-left, front-right, rear-right, rear-left; right = (-sin, cos) in (s, u).
            return [(zc + cf * front + sf * hw, cxm + sf * front - cf * hw),
                    (zc + cf * front - sf * hw, cxm + sf * front + cf * hw),
                    (zc - cf * rear - sf * hw, cxm - sf * rear + cf * hw),
                    (zc - cf * rear + sf * hw, cxm - sf * rear - cf * hw)]

        f, cx, yh, hc = self.f, self.cx, self.yh, self.hc

        def pt(zx: tuple[float, float], h: float) -> tuple[int, int]:
            return (int((cx + f * zx[1] / zx[0]) * ONE), int((yh + f * (hc - h) / zx[0]) * ONE))

        half_l = 0.5 * length
        shadow = corners(half_l + 0.15, half_l + 0.15, 0.5 * width + 0.12)
        if min(c[0] for c in shadow) < NEAR_M:
            return
        self._poly(img, [pt(c, 0.0) for c in shadow], self._col((28, 28, 30), zc))
        van = height > 1.7
        body_top = 1.1 if van else 0.92
        faces = self._box(img, corners(half_l, half_l, 0.5 * width), 0.28, body_top, color, color, zc, pt)
        glass = tuple(int(0.25 * c + 0.75 * g) for c, g in zip(color, (38, 46, 56)))
        front_in, rear_in = (0.55, 0.1) if van else (0.28 * length, 0.12 * length)
        self._box(img, corners(half_l - front_in, half_l - rear_in, 0.5 * width - 0.1), body_top, height, glass, color,
                  zc, pt)
        wheel = self._col((22, 22, 24), zc)
        for name, (lo0, lo1, hi1, hi0) in faces.items():
            def at(a: float, b: float) -> tuple[float, float]:  # fraction a along the bottom edge, b up the face
                bx, by = lo0[0] + a * (lo1[0] - lo0[0]), lo0[1] + a * (lo1[1] - lo0[1])
                tx, ty = hi0[0] + a * (hi1[0] - hi0[0]), hi0[1] + a * (hi1[1] - hi0[1])
                return bx + b * (tx - bx), by + b * (ty - by)
            if name in ("front", "rear"):
                lamp = self._col((236, 232, 200) if name == "front" else (200, 30, 28), zc)
                for a0, a1 in ((0.06, 0.24), (0.76, 0.94)):
                    self._poly(img, [at(a0, 0.55), at(a1, 0.55), at(a1, 0.78), at(a0, 0.78)], lamp)
                wheels = ((0.04, 0.2), (0.8, 0.96))
            else:
                wheels = ((0.12, 0.3), (0.7, 0.88))
            for a0, a1 in wheels:
                self._poly(img, [at(a0, -0.45), at(a1, -0.45), at(a1, 0.25), at(a0, 0.25)], wheel)

    def _box(self, img: np.ndarray, zx: list[tuple[float, float]], h0: float, h1: float, side_color: RGB,
             top_color: RGB, zc: float, pt) -> dict[str, tuple]:
        """Visible faces of a vertical box on footprint ``zx`` (camera-frame corners: front-left,
        front-right, rear-right, rear-left); returns the drawn side faces' screen quads."""
        low = [pt(c, h0) for c in zx]
        high = [pt(c, h1) for c in zx]
        mz = 0.25 * sum(c[0] for c in zx)
        mx = 0.25 * sum(c[1] for c in zx)
        if h1 < self.hc:
            self._poly(img, high, self._col(top_color, zc, 1.08))
        drawn = {}
        for name, i, j, shade in (("front", 0, 1, 0.86), ("right", 1, 2, 0.97), ("rear", 2, 3, 0.86), ("left", 3, 0, 0.97)):
            fz = 0.5 * (zx[i][0] + zx[j][0])
            fx = 0.5 * (zx[i][1] + zx[j][1])
            # Visible when the camera (at the origin) is on the outer side of the face.
            if (fz - mz) * (-fz) + (fx - mx) * (-fx) <= 0:
                continue
            quad = (low[i], low[j], high[j], high[i])
            self._poly(img, quad, self._col(side_color, zc, shade))
            drawn[name] = quad
        return drawn

    # ------------------------------------------------------------------------------------------
    def _actor(self, img: np.ndarray, actor: Actor, k: int) -> None:
        j = k - actor.f0
        s, u, yaw = float(actor.s[j]), float(actor.u[j]), float(actor.yaw[j])
        if actor.kind == "car":
            self._car(img, s, u, yaw, actor.length, actor.width, actor.height, actor.color)
            return
        z = s - self.s_car
        if z < NEAR_M + 0.5:
            return
        fx, fy = self._pt(z, u, 0.0, z)
        px = self.f / z * ONE  # fixed-point pixels per metre at this distance
        if fx < -2 * px or fx > self.w * ONE + 2 * px:
            return
        cv2.ellipse(img, (fx, fy), (int(0.35 * px) + 1, int(0.08 * px) + 1), 0, 0, 360, self._col((30, 30, 32), z), -1,
                    AA, SHIFT)
        if actor.kind == "cyclist":
            self._cyclist(img, actor, fx, fy, px, z, u, yaw, float(actor.phase[j]))
        else:
            self._pedestrian(img, actor, fx, fy, px, z, abs(math.sin(yaw)), float(actor.phase[j]))

    def _width(self, fixed: float) -> int:
        return max(1, int(fixed / ONE))

    def _pedestrian(self, img: np.ndarray, a: Actor, fx: int, fy: int, px: float, z: float, sideways: float,
                    phase: float) -> None:
        hp = a.height * px
        swing = math.sin(phase) * (0.16 * sideways + 0.04) * hp
        lift = abs(math.cos(phase)) * 0.025 * hp * (1 - sideways)
        hip_y = fy - 0.49 * hp
        trousers = self._col(a.color2, z, 0.8)
        leg_w = self._width(0.075 * hp)
        for sgn in (-1, 1):
            toe = (int(fx + sgn * (swing + 0.03 * hp * (1 - sideways))), int(fy - (lift if sgn > 0 else 0)))
            cv2.line(img, (int(fx + sgn * 0.035 * hp), int(hip_y)), toe, trousers, leg_w, AA, SHIFT)
        half = (0.13 - 0.04 * sideways) * hp
        sh_y = fy - 0.81 * hp
        waist = hip_y + 0.03 * hp
        self._poly(img, [(fx - half, waist), (fx + half, waist), (fx + half * 0.95, sh_y), (fx - half * 0.95, sh_y)],
                   self._col(a.color, z))
        arm = self._col(a.color, z, 0.88)
        arm_w = self._width(0.055 * hp)
        for sgn in (-1, 1):
            hand = (int(fx + sgn * (half + 0.02 * hp) - sgn * 0.6 * swing * sideways), int(fy - 0.45 * hp))
            cv2.line(img, (int(fx + sgn * half * 0.9), int(sh_y + 0.03 * hp)), hand, arm, arm_w, AA, SHIFT)
        head = (int(fx), int(fy - 0.9 * hp))
        rad = max(ONE, int(0.068 * hp))
        cv2.circle(img, head, rad, self._col(a.skin, z), -1, AA, SHIFT)
        cv2.ellipse(img, (head[0], head[1] - rad // 4), (rad, int(rad * 0.85)), 0, 180, 360, self._col(a.hair, z), -1,
                    AA, SHIFT)

    def _cyclist(self, img: np.ndarray, a: Actor, fx: int, fy: int, px: float, z: float, u: float, yaw: float,
                 phase: float) -> None:
        cs, su = math.cos(yaw), math.sin(yaw)
        # Wheel centres 0.52 m ahead and behind along the direction of travel.
        front = self._pt(z + 0.52 * cs, u + 0.52 * su, 0.34, z)
        back = self._pt(z - 0.52 * cs, u - 0.52 * su, 0.34, z)
        r = 0.34 * px
        thick = self._width(0.06 * px)
        sideways = abs(su)
        rim = self._col((30, 30, 30), z)
        for wheel in (front, back):
            cv2.ellipse(img, wheel, (max(ONE, int(r * max(0.12, sideways))), max(ONE, int(r))), 0, 0, 360, rim, thick,
                        AA, SHIFT)
        frame_color = self._col(a.color2, z)
        seat = (int(fx), int(fy - 0.85 * px))
        cv2.line(img, front, seat, frame_color, thick, AA, SHIFT)
        cv2.line(img, back, seat, frame_color, thick, AA, SHIFT)
        lean_x = (front[0] - back[0]) * 0.25
        shoulder = (seat[0] + lean_x, seat[1] - 0.55 * px)
        pedal = (int(fx + math.cos(phase) * 0.15 * px * sideways), int(fy - 0.3 * px + math.sin(phase) * 0.12 * px))
        cv2.line(img, seat, pedal, self._col(a.color2, z, 0.8), self._width(0.09 * px), AA, SHIFT)
        half = (0.2 - 0.08 * sideways) * px
        self._poly(img, [(seat[0] - half, seat[1]), (seat[0] + half, seat[1]), (shoulder[0] + half, shoulder[1]),
                         (shoulder[0] - half, shoulder[1])], self._col(a.color, z))
        head = (int(shoulder[0] + 0.3 * lean_x), int(shoulder[1] - 0.14 * px))
        rad = max(ONE, int(0.12 * px))
        cv2.circle(img, head, rad, self._col(a.skin, z), -1, AA, SHIFT)
        cv2.ellipse(img, (head[0], head[1] - rad // 4), (rad, int(rad * 0.85)), 0, 180, 360, self._col(a.hair, z), -1,
                    AA, SHIFT)
