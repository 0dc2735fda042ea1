"""Does adapting the backbone's top blocks to the anchors help on drives the run never saw?

A measurement for issue 14, not a product path. The ``transfer`` preset keeps EfficientNet-Lite0
frozen; here its last blocks (from ``--split``, 15 = the last block; 13 = the last three) and
its 1x1 head are trained on several MetaDrive drives' anchor segments (class-weighted cross
entropy through a linear layer, AdamW, ``--epochs`` passes), on activations cached once per
drive at the split. Then every drive's appearance features are computed again with the adapted
blocks, and the held-out drives are labelled exactly as a ``transfer`` run labels them: the same
``fit_transfer_on``, centroids from the (lag-moved) anchor segments, the centroid rule, the 2 s
smoothing and the motion gate. The frozen features go through the same code in the same folds,
so the two columns differ only by the adaptation.

It reads the frame caches and feature caches a ``bench/generalise.py --keep DIR`` run left
(``DIR/cache/<fingerprint>/``), so run that first:

    python bench/generalise.py --presets transfer --groups metadrive --train all:10 --keep DIR
    python bench/adapt_top.py --keep DIR [--split 15] [--epochs 3] [--folds 3] [--seed 0]
                              [--at-rule recorder|ahead] [--json]
    python bench/adapt_top.py --keep DIR --check-frozen md_s110   # the frozen labels against the pipeline's

The drives are dealt into ``--folds`` folds in ``METADRIVE_DRIVES`` order (md_dev last); each fold
is labelled by a fit on all the others. Results and the measurements made with it are in
docs/method.md §8.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
import generalise as G  # noqa: E402  (the bench's drives, truth and scores)

from annotator.core.anchors import reference_labels  # noqa: E402
from annotator.core.machine import machine_line  # noqa: E402
from annotator.media.video import open_source  # noqa: E402
from annotator.method import backbone as B  # noqa: E402
from annotator.method.features import feature_stride, interpolate_rows, sample_frames  # noqa: E402
from annotator.method.labelling import class_centroids, frame_scores, smoothing_window  # noqa: E402
from annotator.method.transfer import (  # noqa: E402
    RawFeatures, TransferConfig, anchors_moved_earlier, fit_transfer_on, gated_labels, load_raw_features)
from server.runs.pipeline import FAST_RULE, FAST_SMOOTH_SECONDS  # noqa: E402

CODES = list(G.CODES)
BATCH = 64


@dataclass
class DriveData:
    """One drive's frozen features, the frames the backbone looked at and its activations there."""

    drive: G.Drive
    raw: RawFeatures
    picked: np.ndarray
    fps: float
    n_frames: int
    activations: np.ndarray  # float16 (len(picked), C, h, w): the input of block ``split``


def front_activations(net: B.EfficientNetLite0, frames: np.ndarray, split: int) -> np.ndarray:
    """float16 activations entering block ``split`` for uint8 (N, S, S, 3) frames."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), 16):
            x = F.relu6(net._bn0(net._conv_stem(B.to_input(np.asarray(frames[start:start + 16])))))
            for block in net._blocks[:split]:
                x = block(x)
            out.append(x.half().numpy())
    return np.concatenate(out)


def load_drives(keep: Path, at_rule: str, net: B.EfficientNetLite0, split: int, log) -> list[DriveData]:
    """Every MetaDrive drive's cached features and model frames (activations cached beside them)."""
    drives = G.metadrive_drives(log, at_rule)
    if drives is None:
        raise SystemExit("the MetaDrive drives are not available (see bench/generalise.py)")
    out = []
    for drive in drives:
        source = open_source(drive.path)
        folder = keep / "cache" / source.fingerprint
        stride = feature_stride(source.fps)
        raw = load_raw_features(folder / f"features-stride{stride}.npz")
        if raw is None:
            raise SystemExit(f"{drive.name}: no features in {folder}; run bench/generalise.py --keep {keep} first")
        model = np.load(folder / "model.npy", mmap_mode="r")
        picked = sample_frames(len(model), stride)
        path = folder / f"adapt-activations-b{split}.npy"
        if not path.exists():
            started = time.perf_counter()
            partial = path.with_suffix(".partial.npy")
            np.save(partial, front_activations(net, model[picked], split))
            os.replace(partial, path)  # a killed run never leaves a short file under the final name
            log(f"{drive.name}: activations at block {split} in {time.perf_counter() - started:.1f} s")
        out.append(DriveData(drive, raw, picked, source.fps, len(model), np.load(path)))
    return out


class AdaptedTop(torch.nn.Module):
    """The backbone from block ``split`` on, its head, and a linear layer over the features."""

    def __init__(self, net: B.EfficientNetLite0, split: int):
        super().__init__()
        self.blocks = torch.nn.ModuleList(copy.deepcopy(list(net._blocks[split:])))
        self.head = copy.deepcopy(net._conv_head)  # batch norm already folded in
        self.classify = torch.nn.Linear(B.FEATURE_DIM, len(CODES))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The same (B, FEATURE_DIM) vector as ``EfficientNetLite0.forward``."""
        for block in self.blocks:
            x = block(x)
        head = F.relu6(self.head(x))
        return torch.cat([head.mean((2, 3)), F.adaptive_avg_pool2d(x, B.GRID).flatten(1)], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.features(x)
        # Centred and scaled per batch: the head's 2560 raw values are far from unit scale.
        return self.classify(F.normalize(f - f.mean(0, keepdim=True), dim=1) * 10)


def adapt(net: B.EfficientNetLite0, split: int, train: list[DriveData], epochs: int, lr: float, seed: int,
          log) -> AdaptedTop:
    """The top blocks trained on ``train``'s anchor segments (as marked, -1 frames left out)."""
    torch.manual_seed(seed)
    top = AdaptedTop(net, split).train()
    xs = np.concatenate([d.activations for d in train])
    ys = np.concatenate([reference_labels(d.drive.anchors, d.n_frames, CODES)[d.picked] for d in train])
    known = ys >= 0
    xs, ys = xs[known], ys[known]
    counts = np.bincount(ys, minlength=len(CODES)).astype(float)
    weight = torch.tensor(counts.sum() / np.maximum(counts, 1) / len(CODES), dtype=torch.float32)
    adapted = [p for m in (top.blocks, top.head) for p in m.parameters()]
    opt = torch.optim.AdamW([{"params": adapted, "lr": lr}, {"params": top.classify.parameters(), "lr": 1e-2}],
                            weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    started, losses = time.perf_counter(), []
    for epoch in range(epochs):
        order = rng.permutation(len(ys))
        for start in range(0, len(order) - BATCH // 2 + 1, BATCH):
            rows = order[start:start + BATCH]
            loss = F.cross_entropy(top(torch.from_numpy(xs[rows].astype(np.float32))),
                                   torch.from_numpy(ys[rows]).long(), weight=weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        log(f"  epoch {epoch + 1}/{epochs}: loss {np.mean(losses[-50:]):.3f}, {time.perf_counter() - started:.0f} s")
    return top.eval()


def adapted_features(top: AdaptedTop, d: DriveData) -> RawFeatures:
    """``d``'s raw features with the appearance of the adapted blocks (motion unchanged)."""
    with torch.inference_mode():
        rows = [top.features(torch.from_numpy(d.activations[s:s + BATCH].astype(np.float32))).numpy()
                for s in range(0, len(d.activations), BATCH)]
    return RawFeatures(interpolate_rows(d.picked, np.concatenate(rows), d.n_frames).astype(np.float32),
                       d.raw.motion, d.raw.stride)


def label_new(raws: dict[str, RawFeatures], train: list[DriveData], new: list[DriveData]) -> dict[str, dict]:
    """Scores of ``new`` labelled by a transfer fit on ``train``, as ``server.runs.pipeline`` labels."""
    model = fit_transfer_on([(raws[d.drive.name], d.drive.anchors, d.fps) for d in train], TransferConfig())
    lag = 0 if model.gate is None else model.gate.lag_frames
    z = np.concatenate([model.embed(raws[d.drive.name]) for d in train])
    ref = np.concatenate([reference_labels(anchors_moved_earlier(d.drive.anchors, lag), d.n_frames, CODES)
                          for d in train])
    centroids = class_centroids(z, ref, len(CODES))
    segments = [c for d in train for c in G.segment_truth(d.drive.anchors, d.n_frames)]
    majority = max(CODES, key=segments.count)
    out = {}
    for d in new:
        raw = raws[d.drive.name]
        scores = frame_scores(FAST_RULE, model.embed(raw), centroids=centroids)
        labels, _ = gated_labels(scores, smoothing_window(FAST_SMOOTH_SECONDS, d.fps), CODES, raw.motion, model.gate)
        out[d.drive.name] = G.drive_scores([CODES[k] for k in labels], d.drive.truth, majority)
    return out


def summary(scores: dict[str, dict]) -> dict:
    """Means over the held-out drives, and which meet issue 14's per-drive targets."""
    def mean(key: str) -> float:
        return round(100 * float(np.mean([s[key] for s in scores.values()])), 1)
    recall = {c: round(100 * float(np.mean([s["recall"][c] for s in scores.values() if c in s["recall"]])), 1)
              for c in CODES}
    return {"strict": mean("strict"), "balanced": mean("balanced"), "majority": mean("majority_baseline"),
            "recall": recall, "balanced_80": [n for n, s in scores.items() if s["balanced"] >= 0.8],
            "both_targets": [n for n, s in scores.items() if s["balanced"] >= 0.8 and s["strict"] >= 0.9]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keep", required=True, help="the data folder of a bench/generalise.py --keep run")
    ap.add_argument("--split", type=int, default=15, help="the first backbone block that is trained (0-15)")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--lr", type=float, default=3e-4, help="AdamW's rate for the backbone's blocks")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--at-rule", choices=G.AT_RULES, default="recorder")
    ap.add_argument("--check-frozen", metavar="DRIVE",
                    help="only label DRIVE with the frozen features fitted on all the others, to compare with the pipeline")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    n_blocks = sum(repeats for *_, repeats in B.STAGES)
    if not 0 <= args.split < n_blocks:
        raise SystemExit(f"--split {args.split}: expected a block index 0..{n_blocks - 1}")

    def log(text: str) -> None:
        print(text, file=sys.stderr if args.json else sys.stdout, flush=True)

    log(machine_line())
    net = B.load_backbone("cpu")
    drives = load_drives(Path(args.keep), args.at_rule, net, args.split, log)
    frozen = {d.drive.name: d.raw for d in drives}
    if args.check_frozen:
        held = [d for d in drives if d.drive.name == args.check_frozen]
        if not held:
            raise SystemExit(f"--check-frozen {args.check_frozen!r}: expected one of {', '.join(frozen)}")
        scores = label_new(frozen, [d for d in drives if d not in held], held)[args.check_frozen]
        print(json.dumps(scores) if args.json else f"{args.check_frozen}: strict {100 * scores['strict']:.2f} "
              f"balanced {100 * scores['balanced']:.2f} recall {scores['recall']}")
        return 0
    folds = [drives[k::args.folds] for k in range(args.folds)]
    result = {"machine": machine_line(), "args": vars(args), "folds": [[d.drive.name for d in f] for f in folds],
              "frozen": {}, "adapted": {}, "adapt_seconds": []}
    for held in folds:
        train = [d for d in drives if d not in held]
        result["frozen"].update(label_new(frozen, train, held))
        started = time.perf_counter()
        top = adapt(net, args.split, train, args.epochs, args.lr, args.seed, log)
        result["adapt_seconds"].append(round(time.perf_counter() - started, 1))
        adapted = {d.drive.name: adapted_features(top, d) for d in drives}
        result["adapted"].update(label_new(adapted, train, held))
        for d in held:
            f, a = result["frozen"][d.drive.name], result["adapted"][d.drive.name]
            log(f"{d.drive.name:8s} strict / balanced: frozen {100 * f['strict']:5.1f} / {100 * f['balanced']:5.1f}"
                f"   adapted {100 * a['strict']:5.1f} / {100 * a['balanced']:5.1f}   majority {100 * f['majority_baseline']:5.1f}")
    result["summary"] = {k: summary(result[k]) for k in ("frozen", "adapted")}
    for k, s in result["summary"].items():
        log(f"{k:8s} mean strict {s['strict']} balanced {s['balanced']} (majority {s['majority']}), recall {s['recall']}; "
            f"balanced >= 80: {len(s['balanced_80'])} of {len(drives)}; both targets: {', '.join(s['both_targets']) or 'none'}")
    if args.json:
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
