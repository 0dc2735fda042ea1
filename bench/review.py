"""Does the doubt-ranked review queue find the model's mistakes first?

A transfer run is trained on one drive's anchors (MetaDrive md_s105; the synthetic demo's part I)
and labels drives it never saw (the other MetaDrive drives; part II). On each new drive the
reference is that drive's own anchors (the simulated driver's, as a driver who marked it would
have them) and the truth is the simulator's per-frame label. A simulated reviewer walks the
queue (``annotator.method.review_queue``: mismatch spans, then unsure spans, likeliest wrong
first); beside it, a reviewer who watches the drive from its first frame (frame order), and one who
walks today's mismatch spans in frame order (the M key). Reported is the share of the truly wrong
frames (prediction ≠ truth) seen after looking at 10, 20 and 50 % of the frames, pooled over the
new drives. Target (issue 16): the queue finds at least twice what frame order finds at 20 %.

Suggested anchors (``annotator.method.suggestions``): on each training drive, every anchor but the
first is removed in turn, a transfer run is fitted on the rest (features cached: seconds), and its
"add" suggestions (a predicted change with no anchor within ±0.5 s, shorter segments merged, and
the jumps in its embeddings; each of VARIANTS) are scored against the truth: recall, whether one lies within ±0.5 s of the true change the
removed anchor marked; precision, the share of suggestions within ±0.5 s of any true change.
Target (issue 16): recall ≥ 70 % at precision ≥ 50 % on the synthetic drives.

    python bench/review.py [--groups metadrive,synth] [--keep DIR] [--json]

``--keep`` reuses a data folder (as bench/generalise.py's: each video decoded once).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_generalise", ROOT / "bench" / "generalise.py")
generalise = importlib.util.module_from_spec(_spec)
sys.modules["bench_generalise"] = generalise  # its dataclasses look their module up
_spec.loader.exec_module(generalise)

from annotator.core.anchors import reference_labels
from annotator.core.machine import cpu_description, machine_line
from annotator.method.review_queue import QueuedSpan, frame_order, review_queue, wrong_frames_found
from server.runs import pipeline
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import open_store

SHARES = (0.1, 0.2, 0.5)
TARGET_RATIO_AT_20 = 2.0


def walk(store, data, train, new: list, log) -> dict:
    """Train on ``train``, label each new drive, walk its queue both ways; pooled and per drive."""
    codes = list(generalise.CODES)
    video = ingest(store, data, train.path, fps=train.fps).video
    if not store.anchors(video.id):
        store.replace_anchors(video.id, train.anchors, None, "bench")
    config = pipeline.train_config_for("transfer", video.fps)
    run = pipeline.create_training_run(store, video, "transfer", config, pipeline.profile_config_for("transfer"))
    pipeline.execute_run(store, data, run.id)
    ways = ("doubt", "frame_order", "mismatches_in_frame_order")
    per_drive, totals = {}, {**{w: np.zeros(len(SHARES)) for w in ways}, "wrong": 0}
    for drive in new:
        v = ingest(store, data, drive.path, fps=drive.fps).video
        pipeline.predict_video(store, data, run.id, v.id)
        pred = store.predictions(run.id, v.id)
        truth = np.array([codes.index(t) if t else -1 for t in drive.truth])
        ref = reference_labels(drive.anchors, v.frame_count, codes)
        wrong = (truth >= 0) & (pred.label_index != truth)
        queue = review_queue(pred.label_index, ref, pred.confidence)
        walks = {"doubt": queue, "frame_order": [QueuedSpan(0, v.frame_count - 1, "drive", 0.0)],
                 "mismatches_in_frame_order": frame_order([q for q in queue if q.kind == "mismatch"])}
        found = {w: wrong_frames_found(walks[w], wrong, SHARES) for w in ways}
        n_wrong = int(wrong.sum())
        per_drive[drive.name] = {"frames": int(v.frame_count), "wrong_frames": n_wrong, "queued_spans": len(queue),
                                 "queued_frames": int(sum(q.frames for q in queue)), **found}
        totals["wrong"] += n_wrong
        for w in ways:
            for i, s in enumerate(SHARES):
                totals[w][i] += (found[w][str(s)] or 0) * n_wrong
        log(f"  {drive.name:<14} {n_wrong:5d} wrong of {v.frame_count} frames, {len(queue)} spans queued "
            f"({per_drive[drive.name]['queued_frames']} frames): at 20 %: queue {100 * (found['doubt']['0.2'] or 0):5.1f}, "
            f"frame order {100 * (found['frame_order']['0.2'] or 0):5.1f}, "
            f"mismatches in frame order {100 * (found['mismatches_in_frame_order']['0.2'] or 0):5.1f}")
    pooled = {way: {str(s): round(float(totals[way][i] / max(totals["wrong"], 1)), 4) for i, s in enumerate(SHARES)}
              for way in ways}
    ratio = pooled["doubt"]["0.2"] / pooled["frame_order"]["0.2"] if pooled["frame_order"]["0.2"] else None
    return {"train_drive": train.name, "run": run.id, "new": per_drive, "pooled": pooled,
            "ratio_at_0.2": None if ratio is None else round(ratio, 2)}


SUGGEST_WINDOW_S = 0.5


# (name, shortest predicted segment s, jump window s or None, jump quantile, scores in the jump): the
# default (annotator.method.suggestions) and the settings measured beside it (docs/method.md §9).
VARIANTS = (
    ("labels, 0.5 s segments", 0.5, None, None, False),
    ("labels, 3 s segments", 3.0, None, None, False),
    ("default: labels 3 s + embedding and score jumps 0.5 s, q 0.15", 3.0, 0.5, 0.15, True),
    ("labels 3 s + embedding and score jumps 0.5 s, q 0.25", 3.0, 0.5, 0.25, True),
    ("labels 3 s + embedding and score jumps 0.4 s, q 0.25", 3.0, 0.4, 0.25, True),
    ("labels 3 s + embedding jumps 0.75 s, q 0.4", 3.0, 0.75, 0.4, False),
)
DEFAULT_VARIANT = VARIANTS[2][0]


def suggestion_scores(store, data, drive, log) -> dict:
    """Leave each anchor of ``drive`` out in turn (but the first), refit, score the suggestions of
    each of VARIANTS (from the run's labels alone, and with the jumps in its embeddings)."""
    from annotator.method.suggestions import matches_within, suggest_anchors

    codes = list(generalise.CODES)
    video = ingest(store, data, drive.path, fps=drive.fps).video
    truth = np.array([codes.index(t) for t in drive.truth])
    true_changes = (np.flatnonzero(np.diff(truth)) + 1).tolist()
    window = int(round(SUGGEST_WINDOW_S * video.fps))
    anchors = sorted(drive.anchors, key=lambda a: a.frame)
    tally = {name: [0, 0, 0] for name, *_ in VARIANTS}  # found, suggested, right
    for k in range(1, len(anchors)):
        kept = anchors[:k] + anchors[k + 1:]
        store.replace_anchors(video.id, kept, None, "bench")
        config = pipeline.train_config_for("transfer", video.fps)
        run = pipeline.create_training_run(store, video, "transfer", config, pipeline.profile_config_for("transfer"))
        pipeline.execute_run(store, data, run.id)
        stored = store.predictions(run.id, video.id)
        z = np.load(pipeline.embeddings_path(data, run.id, video.id))
        # The true change the removed (late) anchor marked: the last one at or before it, else the next.
        before = [c for c in true_changes if c <= anchors[k].frame]
        target = before[-1] if before else min(true_changes, key=lambda c: abs(c - anchors[k].frame))
        for name, min_s, jump_s, quantile, with_scores in VARIANTS:
            extra = {} if jump_s is None else {"z": z, "jump_window": int(round(jump_s * video.fps)),
                                               "jump_quantile": quantile, "divergences": stored.divergences,
                                               "jump_scores": with_scores}
            adds = [s.frame for s in suggest_anchors(stored.label_index, kept, codes, window=window,
                                                     min_frames=int(round(min_s * video.fps)), **extra) if s.kind == "add"]
            t = tally[name]
            t[0] += matches_within([target], adds, window)[0]
            t[1] += len(adds)
            t[2] += sum(matches_within(adds, true_changes, window))
    store.replace_anchors(video.id, anchors, None, "bench")
    removed = max(len(anchors) - 1, 1)
    result = {"drive": drive.name, "removed": len(anchors) - 1, "variants": {}}
    for name, (found, suggested, right) in tally.items():
        scores = {"recall": round(found / removed, 4), "precision": round(right / suggested, 4) if suggested else None,
                  "suggestions_per_run": round(suggested / removed, 2)}
        result["variants"][name] = scores
        precision = "n/a" if scores["precision"] is None else f"{100 * scores['precision']:.1f} %"
        log(f"suggested anchors on {drive.name} ({name}), each of its {result['removed']} anchors left out in turn: "
            f"recall {100 * scores['recall']:.1f} %, precision {precision}, {scores['suggestions_per_run']} suggestions "
            "a run (target recall >= 70 % at precision >= 50 %)")
    result.update(result["variants"][DEFAULT_VARIANT])  # the default's figures at the top level
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--groups", default="metadrive,synth")
    ap.add_argument("--keep", help="data folder to use and keep")
    ap.add_argument("--no-suggestions", action="store_true", help="skip the suggested-anchor measurement")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else print
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="scenemark-review-")
    work = Path(args.keep or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    data = DataDir(work / "scenemark.db")
    report = {"cpu": cpu_description(), "groups": {}}
    log(machine_line(report["cpu"]))
    with open_store(data.db) as store:
        for group in args.groups.split(","):
            if group == "metadrive":
                drives = generalise.metadrive_drives(log)
                if drives is None:
                    report["groups"][group] = {"skipped": True}
                    continue
                train, new = drives[0], drives[1:]
            elif group == "synth":
                train, (part2,) = generalise.synth_drives(store, data, 3.0)
                anchors = generalise.read_drive_anchors(data.demo / "part2.anchors.json")
                new = [generalise.Drive(part2.name, part2.path, part2.truth, anchors)]
            else:
                raise SystemExit(f"--groups: {group!r}: expected some of metadrive, synth")
            log(f"{group}: trained on {train.name}")
            result = walk(store, data, train, new, log)
            if not args.no_suggestions:
                result["suggestions"] = suggestion_scores(store, data, train, log)
            report["groups"][group] = result
            p = result["pooled"]
            ok = result["ratio_at_0.2"] is not None and result["ratio_at_0.2"] >= TARGET_RATIO_AT_20
            log(f"{group}, new drives pooled: wrong frames found at 10/20/50 % of the frames: queue "
                + " / ".join(f"{100 * p['doubt'][str(s)]:.1f}" for s in SHARES) + ", frame order "
                + " / ".join(f"{100 * p['frame_order'][str(s)]:.1f}" for s in SHARES) + ", mismatches in frame order "
                + " / ".join(f"{100 * p['mismatches_in_frame_order'][str(s)]:.1f}" for s in SHARES)
                + f"; at 20 %: {result['ratio_at_0.2']}x (target >= {TARGET_RATIO_AT_20:g}x {'✔' if ok else 'missed'})")
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
