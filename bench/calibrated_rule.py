"""Does a calibrated centroid rule label drives the run never saw better than the kept one?

A measurement for issue 14, not a product path. A ``transfer`` run labels a frame by its nearest
class centroid: scores (1 - cos(z, centroid_c)) / 2, averaged over a centred 2 s, then the motion
gate. The calibrated rule keeps the centroids and turns the cosines into probabilities,
p(c | z) = softmax_c(beta * cos(z, centroid_c) + b_c). It fits beta and b (C + 1 numbers) on the
run's own training frames and their anchor segments, by multinomial logistic regression. Its
scores are 1 - p(c | z), smoothed and gated the same way. The biases carry what the training
frames say about how often each category wins where the cosines are close; the kept rule treats
every category alike.

It re-scores the runs of a ``bench/generalise.py --keep DIR --json`` run from what they stored
(their embeddings, centroids and gates) and checks first that it reproduces them. Each run's
centroids must come out of its drives' anchors again, and its kept labels must equal its stored
predictions frame for frame. So run that first, and do not change the folder's anchors in between
(an ``--at-rule ahead`` run does):

    python bench/generalise.py --presets transfer --groups metadrive --train all:10 --keep DIR --json > runs.json
    python bench/calibrated_rule.py --keep DIR --runs runs.json [--json]

Results are in docs/method.md §8.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import generalise as G  # noqa: E402  (the bench's drives, truth and scores)

from annotator.core.anchors import reference_labels  # noqa: E402
from annotator.core.machine import cpu_description, machine_line  # noqa: E402
from annotator.method.labelling import class_centroids, smoothing_window  # noqa: E402
from annotator.method.transfer import anchors_moved_earlier, gated_labels  # noqa: E402
from server.runs.paths import DataDir  # noqa: E402
from server.runs.pipeline import embeddings_path, run_model, training_embeddings, video_features  # noqa: E402
from store import open_store  # noqa: E402

RULES = ("kept", "calibrated")


def fit_calibration(cos: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """[beta, b_0 .. b_{C-1}] of p(c | z) = softmax(beta * cos + b), fitted by maximum likelihood
    (L-BFGS in float64, from beta = 10, b = 0) on the frames whose label is >= 0. ``cos`` is
    (N, C), the frames' cosines to the class centroids."""
    cos = np.asarray(cos, dtype=np.float64)
    keep = np.asarray(labels) >= 0
    x = torch.tensor(cos[keep])
    y = torch.tensor(np.asarray(labels)[keep], dtype=torch.long)
    params = torch.zeros(cos.shape[1] + 1, dtype=torch.float64)
    params[0] = 10.0
    params.requires_grad_(True)
    opt = torch.optim.LBFGS([params], max_iter=500, tolerance_grad=1e-10, tolerance_change=1e-12,
                            line_search_fn="strong_wolfe")

    def loss() -> torch.Tensor:
        opt.zero_grad()
        value = torch.nn.functional.cross_entropy(params[0] * x + params[1:], y)
        value.backward()
        return value

    opt.step(loss)
    return params.detach().numpy().copy()


def calibrated_probabilities(cos: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(N, C) p(c | z) = softmax(beta * cos + b) of ``fit_calibration``'s ``params``."""
    logits = params[0] * np.asarray(cos, dtype=np.float64) + params[1:]
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(axis=1, keepdims=True)


def known_drives(work: Path, at_rule: str) -> dict[Path, G.Drive]:
    """Every drive ``bench/generalise.py`` scores, by the resolved path of its video."""
    drives = (G.metadrive_drives(lambda _: None, at_rule) or []) + (
        G.metadrive_drives(lambda _: None, at_rule, G.METADRIVE_HELD_OUT, with_dev=False) or [])
    real = G.real_drives(work, lambda _: None)
    if real is not None:
        drives += [real[0], *real[1]]
    return {Path(d.path).resolve(): d for d in drives}


def rescore_run(store, data: DataDir, run_id: int, drives: dict[Path, G.Drive], majority: str) -> dict:
    """Per new drive of ``run_id``: the kept rule's and the calibrated rule's labels, scored
    (``majority``: the run's majority label, for the baseline)."""
    run = store.get_run(run_id)
    model = run_model(store, data, run_id)
    codes = list(model.stored.codes)
    gate = model.transfer.gate if model.transfer is not None else None
    lag = gate.lag_frames if gate else 0
    videos = {v.id: v for v in store.list_videos()}
    trains = [videos[v] for v in run.training_videos]
    fps0 = trains[0].fps
    ref = np.concatenate([
        reference_labels(anchors_moved_earlier(drives[Path(v.path).resolve()].anchors, int(round(lag * v.fps / fps0))),
                         v.frame_count, codes) for v in trains])
    z = training_embeddings(data, run)
    if not np.allclose(class_centroids(z, ref, len(codes)), model.stored.centroids, atol=1e-6):
        raise SystemExit(f"run {run_id}: its centroids do not come out of its drives' anchors again; the folder's "
                         "anchors have changed since it ran (e.g. an --at-rule ahead run after it)")
    params = fit_calibration(z @ model.stored.centroids.T, ref)
    out = {"run": run_id, "calibration": [round(float(p), 4) for p in params], "new": {}}
    for video in videos.values():
        drive = drives.get(Path(video.path).resolve())
        stored = store.predictions(run_id, video.id)
        if video.id in run.training_videos or drive is None or stored is None:
            continue
        zn = np.load(embeddings_path(data, run_id, video.id))
        motion = video_features(data, video).motion if gate is not None else None
        kept = model.label(zn, motion, video.fps)[0]
        if not np.array_equal(kept, np.asarray(stored.label_index)):
            raise SystemExit(f"run {run_id}, {drive.name}: the kept rule does not reproduce its stored labels")
        p = calibrated_probabilities(zn @ model.stored.centroids.T, params)
        calibrated = gated_labels(1.0 - p, smoothing_window(model.stored.smooth_seconds, video.fps), codes, motion, gate)[0]
        keep = [i for i, t in enumerate(drive.truth) if t]
        truth = [drive.truth[i] for i in keep]
        out["new"][drive.name] = {rule: G.drive_scores([codes[labels[i]] for i in keep], truth, majority)
                                  for rule, labels in zip(RULES, (kept, calibrated))}
    return out


def target_counts(per_drive: list[dict]) -> dict:
    """How many drives reach MetaDrive's targets (balanced >= 80 %, strict >= 90 %, both), and the
    means of their strict and balanced accuracy."""
    return {"drives": len(per_drive),
            "balanced_80": sum(s["balanced"] >= 0.8 for s in per_drive),
            "strict_90": sum(s["strict"] >= 0.9 for s in per_drive),
            "both": sum(s["balanced"] >= 0.8 and s["strict"] >= 0.9 for s in per_drive),
            "mean_strict": round(float(np.mean([s["strict"] for s in per_drive])), 4),
            "mean_balanced": round(float(np.mean([s["balanced"] for s in per_drive])), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", required=True, help="the data folder of a bench/generalise.py --keep run")
    ap.add_argument("--runs", required=True, help="that run's --json output")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    try:
        runs = json.loads(Path(args.runs).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"--runs {args.runs}: expected the --json output of bench/generalise.py ({e})") from None
    work = Path(args.keep)
    data = DataDir(work / "scenemark.db")
    if not data.db.exists():
        raise SystemExit(f"--keep {work}: no scenemark.db there; expected a bench/generalise.py --keep folder")
    drives = known_drives(work, runs.get("at_rule", "recorder"))
    report = {"cpu": cpu_description(), "at_rule": runs.get("at_rule", "recorder"), "groups": {}}
    log(machine_line(report["cpu"]))
    with open_store(data.db) as store:
        for name, group in runs.get("groups", {}).items():
            run_id = group.get("presets", {}).get("transfer", {}).get("run")
            if run_id is None:
                continue
            result = rescore_run(store, data, int(run_id), drives, group.get("majority_label", "SR"))
            report["groups"][name] = result
            for drive, scores in result["new"].items():
                log(f"{name[:40]:<40} {drive:<18} " + "   ".join(
                    f"{rule} {100 * s['strict']:5.1f} / {100 * s['balanced']:5.1f}" for rule, s in scores.items()))
    per_rule = {rule: [s[rule] for g in report["groups"].values() for s in g["new"].values()] for rule in RULES}
    report["summary"] = {rule: target_counts(rows) for rule, rows in per_rule.items() if rows}
    for rule, c in report["summary"].items():
        log(f"{rule:<10} over {c['drives']} new drives: mean strict {100 * c['mean_strict']:.1f}, balanced "
            f"{100 * c['mean_balanced']:.1f}; balanced >= 80 on {c['balanced_80']}, strict >= 90 on {c['strict_90']}, "
            f"both on {c['both']}")
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
