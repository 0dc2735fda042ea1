"""Quality bar on the synthetic demo drives: generate → ingest → train (fast) → predict parts I and II.

Prints strict accuracy against ground truth of the run's labels (the preset's rule: ``fast``
labels by the nearest class centroid smoothed over 2 s, ``paper`` by the paper's DS/SCP per
frame), the synthetic Table I (a simulated reviewer tags a mismatch AG where the prediction
matches the truth, FN otherwise), S̃, seconds taken; beside them, on the same embeddings, the
paper's DS/SCP rule per frame and smoothed, the centroid rule per frame, and a
k-nearest-anchor-window rule; and a learn-nothing baseline (nearest anchor window by downscaled
raw pixels and by colour histograms).

    python bench/quality.py [--minutes 3] [--steps N] [--preset fast] [--json] [--keep DIR]
                            [--delta-seconds S] [--set FIELD=VALUE ...] [--profile FIELD=VALUE ...]

``--set`` overrides any TrainConfig field (``--set hue=30 --set flip=0.5``), ``--profile`` any
ProfileConfig field (``--profile sigma=0.1``), so each experiment is one command line. With
``--keep DIR`` the drives and frame caches in DIR are reused (rendered once, ingested again in
seconds). The learn-nothing baselines always use the paper's 0.5 s windows (their definition does
not move with the trained model's delta); when the training delta differs they are also reported
with the training delta's windows (``baseline_*_accuracy_train_delta``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from annotator.core.anchors import reference_labels
from annotator.method.baselines import nearest_window_baseline
from annotator.method.evaluation import evaluate
from annotator.method.labelling import anchor_window_frames, knn_window_labels, labels_from_scores, smoothing_window
from annotator.method.sampling import default_delta
from annotator.method.train import TrainConfig
from server.runs import pipeline
from server.runs.demo import prepare_demo
from server.runs.paths import DataDir
from store import open_store
from annotator.core.machine import cpu_description, machine_line

TARGETS = {"part1_accuracy": 0.97, "part2_accuracy": 0.85, "s_tilde_margin": 0.2, "baseline_gap": 0.15}


def read_truth(path: Path, codes: list[str]) -> np.ndarray:
    index = {c: i for i, c in enumerate(codes)}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return np.asarray([index[r["label"]] for r in rows], dtype=np.int64)


def s_tilde_margin(s: list[list[float | None]]) -> float:
    """min over rows of (diagonal − largest off-diagonal entry)."""
    m = np.asarray([[np.nan if v is None else v for v in row] for row in s], dtype=float)
    margins = [m[i, i] - np.nanmax(np.delete(m[i], i)) for i in range(len(m))]
    return float(np.nanmin(margins))


def parse_overrides(pairs: list[str], cls: type, what: str) -> dict:
    """``["hue=30", "flip=0.5"]`` -> ``{"hue": 30.0, "flip": 0.5}``, typed after ``cls``'s fields."""
    types = {f.name: f.type for f in fields(cls)}
    out: dict = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        if not sep or name not in types:
            raise SystemExit(f"{what} {pair!r}: expected FIELD=VALUE with FIELD one of {', '.join(types)}")
        kind = str(types[name])
        if raw.lower() in ("none", "null") and "None" in kind:
            out[name] = None
        elif kind.startswith("bool"):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"{what} {pair!r}: expected true or false")
            out[name] = raw.lower() in ("true", "1")
        elif kind.startswith("int"):
            out[name] = int(raw)
        elif kind.startswith("float"):
            out[name] = float(raw)
        else:
            out[name] = raw
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    # The transfer preset trains no encoder, so the rules compared here on one encoder's embeddings do
    # not apply: `bench/generalise.py --presets transfer --groups synth` scores it on the same drives.
    ap.add_argument("--preset", default="fast", choices=[p for p in pipeline.PRESETS if p != pipeline.TRANSFER_PRESET],
                    help="an encoder preset (for transfer: bench/generalise.py --presets transfer --groups synth)")
    ap.add_argument("--steps", type=int, help="override the preset's training steps")
    ap.add_argument("--keep", help="data folder to use and keep (default: a temporary one)")
    ap.add_argument("--delta-seconds", type=float, help="training window length delta in seconds (overrides the preset's)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a TrainConfig field")
    ap.add_argument("--profile", action="append", default=[], metavar="FIELD=VALUE", help="override a ProfileConfig field")
    ap.add_argument("--tag", default="", help="a name for this run, echoed in the output")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    train_overrides = parse_overrides(args.set, TrainConfig, "--set")
    profile_config = pipeline.profile_config_for(args.preset, **parse_overrides(args.profile, pipeline.ProfileConfig, "--profile"))

    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="scenemark-quality-")
    data = DataDir(Path(args.keep or tmp.name) / "scenemark.db")
    out: dict = {"minutes": args.minutes, "preset": args.preset, "tag": args.tag, "seconds": {},
                 "load_average_start": [round(x, 2) for x in os.getloadavg()]}  # timings are noisy on a shared machine
    t0 = time.perf_counter()
    with open_store(data.db) as store:
        part1, part2 = prepare_demo(store, data, minutes=args.minutes, seed=args.seed)
        out["seconds"]["generate_and_ingest"] = round(time.perf_counter() - t0, 1)

        t = time.perf_counter()
        if args.delta_seconds is not None:
            train_overrides["delta"] = default_delta(part1.video.fps, args.delta_seconds)
        config = pipeline.train_config_for(args.preset, part1.video.fps, steps=args.steps, **train_overrides)
        run = pipeline.create_training_run(store, part1.video, args.preset, config, profile_config)
        outcome = pipeline.execute_run(store, data, run.id)
        out["seconds"]["train_embed_label_part1"] = round(time.perf_counter() - t, 1)
        out["train"] = {"steps": config.steps, "input_size": config.input_size, "delta": config.delta,
                        "tau": config.tau, "final_loss": outcome.run.metrics["losses"][-1],
                        "first_loss": outcome.run.metrics["losses"][0],
                        "train_seconds": round(outcome.run.metrics["train_seconds"], 1),
                        "config": asdict(config), "profile": asdict(profile_config)}
        baseline_delta = default_delta(part1.video.fps)  # the paper's 0.5 s windows
        t = time.perf_counter()
        pipeline.predict_video(store, data, run.id, part2.video.id)
        out["seconds"]["predict_part2"] = round(time.perf_counter() - t, 1)

        stored = pipeline.load_profiles(pipeline.profiles_path(data, run.id))
        codes = stored.codes
        demo_dir = data.demo
        z1 = np.load(pipeline.embeddings_path(data, run.id, part1.video.id))
        anchors1 = store.anchors(part1.video.id)
        win_frames, win_labels = anchor_window_frames(
            [a.frame for a in anchors1], [codes.index(a.label) for a in anchors1], config.delta, part1.video.frame_count
        )
        frames1 = pipeline.video_cache(data, part1.video).model_frames
        window = smoothing_window(pipeline.FAST_SMOOTH_SECONDS, part1.video.fps)
        for name, ingested in (("part1", part1), ("part2", part2)):
            video = ingested.video
            truth = read_truth(demo_dir / f"{name}.truth.csv", codes)
            anchors = store.anchors(video.id)
            ref = reference_labels(anchors, video.frame_count, codes)
            pred = np.asarray(store.predictions(run.id, video.id).label_index)
            z = np.load(pipeline.embeddings_path(data, run.id, video.id))
            knn, _ = knn_window_labels(z, z1, win_frames, win_labels, k=5)
            frames = pipeline.video_cache(data, video).model_frames
            report = evaluate(pred, ref, len(codes), truth=truth, codes=codes, anchor_frames=[a.frame for a in anchors])
            report_knn = evaluate(knn, ref, len(codes), truth=truth, codes=codes)
            # The same embeddings under each rule, per frame and smoothed as the fast preset smooths.
            rules = {}
            for rule in ("ds_scp", "centroid"):
                scores = replace(stored, rule=rule).scores(z, z1)
                for w in (1, window):
                    labels, _ = labels_from_scores(scores, w)
                    rules[f"{rule}{'' if w == 1 else '_smoothed'}"] = float((labels == truth).mean())
            part = {
                "frames": video.frame_count,
                "truth_accuracy": report["truth_accuracy"],  # the run's own labels (its preset's rule)
                "truth_accuracy_ds_scp": rules["ds_scp"],
                "truth_accuracy_ds_scp_smoothed": rules["ds_scp_smoothed"],
                "truth_accuracy_centroid": rules["centroid"],
                "truth_accuracy_centroid_smoothed": rules["centroid_smoothed"],
                "truth_accuracy_knn_windows": report_knn["truth_accuracy"],
                "reference_accuracy": report["strict_accuracy"],
                "reference_vs_truth": report["reference_vs_truth_accuracy"],
                "table_one": report["table_one"],
                "table_one_knn": report_knn["table_one"],
                "s_tilde": pipeline.report(store, data, run.id, video.id)["s_tilde"],
                "majority_share": float(np.bincount(truth).max() / len(truth)),
            }
            for feature in ("pixels", "hist"):
                base = nearest_window_baseline(frames1, anchors1, codes, frames, baseline_delta, feature=feature)
                part[f"baseline_{feature}_accuracy"] = float((base == truth).mean())
                if config.delta != baseline_delta:
                    base = nearest_window_baseline(frames1, anchors1, codes, frames, config.delta, feature=feature)
                    part[f"baseline_{feature}_accuracy_train_delta"] = float((base == truth).mean())
            part["s_tilde_margin"] = s_tilde_margin(part["s_tilde"])
            out[name] = part
    out["seconds"]["total"] = round(time.perf_counter() - t0, 1)
    out["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    p1, p2 = out["part1"], out["part2"]
    best_base = lambda p: max(p["baseline_pixels_accuracy"], p["baseline_hist_accuracy"])  # noqa: E731
    out["targets"] = TARGETS
    out["rule"] = {"rule": profile_config.rule, "smooth_seconds": profile_config.smooth_seconds}
    out["meets"] = {
        "part1_accuracy": p1["truth_accuracy"] >= TARGETS["part1_accuracy"],
        "part2_accuracy": p2["truth_accuracy"] >= TARGETS["part2_accuracy"],
        "s_tilde_margin": p1["s_tilde_margin"] >= TARGETS["s_tilde_margin"],
        "baseline_gap_part1": p1["truth_accuracy"] - best_base(p1) >= TARGETS["baseline_gap"],
        "baseline_gap_part2": p2["truth_accuracy"] - best_base(p2) >= TARGETS["baseline_gap"],
    }
    out["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(out["cpu"]))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print_table(out)
    if tmp is not None:
        tmp.cleanup()
    return 0


def print_table(out: dict) -> None:
    if out.get("tag"):
        print(f"[{out['tag']}]")
    print(f"quality on synthetic drives ({out['minutes']} min each, preset {out['preset']}, "
          f"{out['train']['steps']} steps, loss {out['train']['first_loss']:.3f} -> {out['train']['final_loss']:.3f})")
    print(f"{'':36}{'part I':>10}{'part II':>12}   target")
    rule = out["rule"]
    smoothed = f", {rule['smooth_seconds']:g} s" if rule["smooth_seconds"] else ""
    rows = [
        (f"accuracy vs truth, run ({rule['rule']}{smoothed})", "truth_accuracy", ">= 97 % / 85 %"),
        ("  DS/SCP (paper), per frame", "truth_accuracy_ds_scp", ""),
        ("  DS/SCP, smoothed", "truth_accuracy_ds_scp_smoothed", ""),
        ("  centroid, per frame", "truth_accuracy_centroid", ""),
        ("  centroid, smoothed", "truth_accuracy_centroid_smoothed", ""),
        ("  kNN anchor windows", "truth_accuracy_knn_windows", ""),
        ("baseline raw pixels", "baseline_pixels_accuracy", "15 pts below"),
        ("baseline colour hist", "baseline_hist_accuracy", "15 pts below"),
        ("reference vs truth", "reference_vs_truth", ""),
        ("majority class share", "majority_share", ""),
    ]
    for label, key, target in rows:
        a, b = out["part1"][key], out["part2"][key]
        print(f"{label:36}{a:>10.1%}{b:>12.1%}   {target}")
    for name in ("part1", "part2"):
        t = out[name]["table_one"]
        print(f"Table I {name}: TP {t['tp_pct']:.2f} %  AG {t['ag_pct']:.2f} %  FN {t['fn_pct']:.2f} %  ({t['reviewer']})")
    print("S~ part I:", json.dumps(out["part1"]["s_tilde"]), f"margin {out['part1']['s_tilde_margin']:.3f} (target >= 0.2)")
    print("seconds:", json.dumps(out["seconds"]), "load average (1/5/15 min) at start", out["load_average_start"],
          "at end", out["load_average_end"])
    print("meets:", json.dumps(out["meets"]))


if __name__ == "__main__":
    sys.exit(main())
