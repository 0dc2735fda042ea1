"""The similarity-coloured trajectory: pure colour/geometry/picking helpers with exact numbers, and
the view on a real in-process viser server (points, colour modes, marker, click-to-seek, no-track)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import viser

from annotator.core.anchors import Anchor
from annotator.core.categories import NO_LABEL_RGB
from server.runs.paths import DataDir
from server.runs.pipeline import embeddings_path
from server.web.trajectory_view import (
    COLOUR_MODES,
    VIEWS,
    TrackGeometry,
    TrajectoryView,
    frame_positions,
    label_colors,
    pick_frame,
    ray_ground_point,
    similarity_colors,
    trajectory_status,
)
from store import open_store

N = 40
COLORS = {"SR": "#3b82f6", "TR": "#f59e0b", "AT": "#ef4444"}


def test_frame_positions_interpolate_between_samples_and_leave_the_rest_unknown() -> None:
    xy = frame_positions(np.array([1, 3]), np.array([0.0, 2.0]), np.array([10.0, 14.0]), 5)
    assert np.isnan(xy[0]).all() and np.isnan(xy[4]).all()
    np.testing.assert_array_equal(xy[1:4], [[0, 10], [1, 12], [2, 14]])


def test_similarity_colours_run_blue_to_red() -> None:
    rgb = similarity_colors(np.array([-1.0, 0.0, 1.0, 0.5, np.nan, 7.0]))
    assert rgb.dtype == np.uint8 and rgb.shape == (6, 3)
    assert rgb[0].tolist() == [0, 0, 128]  # -1: blue
    assert rgb[2].tolist() == [128, 0, 0]  # +1: red
    assert rgb[3].tolist() == [255, 128, 0]
    assert rgb[4].tolist() == rgb[0].tolist() and rgb[5].tolist() == rgb[2].tolist()  # NaN -> -1, clipped


def test_relative_colours_rank_the_similarities_of_this_frame() -> None:
    from server.web.trajectory_view import relative_similarity_colors, similarity_scale_text

    sims = np.array([0.97, 0.99, 0.98, 0.98, np.nan])  # a new drive: every cosine near 1
    rgb = relative_similarity_colors(sims)
    assert rgb[1].tolist() == similarity_colors(np.array([1.0]))[0].tolist()  # the most similar: red
    assert rgb[4].tolist() == similarity_colors(np.array([-1.0]))[0].tolist()  # NaN: the least similar
    assert rgb[2].tolist() == rgb[3].tolist()  # ties share a rank
    assert relative_similarity_colors(np.array([0.5])).shape == (1, 3)
    assert similarity_scale_text(sims) == ("Colours rank each point's similarity to this frame: blue 0.97 (least similar), "
                                           "green 0.98 (median), red 0.99 (most similar).")


def test_label_colours_use_category_colours_and_grey_for_no_label() -> None:
    rgb = label_colors(np.array([0, 2, -1, 9]), ["SR", "TR", "AT"], COLORS)
    assert rgb.tolist() == [[59, 130, 246], [239, 68, 68], list(NO_LABEL_RGB), list(NO_LABEL_RGB)]


def test_ray_meets_the_ground_or_not() -> None:
    np.testing.assert_allclose(ray_ground_point((0, 0, 10), (0.1, 0.2, -1)), [1.0, 2.0])
    assert ray_ground_point((0, 0, 10), (1, 0, 0)) is None  # parallel
    assert ray_ground_point((0, 0, 10), (0, 0, 1)) is None  # pointing away


def test_pick_frame_takes_the_nearest_point_within_the_radius() -> None:
    positions = np.array([[0, 0], [10, 0], [np.nan, np.nan], [20, 0]], float)
    assert pick_frame(positions, np.array([9.0, 1.0]), radius=2.0) == 1
    assert pick_frame(positions, np.array([15.0, 9.0]), radius=2.0) is None
    assert pick_frame(positions, None, radius=2.0) is None


def test_geometry_recentres_known_points() -> None:
    g = TrackGeometry.of(np.array([[1000, 2000], [np.nan, np.nan], [1010, 2004]], float))
    np.testing.assert_array_equal(g.centre, [1005, 2002])
    assert g.extent == 10.0
    points, frames = g.scene_points()
    assert frames.tolist() == [0, 2]
    np.testing.assert_array_equal(points, [[-5, -2, 0], [5, 2, 0]])
    assert g.scene_xy(1) is None


def test_status_lines() -> None:
    assert "No trajectory" in trajectory_status(None, 0, 10, False)
    assert trajectory_status("gps", 10, 10, True) == "Trajectory: gps · metres · 10/10 frames placed"
    assert "scale unknown" in trajectory_status("odometry", 5, 10, True)
    assert "need a trained model" in trajectory_status("gps", 10, 10, False)


# ----------------------------------------------------------------------------- the view, in-process


@dataclass
class FakeSession:
    """The parts of server.web.app.ClientSession the view uses."""

    app: Any
    gui: Any
    client: Any = None
    frame: int = 0
    review_run: Any = None
    frame_listeners: list = field(default_factory=list)
    run_listeners: list = field(default_factory=list)
    close_listeners: list = field(default_factory=list)
    panels: dict = field(default_factory=dict)
    seeks: list = field(default_factory=list)

    def seek(self, frame: int) -> None:
        self.seeks.append(frame)


@pytest.fixture
def world(tmp_path: Path):
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    data = DataDir(tmp_path / "scenemark.db")
    store = open_store(data.db)
    video = store.add_video(str(tmp_path / "v.mp4"), "v.mp4", "f" * 32, 10.0, N, 64, 48)
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(20, "TR")], None, "test")
    snapshot = SimpleNamespace(categories=tuple(store.categories()), anchors=tuple(store.anchors(video.id)))
    app = SimpleNamespace(store=store, data=data, video=video, cache=SimpleNamespace(n_frames=N), server=server,
                          snapshot=snapshot, listeners=[])
    yield app
    store.close()
    server.stop()


def test_no_trajectory_state(world) -> None:
    view = TrajectoryView.attach(FakeSession(world, world.server.gui))
    assert view.geometry is None
    assert "No trajectory" in view.handles.status.content
    view.on_frame(5)  # nothing to move, and no error
    view.close()


def test_points_colours_marker_and_click(world) -> None:
    store, video = world.store, world.video
    frames = np.arange(0, N, 2)
    store.set_trajectory(video.id, frames, frames * 1.0, np.zeros(len(frames)), "gps")
    # A finished run with embeddings: frames 0-19 point one way, 20-39 the opposite way.
    run = store.create_run(video.id, "fast", {"steps": 1})
    store.update_run(run.id, status="running")
    run = store.update_run(run.id, status="done")
    z = np.zeros((N, 4), np.float32)
    z[:20, 0], z[20:, 0] = 1.0, -1.0
    path = embeddings_path(world.data, run.id, video.id)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, z)
    labels = np.r_[np.zeros(20, int), np.ones(20, int)]
    store.put_predictions(run.id, video.id, labels, np.zeros((N, 2)), codes=["SR", "TR"])

    session = FakeSession(world, world.server.gui, review_run=run)
    view = TrajectoryView.attach(session)
    assert view.handles.status.content == "Trajectory: gps · metres · 39/40 frames placed"
    assert len(view.frame_ids) == 39  # frame 39 lies after the last sample
    assert view.handles.colour_by.value == COLOUR_MODES[0]  # relative by default: ranks, with the scale shown
    relative = np.asarray(view._points.colors)
    assert (relative[:20] == relative[0]).all() and relative[0].tolist() != relative[25].tolist()
    assert view.handles.scale.content.startswith("Colours rank each point's similarity to this frame: blue -1.00")
    view.handles.colour_by.value = COLOUR_MODES[3]  # the absolute scale
    colours = np.asarray(view._points.colors)
    assert colours[:10].tolist() == [[128, 0, 0]] * 10  # similar to frame 0: red
    assert colours[20:].tolist() == [[0, 0, 128]] * 19  # opposite: blue

    session.frame_listeners[0](30)  # playback reaches frame 30: marker moves there
    np.testing.assert_allclose(view._marker.position, (30 - 19, 0, 0))
    view.recolour()
    assert np.asarray(view._points.colors)[0].tolist() == [0, 0, 128]

    view.handles.colour_by.value = COLOUR_MODES[1]  # predicted label colours
    assert np.asarray(view._points.colors)[[0, 25]].tolist() == [[59, 130, 246], [245, 158, 11]]
    view.handles.colour_by.value = COLOUR_MODES[2]  # reference label colours
    assert np.asarray(view._points.colors)[[0, 25]].tolist() == [[59, 130, 246], [245, 158, 11]]

    # A click ray straight down onto x = 12 (scene x = 12 - 19) jumps to frame 12; far off does nothing.
    view._on_click(SimpleNamespace(client_id=0, ray_origin=(12 - 19.0, 0.0, 50.0), ray_direction=(0.0, 0.0, -1.0)))
    view._on_click(SimpleNamespace(client_id=0, ray_origin=(0.0, 30.0, 50.0), ray_direction=(0.0, 0.0, -1.0)))
    assert session.seeks == [12]

    # The embedding map: the run's embeddings on two axes; the two directions of z land apart.
    view.handles.show.value = VIEWS[1]
    assert view.source == "embedding map" and len(view.frame_ids) == N
    assert view.handles.status.content.startswith(f"Embedding map: the run's {N} frame embeddings")
    xy = view.geometry.positions
    assert np.allclose(xy[:20], xy[0]) and np.allclose(xy[20:], xy[20]) and abs(xy[0, 0] - xy[20, 0]) == pytest.approx(100.0)
    centre = view.geometry.centre
    view._on_click(SimpleNamespace(client_id=0, ray_origin=(xy[25, 0] - centre[0], xy[25, 1] - centre[1], 50.0),
                                   ray_direction=(0.0, 0.0, -1.0)))
    assert session.seeks[-1] >= 20  # a frame of that cluster
    view.handles.colour_by.value = COLOUR_MODES[4]  # doubt: this run stored no confidence, so grey
    assert np.asarray(view._points.colors)[0].tolist() == list(NO_LABEL_RGB)
    view.handles.show.value = VIEWS[0]
    assert view.source == "gps" and len(view.frame_ids) == 39

    session.run_listeners[0](None)  # no model: similarity mode greys out, status says why
    view.handles.colour_by.value = COLOUR_MODES[0]
    assert np.asarray(view._points.colors)[0].tolist() == list(NO_LABEL_RGB)
    assert "need a trained model" in view.handles.status.content
    view.close()


def test_estimate_button_fills_a_missing_track_by_visual_odometry(tmp_path: Path) -> None:
    from annotator.media.videowrite import write_h264
    from server.runs.ingest import ingest
    from tests.test_odometry import render_pinhole_clip  # a true pinhole drive with a turn

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    data = DataDir(tmp_path / "scenemark.db")
    store = open_store(data.db)
    try:
        clip = render_pinhole_clip(n=40)
        path = tmp_path / "drive.mp4"
        write_h264(path, [np.repeat(f[:, :, None], 3, axis=2) for f in clip.frames], fps=15.0)
        result = ingest(store, data, path)
        snapshot = SimpleNamespace(categories=tuple(store.categories()), anchors=())
        app = SimpleNamespace(store=store, data=data, video=result.video, cache=result.cache, server=server,
                              snapshot=snapshot, listeners=[], publish=lambda: None)
        view = TrajectoryView.attach(FakeSession(app, server.gui))
        assert view.geometry is None and "Estimate trajectory" in view.handles.status.content
        view.start_estimate().join(timeout=60)
        assert view.source == "vo" and view.geometry is not None
        assert "scale unknown" in view.handles.status.content
        assert store.trajectory(result.video.id).source == "vo"
        view.close()
    finally:
        store.close()
        server.stop()


def test_the_embedding_map_lays_frames_on_their_two_principal_axes() -> None:
    from server.web.trajectory_view import MAP_EXTENT, doubt_colors, embedding_map_positions

    rng = np.random.default_rng(0)
    z = np.zeros((6, 4))
    z[:3, 0], z[3:, 0] = 1.0, -1.0  # the first axis: two groups
    z[:, 1] = [0.1, 0.0, -0.1, 0.1, 0.0, -0.1]  # the second: a small spread within each
    z += rng.normal(0, 1e-9, z.shape)
    xy = embedding_map_positions(z)
    assert xy.shape == (6, 2) and np.ptp(xy[:, 0]) == pytest.approx(MAP_EXTENT)
    assert (np.sign(xy[:3, 0]) != np.sign(xy[3:, 0])).all()  # the two groups on either side
    assert np.ptp(xy[:, 1]) == pytest.approx(MAP_EXTENT * 0.2 / 2.0, rel=1e-3)
    assert embedding_map_positions(np.zeros((1, 4))).shape == (1, 2)
    assert doubt_colors(np.array([1.0, 0.0]), 2).tolist() == [[0, 0, 128], [128, 0, 0]]
    assert doubt_colors(None, 2).tolist() == [list(NO_LABEL_RGB)] * 2


def test_top_down_fit_centres_the_track_in_the_part_the_control_panel_leaves_free() -> None:
    import math

    from server.web.trajectory_view import top_down_fit

    fov = 2 * math.atan(0.5)  # tan(fov / 2) = 0.5: at height h the canvas shows h metres top to bottom
    # 800 x 600 px, the right 400 covered: 400 px free for 100 m wide, so 0.25 m a pixel at height 150;
    # the free part's middle is 200 px (50 m) left of the canvas middle.
    assert top_down_fit((100.0, 10.0), fov, (800, 600), 400, margin=1.0) == pytest.approx((50.0, 150.0))
    assert top_down_fit((10.0, 100.0), fov, (800, 600), 400, margin=1.0) == pytest.approx((100 / 600 * 200, 100.0))
    # A canvas the panel would leave under a third of: the whole canvas is used.
    assert top_down_fit((100.0, 10.0), fov, (500, 600), 400, margin=1.0) == pytest.approx((0.0, 120.0))
