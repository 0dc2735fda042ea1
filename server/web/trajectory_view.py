"""The drive's trajectory, top-down in the 3D view, coloured like the paper's Fig. 5d.

Every frame's position is a point; by default it is coloured by the similarity of that frame to the
current one under the reviewed run's encoder (red = 1, blue = -1), or by predicted or reference
label. A marker follows the current frame during playback, and a click near the track jumps the
video to the nearest frame. A video without a trajectory gets a clear "no trajectory" state.

The pure parts (positions, colours, picking) are functions over numpy arrays; ``TrajectoryView``
wires them to one browser session (its own scene, so two browsers can look at different frames).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import cv2
import numpy as np
import viser

from annotator.core.anchors import NO_LABEL, reference_labels
from annotator.core.categories import NO_LABEL_RGB, hex_to_rgb
from annotator.formats.trajectory import Trajectory as TrackSamples
from annotator.odometry.resample import nearest_frame, resample_to_frames

from .session import ClientSession

log = logging.getLogger(__name__)

# The relative similarity scale is the default: on a drive the run never saw almost every frame is
# similar to every other (cosines near 1), so an absolute scale paints the whole track red.
COLOUR_MODES = ("Similarity to this frame (relative)", "Predicted label", "Reference label", "Similarity to this frame (-1 to 1)",
                "Doubt (1 - confidence)")
VIEWS = ("Trajectory", "Embedding map (PCA)")  # what the points' positions are: the drive, or the run's embeddings
MAP_EXTENT = 100.0  # the embedding map's larger side, in scene units
SIMILARITY_MODES = (COLOUR_MODES[0], COLOUR_MODES[3])
FIT_MARGIN = 1.15  # the fitted view shows the track's box and 15 % around it
CONTROL_PANEL_PX = 414  # the right-hand control panel (control_width "large": 384 px and its margins) covers this
REFIT_GRACE_S = 3.0  # a canvas resize this soon after a fit refits even if the camera moved (the page laying out)
PICK_RADIUS_FRACTION = 0.05  # a click counts when within 5 % of the track's extent of a point
COLOUR_UPDATE_MIN_S = 0.1  # similarity colours follow playback at most 10 times a second
SOURCES_WITHOUT_SCALE = ("odometry", "visual odometry", "vo")


# ----------------------------------------------------------------------------- pure helpers


def frame_positions(frames: np.ndarray, xs: np.ndarray, ys: np.ndarray, n_frames: int) -> np.ndarray:
    """(n_frames, 2) metres, one row per video frame: given samples, linear between them, NaN outside."""
    samples = TrackSamples(np.asarray(frames, np.int64), np.stack([np.asarray(xs, float), np.asarray(ys, float)], 1), "xy")
    return resample_to_frames(samples, n_frames)


def similarity_colors(sims: np.ndarray) -> np.ndarray:
    """(N,) similarities in [-1, 1] -> (N, 3) uint8 RGB on the jet scale: -1 blue, 0 green, 1 red."""
    s = np.clip(np.nan_to_num(np.asarray(sims, np.float64), nan=-1.0), -1.0, 1.0)
    levels = np.round((s + 1.0) * 127.5).astype(np.uint8)
    bgr = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    return np.ascontiguousarray(bgr[:, ::-1])


def relative_similarity_colors(sims: np.ndarray) -> np.ndarray:
    """(N,) similarities -> (N, 3) uint8 RGB by their rank among themselves: the least similar
    point blue, the most similar red, the median green (ties share their mean rank; NaN counts
    as the least similar), as the paper's Fig. 5d contrasts a drive whatever its range."""
    s = np.nan_to_num(np.asarray(sims, np.float64), nan=-np.inf)
    if s.size < 2:
        return similarity_colors(np.ones(s.size))
    ordered = np.sort(s)
    rank = (np.searchsorted(ordered, s, "left") + np.searchsorted(ordered, s, "right") - 1) / 2.0
    return similarity_colors(2.0 * rank / (s.size - 1) - 1.0)


def similarity_scale_text(sims: np.ndarray) -> str:
    """What the relative colours stand for on this frame: the similarities at blue, green and red."""
    s = np.asarray(sims, np.float64)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return ""
    low, mid, high = np.percentile(s, [0, 50, 100])
    return (f"Colours rank each point's similarity to this frame: blue {low:.2f} (least similar), green "
            f"{mid:.2f} (median), red {high:.2f} (most similar).")


def embedding_map_positions(z: np.ndarray) -> np.ndarray:
    """(N, 2) positions of a run's frame embeddings (N, D) on their first two principal axes (the
    paper's Fig. 4), scaled so the map's larger side is MAP_EXTENT; each axis' sign is fixed (its
    largest loading positive) so a map does not flip between two runs that see alike."""
    from annotator.method.features import principal_axes

    x = np.asarray(z, np.float64)
    if x.shape[0] < 2:
        return np.zeros((x.shape[0], 2))
    x = x - x.mean(axis=0)
    k = min(2, x.shape[1], x.shape[0])
    _, axes = principal_axes(x, k)
    axes = axes * np.sign(axes[np.argmax(np.abs(axes), axis=0), np.arange(k)])
    xy = x @ axes
    if k == 1:
        xy = np.column_stack([xy, np.zeros(len(xy))])
    span = float(np.max(xy.max(axis=0) - xy.min(axis=0)))
    return xy * (MAP_EXTENT / span if span > 1e-12 else 1.0)


def doubt_colors(confidence: np.ndarray | None, n: int) -> np.ndarray:
    """(N, 3) uint8: 1 - confidence on the jet scale (sure blue, unsure red); grey without one."""
    if confidence is None:
        return np.full((n, 3), NO_LABEL_RGB, np.uint8)
    return similarity_colors(2.0 * (1.0 - np.asarray(confidence, np.float64)) - 1.0)


def label_colors(labels: np.ndarray, codes: Sequence[str], colors: dict[str, str]) -> np.ndarray:
    """(N,) category indices into ``codes`` (NO_LABEL = -1) -> (N, 3) uint8 in the categories' colours."""
    palette = np.array([hex_to_rgb(colors[c]) if c in colors else NO_LABEL_RGB for c in codes] + [NO_LABEL_RGB], np.uint8)
    idx = np.asarray(labels, np.int64)
    idx = np.where((idx < 0) | (idx >= len(codes)), len(codes), idx)
    return palette[idx]


def ray_ground_point(origin: Sequence[float], direction: Sequence[float], ground_z: float = 0.0) -> np.ndarray | None:
    """Where a click ray meets the ground plane z = ``ground_z`` ((x, y)), or None if it never does."""
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    if abs(d[2]) < 1e-9:
        return None
    t = (ground_z - o[2]) / d[2]
    if t < 0:
        return None
    return (o + t * d)[:2]


def pick_frame(positions: np.ndarray, point_xy: np.ndarray | None, radius: float) -> int | None:
    """The frame whose position is nearest ``point_xy`` if within ``radius`` metres, else None."""
    if point_xy is None or not np.isfinite(positions).any():
        return None
    frame = nearest_frame(positions, point_xy)
    return frame if float(np.hypot(*(positions[frame] - point_xy))) <= radius else None


@dataclass(frozen=True)
class TrackGeometry:
    """Positions recentred for the scene (viser sends float32; big coordinates lose precision)."""

    positions: np.ndarray  # (N, 2) metres, NaN where unknown
    centre: np.ndarray  # (2,) subtracted from positions for the scene
    extent: float  # the larger side of the bounding box, metres (>= 1)
    size: tuple[float, float] = (1.0, 1.0)  # the bounding box's width and height, metres (each >= 1e-6)

    @classmethod
    def of(cls, positions: np.ndarray) -> "TrackGeometry":
        """Centre and extent of the known positions."""
        known = positions[np.isfinite(positions).all(axis=1)]
        lo, hi = known.min(axis=0), known.max(axis=0)
        width, height = float(hi[0] - lo[0]), float(hi[1] - lo[1])
        return cls(positions, (lo + hi) / 2, float(max(width, height, 1.0)), (max(width, 1e-6), max(height, 1e-6)))

    def scene_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) float32 points of the known frames in scene units, and their frame indices (M,)."""
        known = np.flatnonzero(np.isfinite(self.positions).all(axis=1))
        xy = self.positions[known] - self.centre
        return np.column_stack([xy, np.zeros(len(known))]).astype(np.float32), known

    def scene_xy(self, frame: int) -> np.ndarray | None:
        """The frame's position in scene units, or None when unknown."""
        p = self.positions[frame]
        return None if not np.isfinite(p).all() else p - self.centre


def top_down_fit(size: tuple[float, float], fov: float, canvas: tuple[int, int], covered_right: int,
                 margin: float = FIT_MARGIN) -> tuple[float, float]:
    """A top-down camera that shows a box of ``size`` (width, height) metres whole, centred in the
    part of the canvas (``canvas`` width, height px; vertical field of view ``fov`` radians) that
    the floating control panel (``covered_right`` px at the right edge) leaves free.

    Returns (x offset of the look-at point from the box centre, height above it), metres: the
    camera looks past the box's centre by the offset, so the box sits in the middle of the free part.
    When the panel would leave under a third of the canvas, the whole canvas is used."""
    width_px, height_px = canvas
    free = width_px - covered_right if width_px - covered_right >= width_px / 3 else width_px
    tan_half = math.tan(fov / 2)
    # Metres per pixel at height h: 2 h tan(fov/2) / canvas height (square pixels).
    height = max(size[0] * margin * height_px / (2 * tan_half * free), size[1] * margin / (2 * tan_half))
    metres_per_px = 2 * height * tan_half / height_px
    return (width_px - free) / 2 * metres_per_px, height


def trajectory_status(source: str | None, n_known: int, n_frames: int, has_embeddings: bool) -> str:
    """The line under the view: where the track came from, coverage, and what colouring can do."""
    if source is None:
        return (
            "**No trajectory** for this video. Import one with "
            "`scenemark ingest VIDEO --trajectory track.csv` (frame,x,y or frame,lat,lon), or press "
            "*Estimate trajectory from the video* (visual odometry, scale unknown)."
        )
    scale = " · scale unknown (estimated from the video)" if source.lower() in SOURCES_WITHOUT_SCALE else " · metres"
    parts = [f"Trajectory: {source}{scale} · {n_known}/{n_frames} frames placed"]
    if not has_embeddings:
        parts.append("similarity colours need a trained model: train one, or colour by label")
    return " · ".join(parts)


# ----------------------------------------------------------------------------- the view


@dataclass(frozen=True)
class TrajectoryHandles:
    """The Trajectory folder's widgets."""

    colour_by: viser.GuiDropdownHandle
    status: viser.GuiMarkdownHandle
    estimate: viser.GuiButtonHandle
    scale: viser.GuiMarkdownHandle
    show: viser.GuiDropdownHandle


@dataclass
class TrajectoryView:
    """One browser's trajectory view: its scene nodes, colour mode and follow-the-frame marker."""

    session: ClientSession
    geometry: TrackGeometry | None = None
    frame_ids: np.ndarray | None = None
    source: str | None = None
    embeddings: np.ndarray | None = None
    predicted: np.ndarray | None = None
    predicted_codes: tuple[str, ...] = ()
    confidence: np.ndarray | None = None
    handles: TrajectoryHandles | None = None
    _points: Any = None
    _marker: Any = None
    _frame: int = 0
    _last_colour_time: float = 0.0
    _colour_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _pending: threading.Event = field(default_factory=threading.Event, repr=False)
    _closed: bool = False
    _estimating: bool = False
    _click_registered: bool = False
    _fitted: tuple[tuple[int, int], np.ndarray, float] | None = None  # (canvas, camera position, when) of the last fit

    # -------------------------------------------------------------- building

    @classmethod
    def attach(cls, session: ClientSession) -> "TrajectoryView":
        """Build the view for ``session`` and subscribe it to frame, run and anchor changes."""
        view = cls(session)
        view._build_gui()
        view.load_track()
        view.set_run(getattr(session, "review_run", None))
        session.frame_listeners.append(view.on_frame)
        session.run_listeners.append(view.set_run)
        session.app.listeners.append(view.on_snapshot)
        session.close_listeners.append(view.close)
        session.panels["trajectory"] = view
        if session.client is not None:
            session.client.camera.on_update(view._on_camera)
        threading.Thread(target=view._colour_worker, name="trajectory-colours", daemon=True).start()
        return view

    def _on_camera(self, camera: Any) -> None:
        """The browser's canvas changed size (its first report comes before the side panel takes its
        place; a window resize): fit again, unless the user has moved the camera since the fit."""
        fitted = self._fitted
        if fitted is None or self.geometry is None or self._closed:
            return
        canvas = (int(camera.image_width), int(camera.image_height))
        if canvas == fitted[0]:
            return
        untouched = np.allclose(np.asarray(camera.position, float), fitted[1], rtol=1e-3, atol=1e-6 * self.geometry.extent)
        if untouched or time.monotonic() - fitted[2] < REFIT_GRACE_S:
            self._place_camera()

    @property
    def scene(self):
        """This browser's scene (the shared server scene when there is no client, as in tests)."""
        client = self.session.client
        return client.scene if client is not None else self.session.app.server.scene

    def _build_gui(self) -> None:
        gui = self.session.gui
        with gui.add_folder("Trajectory", expand_by_default=True):
            show = gui.add_dropdown("Show", VIEWS, initial_value=VIEWS[0],
                                    hint="the drive, or the run's frame embeddings on their two principal axes")
            show.on_update(lambda _: self.load_track())
            mode = gui.add_dropdown("Colour by", COLOUR_MODES, initial_value=COLOUR_MODES[0])
            mode.on_update(lambda _: self.recolour())
            status = gui.add_markdown("")
            estimate = gui.add_button("Estimate trajectory from the video", hint="monocular visual odometry; scale unknown")
            estimate.on_click(lambda _: self.start_estimate())
            scale = gui.add_markdown("")
        self.handles = TrajectoryHandles(mode, status, estimate, scale, show)

    def load_track(self) -> None:
        """Put the points in the scene: the video's trajectory from the store (or the no-track
        state), or with Show = embedding map, the run's embeddings on their principal axes."""
        app = self.session.app
        for node in (self._points, self._marker):
            if node is not None:
                node.remove()
        self._points = self._marker = None
        if self.handles is not None and self.handles.show.value == VIEWS[1]:
            if self.embeddings is None:
                self.geometry, self.source = None, None
                self.handles.status.content = "The embedding map needs a trained model's embeddings of this video."
                return
            positions, source = embedding_map_positions(np.asarray(self.embeddings, np.float32)), "embedding map"
        else:
            track = app.store.trajectory(app.video.id)
            if track is None or len(track.frames) == 0:
                self.geometry, self.source = None, None
                self._update_status()
                return
            positions = frame_positions(track.frames, track.x, track.y, app.cache.n_frames)
            source = track.source
        if not np.isfinite(positions).any():
            self.geometry, self.source = None, None
            self._update_status()
            return
        self.geometry, self.source = TrackGeometry.of(positions), source
        points, self.frame_ids = self.geometry.scene_points()
        size = self.geometry.extent / 250
        self._points = self.scene.add_point_cloud(
            "/trajectory/points", points, self._colours(), point_size=size, point_shape="circle", precision="float32"
        )
        self._marker = self.scene.add_icosphere("/trajectory/here", radius=size * 4, color=(20, 20, 20))
        if not self._click_registered:
            self.scene.on_click()(self._on_click)
            self._click_registered = True
        self._place_camera()
        self._update_status()
        self.on_frame(self.session.frame)

    def start_estimate(self) -> threading.Thread | None:
        """Estimate the track by visual odometry in a background thread (the page stays live)."""
        if self.geometry is not None and self.source != "vo":
            self.handles.status.content = (
                f"Trajectory: {self.source} is imported and wins over an estimate "
                "(`scenemark trajectory estimate VIDEO --replace` overwrites it)"
            )
            return None
        if self._estimating:
            return None
        self._estimating = True
        thread = threading.Thread(target=self._estimate, name="trajectory-vo", daemon=True)
        thread.start()
        return thread

    def _estimate(self) -> None:
        from server.runs.ingest import estimate_trajectory_for

        app = self.session.app
        status = self.handles.status

        def progress(done: int, total: int | None) -> None:
            status.content = f"Estimating the trajectory by visual odometry: frame {done} of {total or app.cache.n_frames}"

        try:
            estimate_trajectory_for(app.store, app.data, app.video, progress=progress)
            self.load_track()
            app.publish()  # other browsers pick the new track up from the snapshot
        except Exception as exc:  # shown in the page; the stored track is unchanged on failure
            status.content = f"Not done: {exc}"
            log.exception("trajectory estimate failed")
        finally:
            self._estimating = False

    def _place_camera(self) -> None:
        client = self.session.client
        if client is None or self.geometry is None:
            return
        camera = client.camera
        try:
            canvas = (int(camera.image_width), int(camera.image_height))
            fov = float(camera.fov)
        except AssertionError:  # viser asserts on a client that has sent no camera state yet: a square guess
            canvas, fov = (800, 800), math.radians(75)
        if min(canvas) <= 0:
            canvas = (800, 800)
        offset, height = top_down_fit(self.geometry.size, fov, canvas, CONTROL_PANEL_PX)
        self._fitted = (canvas, np.asarray((offset, -height * 0.02, height), float), time.monotonic())
        # Top-down with north up, the track in the middle of what the control panel leaves free; a
        # hair of y offset keeps the view direction off the up axis. viser moves look_at with the
        # position: the position first, then the point looked at.
        with client.atomic():
            # viser's default far plane is 1000 scene units: a long drive fitted from higher up vanished.
            camera.far = max(1000.0, 4.0 * height)
            camera.near = max(0.01, height * 1e-4)
            camera.position = (offset, -height * 0.02, height)
            camera.look_at = (offset, 0.0, 0.0)
            camera.up_direction = (0.0, 1.0, 0.0)

    def _update_status(self) -> None:
        if self.source == "embedding map":
            self.handles.status.content = (f"Embedding map: the run's {len(self.frame_ids)} frame embeddings on their two "
                                           "principal axes (the paper's Fig. 4); a click goes to the nearest frame")
            return
        n_known = 0 if self.frame_ids is None or self.geometry is None else len(self.frame_ids)
        self.handles.status.content = trajectory_status(
            self.source, n_known, self.session.app.cache.n_frames, self.embeddings is not None
        )

    # -------------------------------------------------------------- data from the run and anchors

    def set_run(self, run: Any) -> None:
        """Use ``run``'s embeddings and predictions for this video (None: no model yet)."""
        app = self.session.app
        self.embeddings, self.predicted, self.predicted_codes, self.confidence = None, None, (), None
        if run is not None and getattr(run, "status", None) == "done":
            from server.runs.pipeline import embeddings_path  # server wiring: the run folder layout

            path = embeddings_path(app.data, run.id, app.video.id)
            if path.exists():
                self.embeddings = np.load(path, mmap_mode="r")
            pred = app.store.predictions(run.id, app.video.id)
            if pred is not None:
                self.predicted, self.predicted_codes = np.asarray(pred.label_index), tuple(pred.codes)
                self.confidence = None if pred.confidence is None else np.asarray(pred.confidence)
        if self.handles.show.value == VIEWS[1]:
            self.load_track()  # the map is made of this run's embeddings (and says so when there are none)
        else:
            self._update_status()
        self.recolour()

    def on_snapshot(self, _snapshot: Any) -> None:
        """Anchors or categories changed: reference colours (and label colours) follow; a video
        that had no track picks up one estimated meanwhile (in another browser)."""
        if self.geometry is None and not self._estimating:
            if self.session.app.store.trajectory(self.session.app.video.id) is not None:
                self.load_track()
            return
        if self.handles.colour_by.value not in SIMILARITY_MODES:
            self.recolour()

    # -------------------------------------------------------------- colours and marker

    def _colours(self) -> np.ndarray:
        """Colours of the scene points under the current mode."""
        assert self.geometry is not None and self.frame_ids is not None
        mode = self.handles.colour_by.value
        app = self.session.app
        snapshot = app.snapshot
        colors = {c.code: c.color for c in snapshot.categories} if snapshot is not None else {}
        if mode == COLOUR_MODES[4]:
            self.handles.scale.content = "Colours: the run's doubt of each frame's label, sure blue, unsure red."
            return doubt_colors(None if self.confidence is None else self.confidence[self.frame_ids], len(self.frame_ids))
        if mode == COLOUR_MODES[1] and self.predicted is not None:
            return label_colors(self.predicted[self.frame_ids], self.predicted_codes, colors)
        if mode == COLOUR_MODES[2] or (mode == COLOUR_MODES[1] and self.predicted is None):
            codes = [c.code for c in snapshot.categories] if snapshot is not None else []
            anchors = list(snapshot.anchors) if snapshot is not None else []
            ref = reference_labels(anchors, app.cache.n_frames, codes) if codes else np.full(app.cache.n_frames, NO_LABEL)
            return label_colors(ref[self.frame_ids], codes, colors)
        if self.embeddings is None:
            return np.full((len(self.frame_ids), 3), NO_LABEL_RGB, np.uint8)
        z = np.asarray(self.embeddings[self.frame_ids], np.float32)
        sims = z @ np.asarray(self.embeddings[self._frame], np.float32)
        if mode == COLOUR_MODES[0]:
            self.handles.scale.content = similarity_scale_text(sims)
            return relative_similarity_colors(sims)
        self.handles.scale.content = "Colours: similarity -1 blue, 0 green, 1 red."
        return similarity_colors(sims)

    def recolour(self) -> None:
        """Recompute every point's colour now."""
        if self.geometry is None or self._points is None:
            return
        with self._colour_lock:
            if self._closed:  # the scene nodes are gone with the session
                return
            self._points.colors = self._colours()
            self._last_colour_time = time.monotonic()

    def on_frame(self, frame: int) -> None:
        """The session shows ``frame``: move the marker; similarity colours follow (throttled)."""
        self._frame = int(frame)
        if self.geometry is None or self._marker is None or self._closed:
            return
        xy = self.geometry.scene_xy(self._frame)
        self._marker.visible = xy is not None
        if xy is not None:
            self._marker.position = (float(xy[0]), float(xy[1]), 0.0)
        if self.handles.colour_by.value in SIMILARITY_MODES and self.embeddings is not None:
            self._pending.set()

    def _colour_worker(self) -> None:
        # Latest frame wins: at most one recolour per COLOUR_UPDATE_MIN_S, the newest frame last.
        while not self._closed:
            if not self._pending.wait(timeout=0.5):
                continue
            wait = COLOUR_UPDATE_MIN_S - (time.monotonic() - self._last_colour_time)
            if wait > 0:
                time.sleep(wait)
            self._pending.clear()
            try:
                self.recolour()
            except Exception:  # a closed client must not kill the worker with a traceback storm
                log.exception("trajectory recolour failed")

    def _on_click(self, event: Any) -> None:
        if self.geometry is None or (self.session.client is not None and event.client_id != self.session.client.client_id):
            return
        ground = ray_ground_point(event.ray_origin, event.ray_direction)
        point = None if ground is None else ground + self.geometry.centre
        frame = pick_frame(self.geometry.positions, point, PICK_RADIUS_FRACTION * self.geometry.extent)
        if frame is not None:
            self.session.seek(frame)

    def close(self) -> None:
        """Stop the colour worker and leave the scene and the app's listeners (the session is closing)."""
        with self._colour_lock:  # a recolour in progress finishes first
            self._closed = True
        self._pending.set()
        try:
            self.session.app.listeners.remove(self.on_snapshot)
        except ValueError:
            pass
        for node in (self._points, self._marker):
            if node is not None:
                try:
                    node.remove()
                except Exception:  # the browser (and its scene) may already be gone
                    pass
