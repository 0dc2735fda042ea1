"""Synthetic drives: determinism, truth, anchors, trajectory, files."""

from __future__ import annotations

import csv
import json

import av
import numpy as np
import pytest

from annotator.core.anchors import anchors_from_labels
from annotator.synth.drive import DriveConfig, SynthConfigError, generate_demo, label_shares, render_drive, write_drive
from annotator.synth.plan import AT, CODES, TR, max_reaction_frames
from annotator.synth.traffic import lateral_profile
from annotator.synth.world import ALERT_Z_M, DISTANT_TRAFFIC_M, alert_frames, in_view_on_carriageway

SMALL = dict(width=128, height=72)


@pytest.fixture(scope="module")
def drive():
    return render_drive(DriveConfig(seed=3, route="part1", minutes=0.5, **SMALL))


@pytest.fixture(scope="module")
def drive_part2():
    return render_drive(DriveConfig(seed=3, route="part2", minutes=0.5, **SMALL))


def _true_changes(labels: np.ndarray) -> list[int]:
    return [a.frame for a in anchors_from_labels(labels, CODES)]


def test_same_seed_same_frames_and_truth(drive):
    again = render_drive(DriveConfig(seed=3, route="part1", minutes=0.5, **SMALL))
    assert np.array_equal(again.label_index, drive.label_index)
    assert again.anchors == drive.anchors
    assert np.array_equal(again.world.kin.x, drive.world.kin.x)
    for k in (0, 137, drive.n_frames - 1):
        assert np.array_equal(again.frame(k), drive.frame(k))


def test_other_seed_or_route_differs(drive, drive_part2):
    other = render_drive(DriveConfig(seed=4, route="part1", minutes=0.5, **SMALL))
    assert not np.array_equal(other.label_index, drive.label_index)
    assert not np.array_equal(other.frame(100), drive.frame(100))
    assert not np.array_equal(drive_part2.frame(100), drive.frame(100))


def test_frame_shape_and_length(drive):
    assert drive.n_frames == 450  # 0.5 min at 15 fps
    img = drive.frame(10)
    assert img.shape == (72, 128, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError, match="outside the drive"):
        drive.frame(450)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_label_appears_in_half_a_minute(seed):
    d = render_drive(DriveConfig(seed=seed, route="part2", minutes=0.5, **SMALL))
    shares = label_shares(d.labels)
    assert all(shares[c] > 0 for c in CODES), shares


def test_segments_alternate_and_are_long_enough(drive):
    labels = drive.label_index
    changes = _true_changes(labels) + [drive.n_frames]
    for a, b in zip(changes, changes[1:]):
        if b < drive.n_frames:
            assert labels[a] != labels[b]
        # 3 s minimum, less one frame per boundary the geometry may shift an AT start or end.
        assert b - a >= 3 * 15 - 2 * 8


def test_anchors_follow_each_change_within_the_reaction_delay(drive, drive_part2):
    for d in (drive, drive_part2):
        changes = _true_changes(d.label_index)
        assert [a.frame for a in d.anchors][0] == 0
        assert len(d.anchors) == len(changes)
        bound = max_reaction_frames(15.0)
        for i, (anchor, change) in enumerate(zip(d.anchors, changes)):
            assert anchor.label == CODES[d.label_index[change]]
            if i == 0:
                continue
            assert 1 <= anchor.frame - change <= bound  # reaction 0.2-0.6 s plus jitter
            next_change = changes[i + 1] if i + 1 < len(changes) else d.n_frames
            assert anchor.frame < next_change  # never crosses into the next segment


def test_trajectory_turns_only_where_labels_say_tr(drive, drive_part2):
    for d in (drive, drive_part2):
        kin = d.world.kin
        heading = np.rad2deg(kin.heading)
        changes = _true_changes(d.label_index) + [d.n_frames]
        seen_turn = False
        for a, b in zip(changes, changes[1:]):
            turned = abs(heading[b - 1] - heading[a])
            if CODES[d.label_index[a]] == TR:
                seen_turn = True
                assert turned > 40.0
            else:
                assert turned < 4.0
        assert seen_turn
        # x, y are integrated from speed: each step is speed / fps long.
        steps = np.hypot(np.diff(kin.x), np.diff(kin.y))
        assert np.allclose(steps, kin.speed[:-1] / 15.0, rtol=1e-6)


def test_alerting_road_users_define_at(drive, drive_part2):
    for d in (drive, drive_part2):
        w = d.world
        alert = alert_frames(w)
        labels = d.label_index
        tr = labels == CODES.index(TR)
        assert np.array_equal(labels == CODES.index(AT), alert & ~tr)
        # AT frames are mostly those the plan meant (the geometry may move a boundary by a few frames).
        planned = np.zeros(d.n_frames, dtype=bool)
        for seg in w.segments:
            if seg.label == AT:
                planned[seg.start : seg.end + 1] = True
        assert np.mean(planned != (labels == CODES.index(AT))) < 0.02
        for actor in w.actors:
            for j in range(0, len(actor.s), 3):
                k = actor.f0 + j
                if not actor.alerting:
                    # Background traffic on the carriageway keeps its distance.
                    hs, hu = actor.half_extents(j)
                    if abs(actor.u[j]) - hu < w.layout.w(actor.s[j]):
                        assert actor.s[j] - hs - w.kin.s[k] >= DISTANT_TRAFFIC_M
                elif in_view_on_carriageway(w, actor, j):
                    # Alerts are close: most of the frame height, not a speck at the horizon.
                    assert actor.s[j] - w.kin.s[k] < ALERT_Z_M


def test_lateral_profile_enters_and_leaves_at_the_given_times():
    tk = np.array([-0.225, -0.1125, 0.0, 0.45, 0.5, 1.0, 1.225, 2.0])
    # 1 m/s would not get 2 m in and out within one second: it speeds up to 2 * 2 / 0.9 m/s.
    d = lateral_profile(tk, 0.0, 1.0, d_lane=2.0, d_side=-1.0, v_lat=1.0)
    assert np.allclose(d, [-1.0, -0.5, 0.0, 2.0, 2.0, 0.0, -1.0, -1.0])
    slow = lateral_profile(np.array([0.5, 1.0, 3.0, 4.5]), 0.0, 4.0, d_lane=1.0, d_side=-0.5, v_lat=1.0)
    assert np.allclose(slow, [0.5, 1.0, 1.0, -0.5])


def test_scene_sweeps_sideways_in_turns():
    """The upper half of the view shifts sideways by focal * heading change when turning, and
    stays put on straight road."""
    import cv2

    d = render_drive(DriveConfig(seed=3, route="part1", minutes=0.5, width=320, height=180))
    labels, heading, focal = d.label_index, d.world.kin.heading, 0.6 * 320

    def shift(k: int) -> float:
        a = cv2.cvtColor(d.frame(k)[:70], cv2.COLOR_RGB2GRAY).astype(np.float64)
        b = cv2.cvtColor(d.frame(k + 2)[:70], cv2.COLOR_RGB2GRAY).astype(np.float64)
        return cv2.phaseCorrelate(a, b)[0][0]

    def shifts(code: str) -> tuple[np.ndarray, np.ndarray]:
        idx = np.flatnonzero(labels == CODES.index(code))
        ks = [int(k) for k in idx[4:-4:9] if labels[k + 2] == labels[k]]
        return (np.array([shift(k) for k in ks]),
                np.array([focal * (heading[k + 2] - heading[k]) for k in ks]))

    turn_measured, turn_expected = shifts(TR)
    straight_measured, _ = shifts("SR")
    assert np.median(np.abs(turn_expected)) > 3.0
    # The sweep goes the way the car turns; forward motion alone moves the view far less sideways.
    assert np.mean(np.sign(turn_measured) == np.sign(turn_expected)) >= 0.8
    assert np.median(np.abs(turn_measured)) > 2.0 * np.median(np.abs(straight_measured))


def test_config_errors_name_the_setting():
    with pytest.raises(SynthConfigError, match="route 'part3'"):
        DriveConfig(route="part3")
    with pytest.raises(SynthConfigError, match="width 641"):
        DriveConfig(width=641)
    with pytest.raises(SynthConfigError, match="minutes -1"):
        DriveConfig(minutes=-1)
    with pytest.raises(ValueError, match="fps 0"):
        DriveConfig(fps=0)


def test_written_files_agree(tmp_path):
    calls = []
    cfg = DriveConfig(seed=5, route="part2", minutes=0.2, **SMALL)
    paths = write_drive(cfg, tmp_path, "clip", progress=lambda *a: calls.append(a))
    n = cfg.n_frames
    assert calls[-1] == ("clip", n, n)
    assert {p.name for p in paths.values()} == {"clip.mp4", "clip.truth.csv", "clip.trajectory.csv", "clip.anchors.json"}
    with av.open(str(paths["video"])) as container:
        stream = container.streams.video[0]
        assert (stream.width, stream.height) == (128, 72)
        assert sum(1 for _ in container.decode(stream)) == n
    with open(paths["truth"]) as fh:
        truth = list(csv.DictReader(fh))
    assert list(truth[0]) == ["frame", "label", "x", "y", "heading_deg", "speed_mps"]
    assert [int(r["frame"]) for r in truth] == list(range(n))
    with open(paths["trajectory"]) as fh:
        traj = list(csv.DictReader(fh))
    assert [(r["x"], r["y"]) for r in traj] == [(r["x"], r["y"]) for r in truth]
    doc = json.loads(paths["anchors"].read_text())
    assert doc["format"] == "scenemark.anchors"
    assert doc["video"] == {"name": "clip.mp4", "frames": n, "fps": 15.0, "fingerprint": None}
    assert doc["typical_frames"] == {}
    assert [c["code"] for c in doc["categories"]] == list(CODES)
    labels = [r["label"] for r in truth]
    for a in doc["anchors"]:
        assert labels[a["frame"]] == a["label"]  # the driver marks a frame of the segment it names
    assert doc["anchors"][0]["frame"] == 0


def test_generate_demo_writes_both_parts(tmp_path):
    seen = set()
    out = generate_demo(tmp_path, seed=1, minutes=0.05, progress=lambda name, done, total: seen.add((name, total)))
    assert set(out) == {"part1", "part2"}
    assert seen == {("part1", 45), ("part2", 45)}
    for paths in out.values():
        assert all(p.exists() for p in paths.values())
        assert json.loads(paths["anchors"].read_text())["video"]["frames"] == 45
