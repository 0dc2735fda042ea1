"""Clips joined into one project video: frame-exact across the cut, cuts recorded, mismatches refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from annotator.media.joined import JoinError, is_join_manifest, open_joined, read_manifest, write_manifest
from annotator.media.videowrite import write_h264
from server.cli import main
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import open_store
from tests.test_framecache import shared_data_dir
from tests.test_video import H, W, barcode_frame, read_barcode, write_barcode_video


def test_joined_frames_run_on_across_the_cut_and_cuts_are_recorded(tmp_path: Path) -> None:
    a = write_barcode_video(tmp_path / "a.mp4", 30, first=0, gop=250)
    # The second clip is bigger (same aspect): it is scaled to the first clip's size.
    b = tmp_path / "b.mp4"
    write_h264(b, (barcode_frame(30 + k, W * 2, H * 2) for k in range(25)), 30, gop=250)
    manifest = write_manifest(tmp_path / "trip.join.json", [a, b])
    assert is_join_manifest(manifest) and read_manifest(manifest) == ([a.resolve(), b.resolve()], None)
    source = open_joined(manifest)
    assert (source.width, source.height, source.fps, source.name) == (W, H, 30.0, "trip")
    frames = list(source)
    assert [read_barcode(f) for f in frames] == list(range(55))
    assert [(c.name, c.start_frame, c.frame_count) for c in source.cuts] == [("a.mp4", 0, 30), ("b.mp4", 30, 25)]

    data = DataDir(tmp_path / "data" / "scenemark.db")
    with open_store(data.db) as store:
        result = ingest(store, data, manifest)
        assert (result.video.name, result.video.frame_count) == ("trip", 55)
        assert [(c.name, c.start_frame, c.frame_count) for c in store.clips(result.video.id)] == [("a.mp4", 0, 30), ("b.mp4", 30, 25)]
        assert read_barcode(result.cache.display_frame(30)) == 30
        np.testing.assert_allclose(result.cache.times, np.arange(55) / 30, atol=1e-6)  # the clock runs on
        again = ingest(store, data, manifest)  # cache reused: the clips come from the store
        assert not again.cache_built and len(store.clips(again.video.id)) == 2
    fresh = DataDir(tmp_path / "data" / "other.db")  # a new store beside the old cache: counted again
    with open_store(fresh.db) as store:
        result = ingest(store, fresh, manifest)
        assert not result.cache_built
        assert [c.start_frame for c in store.clips(result.video.id)] == [0, 30]


def test_join_refuses_mixed_frame_rates_and_aspect_ratios(tmp_path: Path) -> None:
    a = write_barcode_video(tmp_path / "a.mp4", 5, fps=30)
    b = write_barcode_video(tmp_path / "b.mp4", 5, fps=25)
    with pytest.raises(JoinError, match=r"clip 2 \(b.mp4\) runs at 25 fps; expected 30 fps"):
        open_joined(write_manifest(tmp_path / "x.join.json", [a, b]))
    c = tmp_path / "c.mp4"
    write_h264(c, (barcode_frame(k, W, W) for k in range(5)), 30)
    with pytest.raises(JoinError, match=r"clip 2 \(c.mp4\) is \d+x\d+; expected the first clip's aspect ratio"):
        open_joined(write_manifest(tmp_path / "y.join.json", [a, c]))
    with pytest.raises(JoinError, match="z.join.json: .*missing.mp4: no such file"):
        write_manifest(tmp_path / "z.join.json", [a, tmp_path / "missing.mp4"])
    (tmp_path / "w.join.json").write_text(json.dumps({"format": "scenemark.join", "version": 1, "clips": ["a.mp4", "gone.mp4"]}))
    with pytest.raises(JoinError, match="clip 2 of 2: .*gone.mp4: no such file"):
        open_joined(tmp_path / "w.join.json")


@pytest.mark.parametrize(
    "doc, message",
    [
        ("not json", "not a readable join manifest"),
        (json.dumps({"format": "other", "version": 1, "clips": ["a", "b"]}), "expected {\"format\": \"scenemark.join\""),
        (json.dumps({"format": "scenemark.join", "version": 1, "clips": ["a"]}), "at least two clip paths"),
        (json.dumps({"format": "scenemark.join", "version": 1, "clips": ["a", "b"], "fps": -3}), "fps: expected a positive"),
    ],
)
def test_bad_manifests_are_named(tmp_path: Path, doc: str, message: str) -> None:
    path = tmp_path / "bad.join.json"
    path.write_text(doc)
    with pytest.raises(JoinError, match=message):
        read_manifest(path)
    with pytest.raises(JoinError, match="must end with .join.json"):
        write_manifest(tmp_path / "bad.json", ["a", "b"])


def test_cli_join_ingests_and_lists_the_cuts(tmp_path: Path, capsys) -> None:
    a = write_barcode_video(tmp_path / "a.mp4", 12)
    b = write_barcode_video(tmp_path / "b.mp4", 8, first=12)
    db = tmp_path / "data" / "scenemark.db"
    assert main(["join", str(tmp_path / "trip.join.json"), str(a), str(b), "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert "20 frames at 30 fps from 2 clips; cuts recorded at frames 12" in out
    assert "2. b.mp4: frames 12-19" in out


@pytest.mark.realdata
def test_real_dashcam_clips_join_in_order(tmp_path: Path) -> None:
    dad = shared_data_dir() / "dad"
    clips = sorted(dad.glob("dad_*.mp4"))[:3]
    if len(clips) < 3:
        pytest.skip(f"DAD clips not found in {dad} (set SCENEMARK_SHARED_DATA to the shared data folder)")
    source = open_joined(write_manifest(tmp_path / "dad.join.json", clips))
    n = sum(1 for _ in source.iter_resized([(64, 36)]))
    assert n == 300 and [c.start_frame for c in source.cuts] == [0, 100, 200]
    assert source.fps == 20.0


def test_a_clip_changed_after_the_manifest_was_written_is_refused(tmp_path: Path) -> None:
    a = write_barcode_video(tmp_path / "a.mp4", 5)
    b = write_barcode_video(tmp_path / "b.mp4", 5, first=5)
    manifest = write_manifest(tmp_path / "t.join.json", [a, b])
    write_barcode_video(b, 6, first=40)  # re-recorded
    with pytest.raises(JoinError, match=r"clip 2 \(b.mp4\) changed on disk since the manifest was written"):
        open_joined(manifest)


def test_the_page_marks_the_cuts_of_a_joined_video(tmp_path: Path) -> None:
    from server.web.app import AnnotatorApp
    from server.web.timeline import CUT_RGB, frame_column

    a = write_barcode_video(tmp_path / "a.mp4", 20)
    b = write_barcode_video(tmp_path / "b.mp4", 10, first=20)
    data = DataDir(tmp_path / "data" / "scenemark.db")
    with open_store(data.db) as store:
        result = ingest(store, data, write_manifest(tmp_path / "trip.join.json", [a, b]))
        app = AnnotatorApp.start(store, data, result.video, result.cache, port=0, per_client=False, background_jobs=False)
        try:
            page = app.open_session(app.server.gui, None)
            assert "joined from 2 clips, cuts at frames 20" in page.status
            strip = page.timeline.render(0)
            x = frame_column(20, 30, strip.shape[1])
            assert tuple(strip[0, x]) == CUT_RGB and tuple(strip[2, x]) != CUT_RGB  # dashed
        finally:
            app.close()
