"""A corpus of bad inputs through the CLI, the way a user meets them: each gets one clear error line
naming the input and what was expected (exit 1), or is handled correctly; a failed command writes
nothing (the database dump is unchanged). Property tests: no parser ever raises anything but its
own error on arbitrary bytes, and a failed import never writes.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from annotator.media.joined import JoinError, read_manifest
from server.cli import main
from store import open_store
from tests.test_video import write_barcode_video

N = 30


def dump(db: Path) -> list[str]:
    if not db.exists():
        return []
    with sqlite3.connect(db) as conn:
        return list(conn.iterdump())


@pytest.fixture
def env(tmp_path: Path):
    video = write_barcode_video(tmp_path / "clip.mp4", N)
    db = tmp_path / "data" / "scenemark.db"
    assert main(["ingest", str(video), "--db", str(db)]) == 0
    assert main(["anchors", "import", "1", str(write(tmp_path / "ok.csv", "frame,label\n0,SR\n10,TR\n")), "--db", str(db)]) == 0
    return video, db, tmp_path


def write(path: Path, content: str | bytes) -> Path:
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    return path


def fails_cleanly(capsys, db: Path, argv: list[str], *needles: str) -> str:
    """The command exits 1 with one error line containing every needle, and the store is unchanged."""
    before = dump(db)
    capsys.readouterr()
    assert main(argv + ["--db", str(db)]) == 1
    # A progress bar that had started clears itself with carriage returns (leave=False): what a
    # terminal shows is what follows the last one.
    err = capsys.readouterr().err.split("\r")[-1].strip()
    assert err.startswith("scenemark: error: ") and err.count("scenemark: error: ") == 1, err
    for needle in needles:
        assert needle in err, f"{needle!r} not in {err!r}"
    assert dump(db) == before
    return err


# ----------------------------------------------------------------------------- videos


def test_bad_video_files(env, capsys) -> None:
    _, db, tmp = env
    empty = write(tmp / "empty.mp4", b"")
    fails_cleanly(capsys, db, ["ingest", str(empty)], "empty.mp4", "expected")
    text = write(tmp / "notes.mp4", "these are my notes, not a video\n")
    fails_cleanly(capsys, db, ["ingest", str(text)], "notes.mp4", "expected a video file")
    fails_cleanly(capsys, db, ["ingest", str(tmp / "missing.mp4")], "missing.mp4", "no such file")


def test_truncated_mp4_keeps_what_decodes_or_fails_clearly(env, capsys) -> None:
    video, db, tmp = env
    whole = video.read_bytes()
    cut = write(tmp / "cut.mp4", whole[: len(whole) // 2])
    before = dump(db)
    code = main(["ingest", str(cut), "--db", str(db)])
    err = capsys.readouterr().err
    if code == 0:  # the frames that decode form a shorter video (FFmpeg and OpenCV do the same)
        with open_store(db) as store:
            v = [v for v in store.list_videos() if v.name == "cut.mp4"][0]
            assert 0 < v.frame_count <= N
    else:
        assert "cut.mp4" in err and dump(db) == before


def test_image_folders(env, capsys) -> None:
    _, db, tmp = env
    mixed = tmp / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "000.png"), np.zeros((36, 64, 3), np.uint8))
    cv2.imwrite(str(mixed / "001.png"), np.zeros((40, 64, 3), np.uint8))
    fails_cleanly(capsys, db, ["ingest", str(mixed), "--fps", "5"], "001.png", "expected 64x36")
    fake = tmp / "fake"
    fake.mkdir()
    cv2.imwrite(str(fake / "000.png"), np.zeros((36, 64, 3), np.uint8))
    write(fake / "001.jpg", "not an image")
    fails_cleanly(capsys, db, ["ingest", str(fake), "--fps", "5"], "001.jpg", "not a readable image")
    notes = tmp / "withnotes"
    notes.mkdir()
    for k in range(3):
        cv2.imwrite(str(notes / f"{k:03d}.png"), np.full((36, 64, 3), k * 50, np.uint8))
    write(notes / "README.txt", "a non-image file beside the frames is ignored")
    assert main(["ingest", str(notes), "--fps", "5", "--db", str(db)]) == 0
    assert "3 frames at 5 fps" in capsys.readouterr().out


def test_one_frame_video_is_a_video(env, capsys) -> None:
    _, db, tmp = env
    one = write_barcode_video(tmp / "one.mp4", 1)
    assert main(["ingest", str(one), "--db", str(db)]) == 0
    assert "1 frames at 30 fps" in capsys.readouterr().out


def test_video_changed_on_disk_after_ingest(env, capsys) -> None:
    video, db, _ = env
    write_barcode_video(video, N + 5, first=7)  # re-recorded under the same name
    capsys.readouterr()
    assert main(["ingest", str(video), "--db", str(db)]) == 0
    err = capsys.readouterr().err
    assert "changed on disk since it was ingested as video 1" in err and "keeps its anchors" in err
    with open_store(db) as store:
        assert [a.frame for a in store.anchors(1)] == [0, 10]  # the old video's anchors untouched
        assert store.anchors(2) == []
    fails_cleanly(capsys, db, ["anchors", "export", str(video)], "matches the path of videos [1, 2]", "use an id")


# ----------------------------------------------------------------------------- trajectories


@pytest.mark.parametrize(
    "text, needles",
    [
        ("frame,x,y\n0,0,0\n1,nan,0\n", ["line 3", "x"]),
        ("frame,x,y\n0,0,0\n0,1,1\n", ["line 3", "already has a point"]),
        ("frame,x,y\n-1,0,0\n", ["line 2"]),
        ("frame,x,y\n99,0,0\n", ["line 2"]),
        ("frame,lat,lon\n0,91,0\n", ["line 2"]),
        ("f,x\n0,0\n", ["header"]),
    ],
)
def test_bad_trajectory_files(env, capsys, text, needles) -> None:
    video, db, tmp = env
    path = write(tmp / "t.csv", text)
    fails_cleanly(capsys, db, ["ingest", str(video), "--trajectory", str(path)], "t.csv", *needles)


def test_trajectory_with_missing_frames_is_kept_with_gaps(env, capsys) -> None:
    video, db, tmp = env
    path = write(tmp / "gaps.csv", "frame,x,y\n0,0,0\n10,5,0\n29,9,1\n")
    assert main(["ingest", str(video), "--trajectory", str(path), "--db", str(db)]) == 0
    with open_store(db) as store:
        assert store.trajectory(1).frames.tolist() == [0, 10, 29]


# ----------------------------------------------------------------------------- anchor files


@pytest.mark.parametrize(
    "name, content, needles",
    [
        ("types.json", {"anchors": [{"frame": "ten", "label": "SR"}]}, ["anchors[0].frame"]),
        ("huge.json", {"anchors": [{"frame": 10**30, "label": "SR"}]}, ["anchors[0].frame"]),
        ("negative.csv", "frame,label\n-3,SR\n", ["line 2"]),
        ("unknown.csv", "frame,label\n0,XX\n", ["line 2", "XX"]),
        ("duplicate.csv", "frame,label\n4,SR\n4,TR\n", ["line 3", "duplicate"]),
        ("fingerprint.json", {"video": {"name": "clip.mp4", "frames": N, "fps": 30, "fingerprint": "0" * 32}, "anchors": []},
         ["fingerprint"]),
        ("latin1.csv", b"frame,label\n0,S\xe9R\n", ["UTF-8"]),
        ("notjson.json", "{not json", ["notjson.json"]),
        ("float.csv", "frame,label\n2.5,SR\n", ["line 2"]),
    ],
)
def test_bad_anchor_files(env, capsys, name, content, needles) -> None:
    _, db, tmp = env
    if isinstance(content, dict):
        doc = {"format": "scenemark.anchors", "version": 1, "categories": [], **content}
        content = json.dumps(doc)
    path = write(tmp / name, content)
    fails_cleanly(capsys, db, ["anchors", "import", "1", str(path)], name, *needles)


# ----------------------------------------------------------------------------- properties


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400))
def test_any_bytes_as_an_anchor_file_fail_cleanly_and_write_nothing(env, capsys, data) -> None:
    _, db, tmp = env
    path = write(tmp / "random.json", data)
    before = dump(db)
    code = main(["anchors", "import", "1", str(path), "--db", str(db)])
    capsys.readouterr()
    if code != 0:
        assert code == 1 and dump(db) == before


@settings(max_examples=100, deadline=None)
@given(text=st.text(max_size=300))
def test_any_text_as_a_join_manifest_raises_only_join_error(tmp_path_factory, text) -> None:
    path = tmp_path_factory.mktemp("m") / "x.join.json"
    path.write_text(text, encoding="utf-8")
    try:
        read_manifest(path)
    except JoinError:
        pass
