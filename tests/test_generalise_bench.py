"""The generalisation yardstick (bench/generalise.py): its scores, exact on tiny inputs, and the
by-eye anchor files it trains and scores with."""

from __future__ import annotations

import importlib.util
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from annotator.core.categories import DEFAULT_CATEGORIES
from annotator.formats.scenemark import parse_anchor_json

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_generalise", ROOT / "bench" / "generalise.py")
generalise = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = generalise  # its dataclasses look their module up there
_spec.loader.exec_module(generalise)


def test_drive_scores_strict_balanced_recall_and_majority() -> None:
    truth = ["SR", "SR", "SR", "SR", "TR", "TR", "AT", "AT"]
    pred = ["SR", "SR", "SR", "TR", "TR", "SR", "SR", "SR"]
    s = generalise.drive_scores(pred, truth, majority="SR")
    assert s["strict"] == 0.5  # 4 of 8
    assert s["recall"] == {"SR": 0.75, "TR": 0.5, "AT": 0.0}
    assert s["balanced"] == round((0.75 + 0.5 + 0.0) / 3, 4)
    assert s["majority_baseline"] == 0.5
    assert s["truth_share"] == {"SR": 0.5, "TR": 0.25, "AT": 0.25}
    assert s["confusion"] == {"SR": {"SR": 3, "TR": 1, "AT": 0}, "TR": {"SR": 1, "TR": 1, "AT": 0},
                              "AT": {"SR": 2, "TR": 0, "AT": 0}}


def test_balanced_accuracy_averages_only_the_classes_the_truth_has() -> None:
    s = generalise.drive_scores(["SR", "AT", "SR"], ["SR", "SR", "SR"], majority="AT")
    assert s["recall"] == {"SR": round(2 / 3, 4)} and s["balanced"] == round(2 / 3, 4)
    assert s["majority_baseline"] == 0.0 and s["confusion"] == {"SR": {"SR": 2, "TR": 0, "AT": 1}}


def test_pooled_scores_count_every_frame_of_every_drive() -> None:
    pooled = generalise.pooled_scores([(["SR"], ["SR"]), (["SR", "SR", "SR"], ["AT", "AT", "SR"])], majority="SR")
    assert pooled["frames"] == 4 and pooled["strict"] == 0.5 and pooled["recall"] == {"SR": 1.0, "AT": 0.0}


def test_mismatched_lengths_are_refused() -> None:
    with pytest.raises(ValueError, match="2 predictions for 3 truth frames"):
        generalise.drive_scores(["SR", "SR"], ["SR", "SR", "SR"], majority="SR")


def test_segment_truth_follows_the_anchors() -> None:
    assert generalise.segment_truth([Anchor(1, "TR"), Anchor(3, "AT")], 5) == ["", "TR", "TR", "AT", "AT"]


@pytest.mark.parametrize("clip", generalise.REAL_TRAIN + generalise.REAL_NEW)
def test_by_eye_anchor_files_are_valid_scenemark_files(clip: str) -> None:
    anchors, n_frames = generalise.by_eye_anchors(clip)
    name = clip.split("/")[-1].removesuffix(".mp4")
    path = generalise.ANCHORS / f"{'udacity_' if clip.startswith('udacity/') else ''}{name}.anchors.json"
    parsed = parse_anchor_json(path.read_text(), source=str(path), n_frames=n_frames,
                               known_labels=[c.code for c in DEFAULT_CATEGORIES])
    assert parsed.anchors == anchors and anchors[0].frame == 0
    assert json.loads(path.read_text())["video"]["frames"] == n_frames


def test_held_out_clips_are_never_named() -> None:
    text = (ROOT / "bench" / "generalise.py").read_text()
    for clip in ("000540", "000550", "000556", "000597", "000617", "nuscenes_boston_b"):
        assert clip not in text.replace("000540-000617", "")


@pytest.mark.parametrize("name", [d[0] for d in (*generalise.METADRIVE_DRIVES, *generalise.METADRIVE_HELD_OUT, *generalise.METADRIVE_HELD_OUT_2)])
def test_the_metadrive_drives_are_committed_with_truth_and_anchors(name: str) -> None:
    video, truth, anchors = generalise.metadrive_drive_files(name)
    assert video.parent == generalise.DRIVES  # committed, so every session scores the same drives
    labels = generalise.read_truth_csv(truth)
    drive_anchors = generalise.read_drive_anchors(anchors)
    assert set(labels) <= set(generalise.CODES) and len(labels) == json.loads(anchors.read_text())["frames"]
    assert [a.frame for a in drive_anchors] == sorted(a.frame for a in drive_anchors)
    assert all(0 <= a.frame < len(labels) and a.label in generalise.CODES for a in drive_anchors)
    assert name in (generalise.DRIVES / "README.md").read_text()


def test_drive_anchors_read_both_the_recorders_pairs_and_scenemark_json(tmp_path) -> None:
    (tmp_path / "pairs.json").write_text(json.dumps({"anchors": [[0, "SR"], [12, "TR"]]}))
    (tmp_path / "scenemark.json").write_text(json.dumps({"anchors": [{"frame": 0, "label": "SR"}, {"frame": 12, "label": "TR"}]}))
    expected = [Anchor(0, "SR"), Anchor(12, "TR")]
    assert generalise.read_drive_anchors(tmp_path / "pairs.json") == expected
    assert generalise.read_drive_anchors(tmp_path / "scenemark.json") == expected


def test_alerting_ahead_and_its_causes_split_ahead_from_beside(tmp_path: Path) -> None:
    truth = tmp_path / "d_truth.csv"
    truth.write_text("frame,x,y,heading_deg,speed_kmh,front_m,nearest_m,label\n"
                     "0,0,0,0,36,8.00,8.00,AT\n"     # 10 m/s: 0.8 s of headway -> ahead
                     "1,0,0,0,36,5.50,5.50,AT\n"     # under 6 m -> ahead
                     "2,0,0,0,36,,3.50,AT\n"         # nothing ahead, a vehicle beside
                     "3,0,0,0,36,30.00,3.90,AT\n"    # far ahead, one beside
                     "4,0,0,0,0,7.00,7.00,SR\n")     # standing: the recorder floors speed at 0.5 m/s -> 14 s
    ahead = generalise.alerting_ahead(truth)
    assert ahead.tolist() == [True, True, False, False, False]
    labels = generalise.read_truth_csv(truth)
    assert generalise.alerting_causes(labels, ahead) == {"at_frames": 4, "ahead": 0.5, "beside": 0.5}
    assert generalise.alerting_causes(["SR"] * 5, ahead) is None
    plain = tmp_path / "plain_truth.csv"
    plain.write_text("frame,label\n0,AT\n")
    assert generalise.alerting_ahead(plain) is None and generalise.alerting_causes(["AT"], None) is None


def test_recorder_labels_follow_the_rule_and_the_ahead_rule_drops_beside(tmp_path: Path) -> None:
    # 12 frames at 10 fps, straight at 36 km/h: frames 0-5 a vehicle 8 m ahead (0.8 s of headway),
    # frames 6-11 nothing ahead but one 3 m beside.
    rows = [{"heading_deg": "0", "speed_kmh": "36", "front_m": "8.0" if k < 6 else "", "nearest_m": "8.0" if k < 6 else "3.0"}
            for k in range(12)]
    assert generalise.recorder_labels(rows) == ["AT"] * 12
    assert generalise.recorder_labels(rows, beside=False) == ["AT"] * 6 + ["SR"] * 6
    turning = [{**r, "heading_deg": str(2.0 * k)} for k, r in enumerate(rows)]  # 20 deg/s
    assert generalise.recorder_labels(turning) == ["TR"] * 12
    # the majority filter over 5 frames removes a one-frame flicker
    flicker = [dict(r, front_m="", nearest_m="9") if k != 6 else dict(r, front_m="3", nearest_m="3") for k, r in enumerate(rows)]
    assert generalise.recorder_labels(flicker) == ["SR"] * 12


def test_simulated_anchors_come_3_to_6_frames_after_each_change() -> None:
    labels = ["SR"] * 10 + ["TR"] * 10 + ["SR"] * 10
    anchors = generalise.simulated_anchors(labels, seed=0)
    assert [a.label for a in anchors] == ["SR", "TR", "SR"] and anchors[0].frame == 0
    assert 13 <= anchors[1].frame <= 16 and 23 <= anchors[2].frame <= 26
    assert generalise.simulated_anchors(labels, seed=0) == anchors  # seeded


@pytest.mark.parametrize("name", [d[0] for d in (*generalise.METADRIVE_DRIVES, *generalise.METADRIVE_HELD_OUT, *generalise.METADRIVE_HELD_OUT_2)])
def test_recorder_labels_reproduce_each_committed_drive(name: str) -> None:
    import csv

    _, truth, anchors = generalise.metadrive_drive_files(name)
    with open(truth, newline="") as f:
        rows = list(csv.DictReader(f))
    labels = generalise.recorder_labels(rows)
    committed = generalise.read_truth_csv(truth)
    differ = sum(a != b for a, b in zip(labels, committed))
    # the recorder breaks the filter's ties in Python's set order: 2 frames of md_s102, 4 of
    # md_s108, 2 of md_s112, 1 of md_s115, 2 of md_s116 and 4 of md_s117 differ
    assert differ == {"md_s102": 2, "md_s108": 4, "md_s112": 2, "md_s115": 1, "md_s116": 2, "md_s117": 4}.get(name, 0)
    if differ == 0:
        seed = json.loads(anchors.read_text())["seed"]
        assert generalise.simulated_anchors(labels, seed) == generalise.read_drive_anchors(anchors)
    # dropping a clause of the AT rule can only take frames out of AT
    assert generalise.recorder_labels(rows, beside=False).count("AT") <= labels.count("AT")


def test_relabelled_drive_takes_the_ahead_rules_truth_and_anchors(tmp_path: Path) -> None:
    truth = tmp_path / "d_truth.csv"
    truth.write_text("frame,x,y,heading_deg,speed_kmh,front_m,nearest_m,label\n" + "".join(
        f"{k},0,0,0,36,{'8.0' if k < 6 else ''},{'8.0' if k < 6 else '3.0'},AT\n" for k in range(12)))
    anchors = tmp_path / "d_anchors.json"
    anchors.write_text(json.dumps({"seed": 7, "anchors": [[0, "AT"]]}))
    drive = generalise.Drive("d", tmp_path / "d.mp4", generalise.read_truth_csv(truth), [Anchor(0, "AT")])
    assert generalise.relabelled(drive, truth, anchors, "recorder") is drive
    ahead = generalise.relabelled(drive, truth, anchors, "ahead")
    assert ahead.truth == ["AT"] * 6 + ["SR"] * 6
    assert ahead.anchors == generalise.simulated_anchors(ahead.truth, 7) and ahead.anchors[1].label == "SR"


def test_metadrive_drives_under_the_ahead_rule_leave_md_dev_out_and_keep_their_turns() -> None:
    recorder = {d.name: d for d in generalise.metadrive_drives(lambda _: None)}
    ahead = {d.name: d for d in generalise.metadrive_drives(lambda _: None, "ahead")}
    assert "md_dev" not in ahead and set(ahead) == {d[0] for d in generalise.METADRIVE_DRIVES}
    assert sum(d.truth.count("AT") for d in ahead.values()) == 1260  # of the recorder's 1974
    for name, drive in ahead.items():
        assert drive.path == recorder[name].path and len(drive.truth) == len(recorder[name].truth)
        assert drive.anchors[0].frame == 0 and {a.label for a in drive.anchors} <= set(generalise.CODES)


def test_ahead_recall_counts_only_the_at_frames_a_front_camera_sees() -> None:
    truth = ["AT", "AT", "AT", "SR"]
    ahead = np.array([True, True, False, True])
    assert generalise.ahead_recall(["AT", "SR", "AT", "AT"], truth, ahead) == 0.5
    assert generalise.ahead_recall(["AT"] * 4, truth, None) is None
    assert generalise.ahead_recall(["AT"] * 4, truth, np.zeros(4, bool)) is None


def test_split_training_drive_takes_the_named_drive_and_keeps_the_order() -> None:
    drives = [generalise.Drive(n, Path(n), [], []) for n in ("a", "b", "c")]
    assert [d.name for d in generalise.split_training_drive(drives, None)[1]] == ["b", "c"]
    train, new = generalise.split_training_drive(drives, "b")
    assert train.name == "b" and [d.name for d in new] == ["a", "c"]
    with pytest.raises(SystemExit, match="--train 'x': expected one of a, b, c"):
        generalise.split_training_drive(drives, "x")
    several, rest = generalise.split_training_drive(drives, "c,a")  # one run on several drives
    assert [d.name for d in several] == ["c", "a"] and [d.name for d in rest] == ["b"]
    with pytest.raises(SystemExit, match="--train 'x': expected one of a, b, c"):
        generalise.split_training_drive(drives, "a,x")


def test_training_sets_are_every_combination_or_the_same_fixed_sample() -> None:
    drives = list("abcde")
    assert generalise.training_sets(drives, 2) == list(itertools.combinations(drives, 2))
    sample = generalise.training_sets(drives, 3, sample=4)
    assert len(set(sample)) == 4 and set(sample) <= set(itertools.combinations(drives, 3))
    assert sample == sorted(sample) and generalise.training_sets(drives, 3, sample=4) == sample
    assert generalise.training_sets(drives, 3, sample=10) == list(itertools.combinations(drives, 3))
    for k, sample, message in ((5, None, "--train all:5: expected 1 to 4"), (2, 11, "--sample 11: expected 1 to 10"),
                               (2, 0, "--sample 0: expected 1 to 10")):
        with pytest.raises(SystemExit, match=message):
            generalise.training_sets(drives, k, sample)


def test_the_rotation_mean_averages_each_training_drives_pooled_scores() -> None:
    def group(strict: float, balanced: float, recall: dict) -> dict:
        pooled = {"strict": strict, "balanced": balanced, "majority_baseline": 0.5, "recall": recall}
        return {"presets": {"transfer": {"new_pooled": pooled, "new": {"d": pooled}}}}
    mean = generalise.rotation_mean([group(0.6, 0.5, {"SR": 0.8, "AT": 0.2}), group(0.9, 0.85, {"SR": 0.6, "TR": 1.0})],
                                    ["transfer"])
    assert mean == {"transfer": {"strict": 0.75, "balanced": 0.675, "majority_baseline": 0.5,
                                 "recall": {"SR": 0.7, "TR": 1.0, "AT": 0.2},
                                 "targets": {"drives": 2, "balanced_80": 1, "strict_90": 1, "both": 1}}}


def test_set_pairs_go_to_the_presets_whose_config_has_the_field_read_as_its_type() -> None:
    settings = generalise.preset_settings(["fast", "transfer"], ["motion_gate=2", "lr=0.001", "n_negatives=8"])
    assert settings == {"fast": {"lr": 0.001, "n_negatives": 8}, "transfer": {"motion_gate": 2.0}}
    with pytest.raises(SystemExit, match="no TrainConfig or TransferConfig field 'epochs'"):
        generalise.preset_settings(["fast"], ["epochs=3"])
    with pytest.raises(SystemExit, match="n_negatives expects an integer"):
        generalise.preset_settings(["fast"], ["n_negatives=many"])


def test_in_view_labels_drop_only_the_clause_outside_the_picture(tmp_path: Path) -> None:
    # frames 0-5 a vehicle 8 m ahead at 36 km/h (0.8 s of headway), 6-11 only one 3 m beside
    truth = tmp_path / "d_truth.csv"
    truth.write_text("frame,x,y,heading_deg,speed_kmh,front_m,nearest_m,label\n" + "".join(
        f"{k},0,0,0,36,{'8.0' if k < 6 else ''},{'8.0' if k < 6 else '3.0'},AT\n" for k in range(12)))
    labels = generalise.in_view_labels(truth)
    assert labels == ["AT"] * 6 + ["SR"] * 6
    scores = generalise.in_view_scores(labels, generalise.read_truth_csv(truth), "SR")
    assert scores == {"strict": 0.5, "balanced": 0.5, "recall": {"AT": 0.5}}
    assert generalise.in_view_scores(None, ["AT"], "SR") is None
    # a run right on frames 0-3 and 8-9, wrong on 4-5 (in view) and 6-7, 10-11 (out of view)
    pred = ["AT"] * 4 + ["SR"] * 4 + ["AT"] * 2 + ["SR"] * 2
    split = generalise.in_view_scores(labels, generalise.read_truth_csv(truth), "SR", pred)
    assert split == {"strict": 0.5, "balanced": 0.5, "recall": {"AT": 0.5}, "out_of_view_frames": 6,
                     "out_of_view_right": 2, "run_wrong_in_view": round(2 / 12, 4), "run_wrong_out_of_view": round(4 / 12, 4)}
    plain = tmp_path / "plain_truth.csv"
    plain.write_text("frame,label\n0,AT\n")
    assert generalise.in_view_labels(plain) is None


def test_the_in_view_labeller_of_the_committed_drives() -> None:
    # What a labeller right about everything in the camera's view scores under the recorder's rule
    # (method.md section 8): on these six of the ten drives it misses a MetaDrive target.
    drives = {d.name: d for d in generalise.metadrive_drives(lambda _: None)}
    got = {name: generalise.in_view_scores(d.in_view, d.truth, "SR") for name, d in drives.items()}
    short = {name: (s["strict"], s["balanced"]) for name, s in got.items()
             if s is not None and (s["strict"] < 0.9 or s["balanced"] < 0.8)}
    assert short == {"md_s102": (0.9603, 0.7397), "md_s105": (0.7869, 0.6868), "md_s106": (0.9, 0.7727),
                     "md_s107": (0.8908, 0.9179), "md_s109": (0.9444, 0.6667), "md_s110": (0.8825, 0.9371)}
    assert got["md_dev"] is None  # its CSV has no distances
    assert all(s["recall"]["SR"] == 1.0 for s in got.values() if s is not None)  # it only drops AT
    ahead = {d.name: d.truth for d in generalise.metadrive_drives(lambda _: None, "ahead")}
    assert all(drives[name].in_view == labels for name, labels in ahead.items())
    assert all(d.in_view is None for d in generalise.metadrive_drives(lambda _: None, "ahead"))


def test_a_drives_row_shows_its_in_view_labeller() -> None:
    scores = generalise.drive_scores(["SR", "AT"], ["SR", "AT"], "SR")
    scores["in_view_labeller"] = {"strict": 0.8825, "balanced": 0.9371, "recall": {}, "out_of_view_frames": 141,
                                  "out_of_view_right": 0, "run_wrong_in_view": 0.153, "run_wrong_out_of_view": 0.1175}
    result = {"steps": 0, "train_seconds": 1.0, "train_drive": scores, "new": {"md_s110": scores}, "new_pooled": scores}
    text = generalise.format_result("metadrive", "transfer", result)
    assert "in-view labeller  88.2 /  93.7, run wrong in / out of view 15.3 / 11.8 % (0 of 141 out of view right)" in text


@pytest.mark.parametrize("group", sorted(generalise.HELD_OUT_GROUPS))
def test_the_held_out_drives_are_apart_from_every_drive_that_trains(group: str) -> None:
    table = generalise.HELD_OUT_GROUPS[group]
    held = generalise.metadrive_drives(lambda _: None, table=table, with_dev=False)
    trains = generalise.metadrive_drives(lambda _: None)
    assert [d.name for d in held] == [d[0] for d in table]
    assert not {d.name for d in held} & {d.name for d in trains}
    others = [t for g, t in generalise.HELD_OUT_GROUPS.items() if g != group]
    assert not {d[2] for d in table} & {d[2] for t in (generalise.METADRIVE_DRIVES, *others) for d in t}  # seeds
    assert all(d.in_view is not None and d.at_ahead is not None for d in held)


def test_target_counts_count_each_target_and_both() -> None:
    drives = [{"strict": 0.92, "balanced": 0.85}, {"strict": 0.95, "balanced": 0.70},
              {"strict": 0.80, "balanced": 0.81}, {"strict": 0.90, "balanced": 0.80}]
    assert generalise.target_counts(drives) == {"drives": 4, "balanced_80": 3, "strict_90": 3, "both": 2}
