"""Does a run label drives it never saw? Train on one drive's anchors, label other drives, score.

Three groups of drives, each scored per preset and per new drive against its truth:

- ``metadrive``: drives of the MetaDrive simulator (different maps, seeds >= 100 and traffic
  densities; truth from the simulator's state, anchors from a simulated driver 0.3-0.6 s late,
  see ../shared/tools/metadrive/README.md). They are read from ``bench/out/metadrive/`` and
  rendered there first when missing and the simulator venv ``.mdvenv`` exists; without either
  the group is skipped with a message. The first drive of ``METADRIVE_DRIVES`` trains unless
  ``--train NAME`` names another, or ``--train A,B,C`` several (one transfer run on all their
  anchors, issue 17); the rest (and md_dev) are new.
- ``held-out``: four more MetaDrive drives (``METADRIVE_HELD_OUT``), kept out of every choice
  made on the ``metadrive`` drives: one transfer run trained on all of those labels only these.
  A setting chosen on the ``metadrive`` group is checked here once, and not chosen here.
- ``held-out-2``: three more (``METADRIVE_HELD_OUT_2``), recorded after the ``held-out`` four had
  been looked at for the lane-ahead option, so that its default is decided on drives no choice
  has seen; trained and labelled as ``held-out`` is.
- ``synth``: the project's synthetic demo drives (part I trains, part II is new; both are the
  same generated world, so this group says less than the others).
- ``real``: real dashcam clips from ../shared/data with anchors marked by eye
  (``bench/anchors/``, how they were marked in ``bench/anchors/MARKING.md``). The DAD clips
  000478, 000487 and 000493 (20 fps) are joined into one training video; DAD 000512 and 000528,
  nuScenes Boston A and the two Udacity clips are new. The reference of a new clip is its own
  by-eye anchor segments. DAD 000540-000617 and nuScenes Boston B are never used here.

Per new drive: strict accuracy, balanced accuracy (mean recall over the classes its truth has),
per-class recall, and the majority baseline (the training drive's most common anchor label on
every frame); beside them the training drive's own strict accuracy, the training seconds and the
step time. ``--online`` also labels each new drive as ``scenemark predict --online`` does, decoded
from its file one frame at a time, and scores those labels (and their agreement with the offline
ones) beside them. ``--json`` prints one JSON object; the table goes to stderr then.

``--at-rule ahead`` scores the MetaDrive group under a camera's share of the recorder's rule:
each committed drive's truth and simulated anchors are derived again from its truth CSV (the
recorder's own arithmetic, ``recorder_labels``) without the clause "any vehicle under 4 m", which
is mostly a car beside or behind the ego car; only "the vehicle ahead under 1 s of headway or 6 m"
makes a frame AT. md_dev is left out then (its CSV has no distances). The default, ``recorder``,
is the rule the drives were recorded with, and the one the issue's targets are set on. Under
it, each MetaDrive drive's row also gives the "in-view labeller": the recorder's labels without
that clause (``in_view_labels``), scored as a run's labels are. It is what a labeller right
about everything the camera shows, and calling AT for nothing else, would score on that drive.

    python bench/generalise.py [--presets fast,paper] [--groups metadrive,held-out,held-out-2,synth,real] [--steps N]
                               [--train md_s107 | md_s105,md_s106,md_s107 | all | all:3 [--sample S]]
                               [--set FIELD=VALUE ...]
                               [--keep DIR] [--online] [--at-rule recorder|ahead] [--rule RULE] [--json]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from annotator.core.anchors import Anchor, reference_labels
from annotator.core.machine import cpu_description, machine_line
from annotator.media.joined import write_manifest
from annotator.media.video import open_source
from annotator.method.confidence import calibration_error, error_auroc, errors_found
from annotator.method.labelling import smoothing_window
from annotator.method.online import label_stream, model_frames_of, stream_frames_of
from annotator.method.train import TrainConfig
from server.runs import pipeline
from server.runs.demo import prepare_demo
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import Store, open_store

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCENEMARK_SHARED_DATA", ROOT.parent / "shared" / "data"))
METADRIVE_TOOL = ROOT.parent / "shared" / "tools" / "metadrive" / "drive.py"
METADRIVE_VENV = ROOT / ".mdvenv" / "bin" / "python"
OUT = ROOT / "bench" / "out"
ANCHORS = ROOT / "bench" / "anchors"
DRIVES = ROOT / "bench" / "drives" / "metadrive"  # the recorded drives, committed (see its README)
CODES = ("SR", "TR", "AT")
SAMPLE_SEED = 0  # --sample's draw of training sets: fixed, so two rules or settings meet the same sets

# name, map, seed, traffic density, steps (10 fps): the first one trains.
# md_s105 trains: of these it has the most alerting traffic (155 of 657 frames; md_s103 has none).
METADRIVE_DRIVES = (
    ("md_s105", "XSCTSCX", 105, 0.6, 1200),
    ("md_s101", "SXSCTSXSC", 101, 0.4, 1200),
    ("md_s102", "SCXCTS", 102, 0.3, 1200),
    ("md_s104", "SOSCXS", 104, 0.3, 1200),
    ("md_s106", "XSOSXCT", 106, 0.6, 1200),
    ("md_s107", "SXOXSTX", 107, 0.6, 1200),
    # Recorded 2026-12-22 in denser traffic, for more alerting traffic to train and score on.
    ("md_s108", "SCSXSOS", 108, 0.8, 1200),
    ("md_s109", "CSXSTSC", 109, 0.7, 1200),
    ("md_s110", "SXCSOSTS", 110, 0.8, 1200),
    ("md_s111", "STSCXSC", 111, 0.7, 1200),
)
# Recorded 2026-12-23 and kept out of every choice made on the drives above: ``--groups held-out``
# trains one transfer run on all of those (and md_dev) and labels only these.
METADRIVE_HELD_OUT = (
    ("md_s112", "SCXSTCS", 112, 0.5, 1200),
    ("md_s113", "XSTSOCS", 113, 0.7, 1200),
    ("md_s114", "CSOSXTS", 114, 0.4, 1200),
    ("md_s115", "SXCSOSCS", 115, 0.8, 1200),
)
# Recorded 2026-12-24, after every choice above and after the held-out four had been looked at for
# the lane-ahead option (method.md 8): ``--groups held-out-2`` labels these as ``held-out`` does.
METADRIVE_HELD_OUT_2 = (
    ("md_s116", "SXSTCOS", 116, 0.6, 1200),
    ("md_s117", "CSCXSTS", 117, 0.7, 1200),
    ("md_s118", "STXSCSO", 118, 0.5, 1200),
)
HELD_OUT_GROUPS = {"held-out": METADRIVE_HELD_OUT, "held-out-2": METADRIVE_HELD_OUT_2}
REAL_TRAIN = ("dad/dad_000478.mp4", "dad/dad_000487.mp4", "dad/dad_000493.mp4")
REAL_NEW = ("dad/dad_000512.mp4", "dad/dad_000528.mp4", "nuscenes/nuscenes_boston_a", "udacity/solidWhiteRight.mp4",
            "udacity/test_video.mp4")


@dataclass(frozen=True)
class Drive:
    """A video with per-frame truth codes and (for a training drive) the driver's anchors."""

    name: str
    path: Path
    truth: list[str]
    anchors: list[Anchor]
    fps: float | None = None  # for image folders
    at_ahead: np.ndarray | None = None  # MetaDrive: frames whose AT cause a front camera sees (alerting_ahead)
    in_view: list[str] | None = None  # MetaDrive: the recorder's labels without what the camera cannot see (in_view_labels)


# ----------------------------------------------------------------------------- scores


def drive_scores(pred: list[str], truth: list[str], majority: str) -> dict:
    """Strict and balanced accuracy, per-class recall, the majority baseline and the confusion
    (true label -> predicted label -> frames) of one drive."""
    p, t = np.asarray(pred), np.asarray(truth)
    if p.shape != t.shape:
        raise ValueError(f"{len(pred)} predictions for {len(truth)} truth frames")
    recall = {c: round(float((p[t == c] == c).mean()), 4) for c in CODES if (t == c).any()}
    return {
        "frames": int(t.size),
        "strict": round(float((p == t).mean()), 4),
        "balanced": round(float(np.mean(list(recall.values()))), 4),
        "recall": recall,
        "majority_baseline": round(float((t == majority).mean()), 4),
        "truth_share": {c: round(float((t == c).mean()), 4) for c in CODES},
        "confusion": {c: {d: int(((t == c) & (p == d)).sum()) for d in CODES} for c in CODES if (t == c).any()},
    }


def ahead_recall(pred: list[str], truth: list[str], ahead: np.ndarray | None) -> float | None:
    """Recall of AT on the AT frames whose cause a front camera sees (``alerting_ahead``), or None."""
    if ahead is None:
        return None
    p, t = np.asarray(pred), np.asarray(truth)
    seen = (t == "AT") & np.asarray(ahead, bool)
    return round(float((p[seen] == "AT").mean()), 4) if seen.any() else None


def doubt_scores(confidence: np.ndarray | None, pred: list[str], truth: list[str]) -> dict | None:
    """How well the run's confidence finds its wrong frames on a drive (truth known): the share of
    the wrong frames among the 10/20/50 % least sure frames beside frame order, the AUROC, the
    mean confidence against the share right, and the calibration error; None without a confidence."""
    if confidence is None:
        return None
    wrong = np.asarray(pred) != np.asarray(truth)
    return {"found": errors_found(confidence, wrong), "auroc": _round(error_auroc(confidence, wrong)),
            "mean_confidence": round(float(confidence.mean()), 4), "share_right": round(float((~wrong).mean()), 4),
            "calibration_error": _round(calibration_error(confidence, ~wrong))}


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 4)


def target_counts(per_drive: list[dict]) -> dict:
    """How many new drives reach MetaDrive's targets (balanced >= 80 %, strict >= 90 %, both), of
    ``drive_scores`` results."""
    return {"drives": len(per_drive),
            "balanced_80": sum(s["balanced"] >= 0.8 for s in per_drive),
            "strict_90": sum(s["strict"] >= 0.9 for s in per_drive),
            "both": sum(s["balanced"] >= 0.8 and s["strict"] >= 0.9 for s in per_drive)}


def pooled_scores(per_drive: list[tuple[list[str], list[str]]], majority: str) -> dict:
    """The same scores over the frames of several drives together."""
    pred = [c for p, _ in per_drive for c in p]
    truth = [c for _, t in per_drive for c in t]
    return drive_scores(pred, truth, majority)


# ----------------------------------------------------------------------------- drives


def read_truth_csv(path: Path) -> list[str]:
    with open(path, newline="") as f:
        return [row["label"] for row in csv.DictReader(f)]


def alerting_ahead(path: Path) -> np.ndarray | None:
    """Per frame of a MetaDrive truth CSV: whether the vehicle ahead (within +-30 deg) is under 1 s
    of headway or 6 m, the part of the recorder's AT rule a front camera sees; None when the CSV
    has no distances. The rest of the rule (any vehicle under 4 m centre to centre) is a car in the
    next lane beside or behind, mostly outside a front camera's view."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "front_m" not in rows[0]:
        return None
    front = np.array([float(r["front_m"]) if r["front_m"] else np.inf for r in rows])
    speed = np.maximum(np.array([float(r["speed_kmh"]) for r in rows]) / 3.6, 0.5)  # the recorder's floor
    return (front / speed < 1.0) | (front < 6)


def alerting_causes(truth: list[str], ahead: np.ndarray | None) -> dict | None:
    """What made the AT frames alerting: the share with a vehicle close "ahead" (``alerting_ahead``)
    and the rest, "beside" (some vehicle under 4 m, or a frame the 0.5 s majority filter made AT)."""
    at = np.asarray(truth) == "AT"
    if ahead is None or not at.any():
        return None
    share = float(ahead[at].mean())
    return {"at_frames": int(at.sum()), "ahead": round(share, 4), "beside": round(1 - share, 4)}


AT_RULES = ("recorder", "ahead")


def in_view_labels(path: Path) -> list[str] | None:
    """Per frame of a MetaDrive truth CSV: the recorder's labels by its rule without the clause
    "any vehicle under 4 m" (``recorder_labels(beside=False)``); None when the CSV has no distances.

    A vehicle under 4 m whose centre is within the camera's +-30 deg is under 6 m ahead, which the
    other clause makes AT already; so what the dropped clause adds is a vehicle whose centre is
    out of the picture. These labels are what a labeller would say that is right about everything
    the camera shows and calls AT only for what it shows; scored against the full rule
    (``in_view_scores``) they say how far that much gets on a drive. It is no hard bound: a
    labeller can beat it by inferring cars out of the picture from what comes before and after,
    and can raise balanced accuracy (not strict) by guessing AT.
    """
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "front_m" not in rows[0] or "nearest_m" not in rows[0]:
        return None
    return recorder_labels(rows, beside=False)


def in_view_scores(in_view: list[str] | None, truth: list[str], majority: str, pred: list[str] | None = None) -> dict | None:
    """Strict and balanced accuracy and per-class recall of ``in_view`` labels (``in_view_labels``)
    against the drive's truth, or None without them. With a run's labels ``pred``, also where its
    wrong frames are: the shares of the drive's frames it gets wrong where the picture decides the
    label (``in_view`` equals the truth) and where it does not, and how many of the latter it
    gets right."""
    if in_view is None:
        return None
    s = drive_scores(in_view, truth, majority)
    out = {"strict": s["strict"], "balanced": s["balanced"], "recall": s["recall"]}
    if pred is not None:
        p, t, v = np.asarray(pred), np.asarray(truth), np.asarray(in_view)
        unseen, wrong = v != t, p != t
        out.update(out_of_view_frames=int(unseen.sum()), out_of_view_right=int((unseen & ~wrong).sum()),
                   run_wrong_in_view=round(float((wrong & ~unseen).mean()), 4),
                   run_wrong_out_of_view=round(float((wrong & unseen).mean()), 4))
    return out


def recorder_labels(rows: list[dict], fps: int = 10, beside: bool = True) -> list[str]:
    """Per-frame truth codes of a MetaDrive truth CSV's rows, by the recorder's rule
    (../shared/tools/metadrive/drive.py): TR where the heading turns faster than 8 deg/s over a
    centred 1 s; else AT where the vehicle ahead is under 1 s of headway or 6 m, or (``beside``)
    any vehicle is under 4 m; else SR; then a 0.5 s majority filter. A tie in the filter keeps the
    frame's own code where it is among the tied (the recorder's tie order follows Python's set
    order, so 2 of md_s102's 629 frames, 4 of md_s108's 973, 2 of md_s112's 735 and 1 of md_s115's
    1045 differ from their files; every other drive's are equal)."""
    n = len(rows)
    heading = np.unwrap(np.radians([float(r["heading_deg"]) for r in rows]))
    i = np.arange(n)
    a, b = np.maximum(0, i - fps // 2), np.minimum(n - 1, i + fps // 2)
    rate = np.abs(np.degrees(heading[b] - heading[a])) / np.maximum((b - a) / fps, 1e-6)
    speed = np.maximum(np.array([float(r["speed_kmh"]) for r in rows]) / 3.6, 0.5)
    front = np.array([float(r["front_m"]) if r["front_m"] else 1e9 for r in rows])
    near = np.array([float(r["nearest_m"]) if r["nearest_m"] else 1e9 for r in rows])
    at = (front / speed < 1.0) | (front < 6) | ((near < 4) if beside else False)
    raw = np.where(rate > 8, "TR", np.where(at, "AT", "SR"))
    out = []
    for k in range(n):
        window = list(raw[max(0, k - 2) : k + 3])
        counts = {c: window.count(c) for c in window}
        tied = [c for c, m in counts.items() if m == max(counts.values())]
        out.append(str(raw[k]) if raw[k] in tied else tied[0])
    return out


def simulated_anchors(labels: list[str], seed: int) -> list[Anchor]:
    """The recorder's simulated driver: an anchor at frame 0 and one 3-6 frames after each change
    of ``labels`` (seeded as the recorder seeds it, so the recorder's labels give its anchors)."""
    rng = np.random.default_rng(seed)
    anchors = [Anchor(0, labels[0])]
    for k in range(1, len(labels)):
        if labels[k] != labels[k - 1]:
            frame = min(len(labels) - 1, k + int(rng.integers(3, 7)))
            if frame > anchors[-1].frame:
                anchors.append(Anchor(frame, labels[k]))
    return anchors


def relabelled(drive: "Drive", truth_csv: Path, anchors_json: Path, rule: str) -> "Drive":
    """``drive`` with its truth and anchors derived again by ``rule`` (see AT_RULES)."""
    if rule == "recorder":
        return drive
    truth = in_view_labels(truth_csv)
    seed = int(json.loads(anchors_json.read_text())["seed"])
    return Drive(drive.name, drive.path, truth, simulated_anchors(truth, seed), at_ahead=drive.at_ahead)


def read_drive_anchors(path: Path) -> list[Anchor]:
    """Anchors of drive.py's ``[frame, label]`` pairs, or of a scenemark anchors JSON."""
    doc = json.loads(path.read_text())
    return [Anchor(int(a[0]), str(a[1])) if isinstance(a, list) else Anchor(int(a["frame"]), str(a["label"]))
            for a in doc["anchors"]]


def metadrive_drive_files(name: str) -> tuple[Path, Path, Path] | None:
    """A drive's video, truth and anchors: committed (bench/drives), else rendered (bench/out)."""
    for folder in (DRIVES, OUT / "metadrive"):
        files = tuple(folder / f"{name}{s}" for s in (".mp4", "_truth.csv", "_anchors.json"))
        if all(f.exists() for f in files):
            return files
    return None


def metadrive_drives(log, at_rule: str = "recorder", table: tuple = METADRIVE_DRIVES,
                     with_dev: bool = True) -> list[Drive] | None:
    """The MetaDrive drives of ``table`` (rendered into bench/out/metadrive when missing), then
    (``with_dev``) the shared development drive md_dev (when ../shared/data has it, and only under
    the recorder's rule: its CSV has no distances to derive another from)."""
    folder = OUT / "metadrive"
    drives = []
    for name, map_, seed, density, steps in table:
        if metadrive_drive_files(name) is None:
            if not (METADRIVE_VENV.exists() and METADRIVE_TOOL.exists()):
                log(f"metadrive: skipped: {name} is in neither {DRIVES} nor {folder} and there is no simulator venv at "
                    f"{METADRIVE_VENV} (set it up as ../shared/tools/metadrive/README.md says)")
                return None
            folder.mkdir(parents=True, exist_ok=True)
            log(f"metadrive: rendering {name} (map {map_}, seed {seed}, traffic {density}); 1-5 frames/s")
            env = {**os.environ, "MAP": map_, "SEED": str(seed), "TD": str(density)}
            done = subprocess.run([str(METADRIVE_VENV), str(METADRIVE_TOOL), str(steps), str(folder), name], env=env,
                                  capture_output=True, text=True)
            if f"{name} done" not in done.stdout:  # the simulator may abort at exit after writing (status 134)
                log(f"metadrive: {name} failed to render:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
                return None
        video, truth, anchors = metadrive_drive_files(name)
        drive = Drive(name, video, read_truth_csv(truth), read_drive_anchors(anchors), at_ahead=alerting_ahead(truth),
                      in_view=in_view_labels(truth))
        drives.append(relabelled(drive, truth, anchors, at_rule))
    shared = SHARED / "metadrive"
    if with_dev and at_rule == "recorder" and (shared / "md_dev.mp4").exists():
        drives.append(Drive("md_dev", shared / "md_dev.mp4", read_truth_csv(shared / "md_dev_truth.csv"),
                            read_drive_anchors(shared / "md_dev_anchors.json")))
    return drives


def split_training_drive(drives: list[Drive], name: str | None) -> tuple[Drive | list[Drive], list[Drive]]:
    """(the drive called ``name``, or the first one; the others in their order). ``name`` may list
    several drives, comma-separated: then a list of them trains (one transfer run on all)."""
    if name is None:
        return drives[0], drives[1:]
    names = [d.name for d in drives]
    wanted = [n for n in name.split(",") if n]
    for n in wanted:
        if n not in names:
            raise SystemExit(f"--train {n!r}: expected one of {', '.join(names)}")
    train = [drives[names.index(n)] for n in wanted]
    return (train[0] if len(train) == 1 else train), [d for d in drives if d.name not in wanted]


def synth_drives(store: Store, data: DataDir, minutes: float) -> tuple[Drive, list[Drive]]:
    """The demo drives: part I (its simulated driver's anchors) trains, part II is new."""
    part1, part2 = prepare_demo(store, data, minutes=minutes, seed=0)
    demo = data.demo
    return (Drive("synth_part1", Path(part1.video.path), read_truth_csv(demo / "part1.truth.csv"), store.anchors(part1.video.id)),
            [Drive("synth_part2", Path(part2.video.path), read_truth_csv(demo / "part2.truth.csv"), [])])


def by_eye_anchors(clip: str) -> tuple[list[Anchor], int]:
    """A clip's anchors marked by eye (bench/anchors/NAME.anchors.json) and its frame count."""
    name = clip.split("/")[-1].removesuffix(".mp4")
    if clip.startswith("udacity/"):
        name = f"udacity_{name}"
    doc = json.loads((ANCHORS / f"{name}.anchors.json").read_text())
    return [Anchor(a["frame"], a["label"]) for a in doc["anchors"]], int(doc["video"]["frames"])


def segment_truth(anchors: list[Anchor], n_frames: int) -> list[str]:
    index = reference_labels(anchors, n_frames, list(CODES))
    return [CODES[i] if i >= 0 else "" for i in index]


def real_drives(work: Path, log) -> tuple[Drive, list[Drive]] | None:
    """The by-eye real clips: the DAD training clips joined into one video, and the new clips."""
    if not SHARED.exists():
        log(f"real: skipped: {SHARED} is absent")
        return None
    anchors, truth, offset = [], [], 0
    for clip in REAL_TRAIN:
        clip_anchors, n = by_eye_anchors(clip)
        anchors += [Anchor(a.frame + offset, a.label) for a in clip_anchors]
        truth += segment_truth(clip_anchors, n)
        offset += n
    manifest = write_manifest(work / "dad_train.join.json", [SHARED / c for c in REAL_TRAIN])
    train = Drive("dad_478_487_493", manifest, truth, anchors)
    new = []
    for clip in REAL_NEW:
        clip_anchors, n = by_eye_anchors(clip)
        fps = 2.0 if clip.startswith("nuscenes/") else None
        new.append(Drive(clip.split("/")[-1].removesuffix(".mp4"), SHARED / clip, segment_truth(clip_anchors, n), [], fps))
    return train, new


# ----------------------------------------------------------------------------- one group


def preset_settings(presets: list[str], pairs: list[str]) -> dict[str, dict]:
    """``--set FIELD=VALUE`` pairs -> each preset's overrides (pipeline.parse_settings), a preset
    taking the pairs whose field its config has; a field no preset's config has is refused."""
    names = {p: {f.name for f in fields(pipeline.config_class_for(p))} for p in pipeline.PRESETS}
    for pair in pairs:
        field = pair.partition("=")[0]
        if not any(field in n for n in names.values()):
            raise SystemExit(f"--set {pair!r}: no TrainConfig or TransferConfig field {field!r}")
    try:
        return {p: pipeline.parse_settings(p, [x for x in pairs if x.partition("=")[0] in names[p]]) for p in presets}
    except pipeline.PipelineError as exc:
        raise SystemExit(str(exc)) from None


def online_labels(store: Store, data: DataDir, run_id: int, drive: Drive) -> tuple[list[str], dict]:
    """A drive's labels as ``scenemark predict --online`` gives them: decoded from its file one
    frame at a time and labelled as a stream (pipeline.online_labeler). Also the stream's
    frames/s and how many frames late its labels came."""
    labeler, codes, smooth_seconds = pipeline.online_labeler(store, data, run_id)
    frames = (stream_frames_of if labeler.needs_motion else model_frames_of)(str(drive.path), fps=drive.fps)
    fps = drive.fps or open_source(str(drive.path)).fps
    stream = labeler.stream(fps, smoothing_window(smooth_seconds, fps))
    t = time.perf_counter()
    results = list(label_stream(stream, frames))
    seconds = time.perf_counter() - t
    latency = getattr(stream, "latency_frames", smoothing_window(smooth_seconds, fps) // 2)
    return [codes[r.label] for r in results], {"frames_per_second": round(len(results) / seconds, 1),
                                               "latency_seconds": round(latency / fps, 2)}


def run_group(store: Store, data: DataDir, name: str, train: Drive | list[Drive], new: list[Drive], presets: list[str],
              steps: int | None, overrides: dict, log, online: bool = False, rule: str | None = None) -> dict:
    """Train each preset on ``train``'s anchors, label every new drive, score them all; with
    ``online`` also label each new drive as a stream from its file and score that too. A list of
    training drives trains one run on all of them (the transfer preset; the others are skipped)."""
    trains = train if isinstance(train, list) else [train]
    videos = {}
    for drive in [*trains, *new]:
        video = ingest(store, data, drive.path, fps=drive.fps).video
        if len(drive.truth) != video.frame_count:
            raise SystemExit(f"{drive.name}: truth has {len(drive.truth)} frames, the video {video.frame_count}")
        videos[drive.name] = video
    train_videos = [videos[d.name] for d in trains]
    video = train_videos[0]
    segments = []
    for drive, v in zip(trains, train_videos):
        if drive.anchors and store.anchors(v.id) != sorted(drive.anchors):  # the drive's anchors are the bench's
            store.replace_anchors(v.id, drive.anchors, None, "bench")
        segments += segment_truth(store.anchors(v.id), v.frame_count)
    anchors = [a for v in train_videos for a in store.anchors(v.id)]
    majority = max(CODES, key=lambda c: segments.count(c))
    train_name = "+".join(d.name for d in trains)
    out = {"train_drive": train_name, "train_anchors": len(anchors), "new_drives": [d.name for d in new],
           "majority_label": majority, "presets": {}}
    causes = {d.name: c for d in [*trains, *new] if (c := alerting_causes(d.truth, d.at_ahead))}
    if causes:
        out["alerting_causes"] = causes
        log(f"{name}: AT frames caused by a vehicle ahead / only one beside: " + ", ".join(
            f"{n} {c['at_frames']} AT, {100 * c['ahead']:.0f} / {100 * c['beside']:.0f} %" for n, c in causes.items()))
    for preset in presets:
        if len(trains) > 1 and preset != pipeline.TRANSFER_PRESET:
            log(f"{name} · {preset}: skipped: this bench trains only the {pipeline.TRANSFER_PRESET} preset on several drives")
            continue
        t0 = time.perf_counter()
        cls = pipeline.config_class_for(preset)
        config = pipeline.train_config_for(preset, video.fps, steps=steps if cls is TrainConfig else None,
                                           **overrides.get(preset, {}))
        run = pipeline.create_training_run(store, train_videos if len(trains) > 1 else video, preset, config,
                                           pipeline.profile_config_for(preset, rule=rule))
        outcome = pipeline.execute_run(store, data, run.id)
        seconds = outcome.run.metrics["train_seconds"]
        n_steps = getattr(config, "steps", 0)  # a transfer run trains no network
        own = [c for v in train_videos for c in store.predictions(run.id, v.id).labels]
        result = {"run": run.id, "steps": n_steps, "train_seconds": round(seconds, 1),
                  "step_seconds": round(seconds / n_steps, 3) if n_steps else None,
                  "train_drive": drive_scores(own, [c for d in trains for c in d.truth], majority),
                  "new": {}}
        pooled, ahead_masks, confidences, pooled_online, in_views = [], [], [], [], []
        for drive in new:
            pipeline.predict_video(store, data, run.id, videos[drive.name].id)
            stored = store.predictions(run.id, videos[drive.name].id)
            pred = list(stored.labels)
            keep = [i for i, t in enumerate(drive.truth) if t]  # frames before a first by-eye anchor have no truth
            pred, truth = [pred[i] for i in keep], [drive.truth[i] for i in keep]
            confidence = None if stored.confidence is None else stored.confidence[keep]
            result["new"][drive.name] = drive_scores(pred, truth, majority)
            result["new"][drive.name]["doubt"] = doubt_scores(confidence, pred, truth)
            confidences.append(confidence)
            ahead = None if drive.at_ahead is None else drive.at_ahead[keep]
            result["new"][drive.name]["recall_at_ahead"] = ahead_recall(pred, truth, ahead)
            in_view = None if drive.in_view is None else [drive.in_view[i] for i in keep]
            result["new"][drive.name]["in_view_labeller"] = in_view_scores(in_view, truth, majority, pred)
            in_views.append(in_view)
            pooled.append((pred, truth))
            if online:
                live, speed = online_labels(store, data, run.id, drive)
                live = [live[i] for i in keep]
                scores = drive_scores(live, truth, majority)
                scores.update(speed, agreement_with_offline=round(float(np.mean(np.asarray(live) == np.asarray(pred))), 4))
                result["new"][drive.name]["online"] = scores
                pooled_online.append((live, truth))
            ahead_masks.append(np.zeros(len(keep), bool) if ahead is None else ahead)
        result["new_pooled"] = pooled_scores(pooled, majority)
        result["targets"] = target_counts(list(result["new"].values()))
        result["new_pooled"]["doubt"] = None if any(c is None for c in confidences) else doubt_scores(
            np.concatenate(confidences), [c for p, _ in pooled for c in p], [c for _, t in pooled for c in t])
        result["new_pooled"]["in_view_labeller"] = None if any(v is None for v in in_views) else in_view_scores(
            [c for v in in_views for c in v], [c for _, t in pooled for c in t], majority, [c for p, _ in pooled for c in p])
        has_causes = any(d.at_ahead is not None for d in new)
        result["new_pooled"]["recall_at_ahead"] = ahead_recall(
            [c for p, _ in pooled for c in p], [c for _, t in pooled for c in t],
            np.concatenate(ahead_masks) if has_causes else None)
        if online:
            result["new_pooled"]["online"] = pooled_scores(pooled_online, majority)
            result["new_pooled"]["online"]["agreement_with_offline"] = round(float(np.mean(
                [a == b for (p, _), (q, _) in zip(pooled, pooled_online) for a, b in zip(p, q)])), 4)
        result["seconds"] = round(time.perf_counter() - t0, 1)
        out["presets"][preset] = result
        log(format_result(name, preset, result))
    return out


def rotation_mean(groups: list[dict], presets: list[str]) -> dict:
    """Per preset, the mean over ``run_group`` results of their pooled new-drive strict, balanced,
    majority baseline and per-class recall (a class no new drive of a group has is left out there)."""
    mean = {}
    for preset in presets:
        pooled = [g["presets"][preset]["new_pooled"] for g in groups]
        mean[preset] = {key: round(float(np.mean([p[key] for p in pooled])), 4) for key in ("strict", "balanced", "majority_baseline")}
        mean[preset]["recall"] = {c: round(float(np.mean([p["recall"][c] for p in pooled if c in p["recall"]])), 4)
                                  for c in CODES if any(c in p["recall"] for p in pooled)}
        mean[preset]["targets"] = target_counts([s for g in groups for s in g["presets"][preset]["new"].values()])
        doubts = [p["doubt"] for p in pooled if p.get("doubt")]
        if doubts:
            mean[preset]["doubt"] = {
                "auroc": round(float(np.mean([d["auroc"] for d in doubts if d["auroc"] is not None])), 4),
                "found_at_0.2": round(float(np.mean([d["found"]["0.2"]["doubt"] for d in doubts])), 4),
                "frame_order_at_0.2": round(float(np.mean([d["found"]["0.2"]["frame_order"] for d in doubts])), 4),
                "calibration_error": round(float(np.mean([d["calibration_error"] for d in doubts])), 4)}
    return mean


def training_sets(drives: list, k: int, sample: int | None = None) -> list[tuple]:
    """Every combination of ``k`` of ``drives`` in order, or ``sample`` of them drawn with
    SAMPLE_SEED (kept in combination order): the same sets whatever else a run changes."""
    if not 1 <= k < len(drives):
        raise SystemExit(f"--train all:{k}: expected 1 to {len(drives) - 1} training drives of {len(drives)}")
    combos = list(itertools.combinations(drives, k))
    if sample is None:
        return combos
    if not 1 <= sample <= len(combos):
        raise SystemExit(f"--sample {sample}: expected 1 to {len(combos)}, the sets of {k} of {len(drives)} drives")
    return [combos[i] for i in sorted(random.Random(SAMPLE_SEED).sample(range(len(combos)), sample))]


def rotation(store: Store, data: DataDir, drives: list[Drive], presets: list[str], steps: int | None, overrides: dict,
             log, online: bool = False, k: int = 1, rule: str | None = None, sample: int | None = None) -> dict:
    """Each drive trains in turn and labels all the others (``metadrive:NAME`` groups), then
    ``metadrive:mean``: per preset, the mean over training drives of the pooled new-drive scores.
    Says more than one training drive does: which drive trains moves the figures by 10 points.
    ``k`` > 1: every combination of ``k`` drives trains one run in turn (the transfer preset),
    labelling the drives outside it (``metadrive:A+B+C`` groups). ``sample``: only that many of
    the combinations, drawn with a fixed seed, so every rule and setting gets the same ones."""
    groups = {}
    for combo in training_sets(drives, k, sample):
        names = ",".join(d.name for d in combo)
        label = f"metadrive:{'+'.join(d.name for d in combo)}"
        groups[label] = run_group(store, data, label, *split_training_drive(drives, names), presets, steps, overrides, log,
                                  online, rule)
    ran = [p for p in presets if all(p in g["presets"] for g in groups.values())]
    mean = rotation_mean(list(groups.values()), ran)
    for preset, m in mean.items():
        log(f"metadrive, every {k} of {len(drives)} drives training in turn ({len(groups)} runs) · {preset}: mean of the "
            f"pooled new drives: strict "
            f"{100 * m['strict']:5.1f}  balanced {100 * m['balanced']:5.1f}  majority {100 * m['majority_baseline']:5.1f}  "
            "recall " + " ".join(f"{c} {100 * v:5.1f}" for c, v in m["recall"].items())
            + f" · of {m['targets']['drives']} new drives balanced >= 80 % on {m['targets']['balanced_80']}, strict >= 90 % "
              f"on {m['targets']['strict_90']}, both on {m['targets']['both']}"
            + ("" if "doubt" not in m else f" · doubt AUROC {m['doubt']['auroc']:.2f}, least sure 20 % hold "
               f"{100 * m['doubt']['found_at_0.2']:.0f} % of errors (frame order {100 * m['doubt']['frame_order_at_0.2']:.0f} %)"))
    groups["metadrive:mean"] = {"training_drives": [d.name for d in drives], "drives_per_run": k, "runs": len(groups),
                                "sampled": sample is not None, "presets": mean}
    return groups


def online_row(s: dict) -> str:
    """The line under a drive's row: its labels when labelled as a stream."""
    rec = " ".join(f"{c} {100 * v:5.1f}" for c, v in s["recall"].items())
    speed = f" · {s['frames_per_second']} frames/s, {s['latency_seconds']} s late" if "frames_per_second" in s else ""
    return (f"    online, as a stream    strict {100 * s['strict']:5.1f}  balanced {100 * s['balanced']:5.1f}  "
            f"same as offline {100 * s['agreement_with_offline']:5.1f} %  recall {rec}{speed}")


def format_result(group: str, preset: str, r: dict) -> str:
    def row(name: str, s: dict) -> str:
        rec = " ".join(f"{c} {100 * v:5.1f}" for c, v in s["recall"].items())
        if s.get("recall_at_ahead") is not None:
            rec += f" (AT ahead {100 * s['recall_at_ahead']:5.1f})"
        if (d := s.get("doubt")) and d["auroc"] is not None:
            found = d["found"]["0.2"]
            rec += (f" · doubt AUROC {d['auroc']:.2f}, least sure 20 % hold {100 * found['doubt']:.0f} % of errors "
                    f"(frame order {100 * found['frame_order']:.0f} %), sure {100 * d['mean_confidence']:.0f} % / "
                    f"right {100 * d['share_right']:.0f} %")
        if v := s.get("in_view_labeller"):
            rec += f" · in-view labeller {100 * v['strict']:5.1f} / {100 * v['balanced']:5.1f}"
            if "run_wrong_in_view" in v:
                rec += (f", run wrong in / out of view {100 * v['run_wrong_in_view']:4.1f} / "
                        f"{100 * v['run_wrong_out_of_view']:4.1f} % ({v['out_of_view_right']} of {v['out_of_view_frames']} "
                        "out of view right)")
        return (f"  {name:<22} strict {100 * s['strict']:5.1f}  balanced {100 * s['balanced']:5.1f}  "
                f"majority {100 * s['majority_baseline']:5.1f}  recall {rec}")
    work = f"{r['steps']} steps, {r['train_seconds']} s training ({r['step_seconds']} s a step)" if r["steps"] else \
        f"no network trained, {r['train_seconds']} s for features and fit"
    lines = [f"{group} · {preset}: {work}",
             row(f"(train) {r['train_drive']['frames']} f", r["train_drive"])]
    for name, s in r["new"].items():
        lines.append(row(name, s))
        if "online" in s:
            lines.append(online_row(s["online"]))
    lines.append(row("all new drives", r["new_pooled"]))
    if t := r.get("targets"):
        lines.append(f"  of {t['drives']} new drives: balanced >= 80 % on {t['balanced_80']}, strict >= 90 % on "
                     f"{t['strict_90']}, both on {t['both']}")
    if "online" in r["new_pooled"]:
        lines.append(online_row(r["new_pooled"]["online"]))
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default=",".join(pipeline.PRESETS))
    ap.add_argument("--groups", default="metadrive,synth,real")
    ap.add_argument("--steps", type=int, help="override every preset's training steps")
    ap.add_argument("--minutes", type=float, default=3.0, help="length of the synthetic drives")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TrainConfig or TransferConfig field (each preset takes the fields it has)")
    ap.add_argument("--train", help="the MetaDrive drive that trains (default: the first of METADRIVE_DRIVES), several "
                                    "comma-separated (one transfer run on all of them), 'all': each drive in turn, "
                                    "with the mean over them, or 'all:K': every K drives in turn (transfer)")
    ap.add_argument("--sample", type=int, metavar="S",
                    help="with --train all:K, only S of the sets of K drives, drawn with a fixed seed (the same S "
                         "sets for every rule and --set)")
    ap.add_argument("--keep", help="data folder to use and keep (caches are reused: each video is decoded once)")
    ap.add_argument("--online", action="store_true",
                    help="also label each new drive as a stream from its file (scenemark predict --online) and score that")
    ap.add_argument("--at-rule", choices=AT_RULES, default="recorder",
                    help="MetaDrive truth and anchors: the recorder's rule (default), or 'ahead': AT only for the "
                         "vehicle ahead, without 'any vehicle under 4 m' (derived again from each drive's truth CSV)")
    ap.add_argument("--rule", choices=pipeline.RULES,
                    help="every preset's labelling rule (default: each preset's own; 'calibrated': docs/method.md section 8)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    presets = [p for p in args.presets.split(",") if p]
    for p in presets:
        if p not in pipeline.PRESETS:
            raise SystemExit(f"--presets: {p!r}: expected some of {', '.join(pipeline.PRESETS)}")
    overrides = preset_settings(presets, args.set)
    if args.sample is not None and not (args.train or "").startswith("all:"):
        raise SystemExit(f"--sample {args.sample}: expected with --train all:K (it draws sets of K drives)")
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="scenemark-generalise-")
    work = Path(args.keep or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    data = DataDir(work / "scenemark.db")
    report = {"cpu": cpu_description(), "load_average_start": [round(x, 2) for x in os.getloadavg()],
              "at_rule": args.at_rule, "groups": {}}
    log(machine_line(report["cpu"]))
    with open_store(data.db) as store:
        for group in args.groups.split(","):
            if group == "metadrive":
                drives = metadrive_drives(log, args.at_rule)
                if drives is None:
                    report["groups"][group] = {"skipped": True}
                    continue
                if args.at_rule != "recorder":
                    log(f"metadrive: truth and anchors under the '{args.at_rule}' AT rule, not the recorder's "
                        "(the issue's targets are set on the recorder's)")
                if args.train is not None and (args.train == "all" or args.train.startswith("all:")):
                    k = int(args.train.partition(":")[2] or 1)
                    report["groups"].update(rotation(store, data, drives, presets, args.steps, overrides, log, args.online, k,
                                                     args.rule, args.sample))
                    continue
                train, new = split_training_drive(drives, args.train)
            elif group in HELD_OUT_GROUPS:
                drives = metadrive_drives(log, args.at_rule)
                held = None if drives is None else metadrive_drives(log, args.at_rule, HELD_OUT_GROUPS[group], with_dev=False)
                if held is None:
                    report["groups"][group] = {"skipped": True}
                    continue
                train, new = drives, held
            elif group == "synth":
                train, new = synth_drives(store, data, args.minutes)
            elif group == "real":
                found = real_drives(work, log)
                if found is None:
                    report["groups"][group] = {"skipped": True}
                    continue
                train, new = found
            else:
                raise SystemExit(f"--groups: {group!r}: expected some of metadrive, held-out, held-out-2, synth, real")
            report["groups"][group] = run_group(store, data, group, train, new, presets, args.steps, overrides, log, args.online,
                                                args.rule)
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
