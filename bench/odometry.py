"""Monocular VO against true tracks: synthetic drives, a true-pinhole control clip, MetaDrive.

For each drive: shape error (RMS distance after the best similarity alignment, as a share of the
true track's length; target <= 10 %), turn directions right out of all true turns, the median
ratio of estimated to true heading change per turn, frames held after lost tracking, and VO
frames per second (the time spent rendering or decoding frames is not counted).

- ``part1`` / ``part2``: the project's synthetic drives (``render_drive``, frames rendered in
  memory, or with ``--video`` written as H.264 by ``write_drive`` and decoded back, as a user's
  file would be), once with the renderer's true intrinsics (focal 0.6 width, principal point at
  the horizon row 0.42 height) and once with VO's defaults (70 degree view, image centre).
- ``pinhole``: a clip rendered with a true pinhole camera (``tests/test_odometry.py``), the
  control for what the method can do when the pictures are geometrically exact.
- ``metadrive``: ``../shared/data/metadrive/md_dev.mp4`` with its simulator truth (mirrored:
  see ``metadrive_row``), default intrinsics (its focal length is not recorded); skipped when
  the folder is absent.

The machine is shared: frames/s are noisy; every number comes from this one process.

    python bench/odometry.py [--minutes 3] [--seed 0] [--video] [--json]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from annotator.odometry.visual import VoResult, estimate_trajectory, shape_error, turn_agreement
from annotator.core.machine import cpu_description, machine_line

METADRIVE = ROOT.parent / "shared" / "data" / "metadrive"


class TimedFrames:
    """Wraps a frame iterable and counts the seconds spent producing frames (render or decode)."""

    def __init__(self, frames: Iterable[np.ndarray]):
        self.frames = frames
        self.producing_s = 0.0

    def __iter__(self) -> Iterator[np.ndarray]:
        it = iter(self.frames)
        while True:
            t0 = time.perf_counter()
            try:
                frame = next(it)
            except StopIteration:
                return
            finally:
                self.producing_s += time.perf_counter() - t0
            yield frame


def run_vo(frames: Iterable[np.ndarray], fps: float, **kwargs) -> tuple[VoResult, float]:
    """(result, VO-only frames per second)."""
    timed = TimedFrames(frames)
    t0 = time.perf_counter()
    result = estimate_trajectory(timed, fps, **kwargs)
    vo_s = time.perf_counter() - t0 - timed.producing_s
    return result, result.n_frames / max(vo_s, 1e-9)


def score(name: str, result: VoResult, fps_vo: float, true_xy: np.ndarray, true_heading: np.ndarray,
          turns: list[tuple[int, int]]) -> dict:
    """One row of the report."""
    checks = turn_agreement(result.heading, true_heading, turns)
    ratios = [c.est_change / c.true_change for c in checks if c.true_change != 0]
    return {
        "drive": name,
        "frames": result.n_frames,
        "shape_error": round(shape_error(result.xy, true_xy), 4),
        "turns_right": sum(c.agrees for c in checks),
        "turns": len(checks),
        "turn_ratio_median": round(float(np.median(ratios)), 3) if ratios else None,
        "held_frames": sum(b - a + 1 for a, b in result.held),
        "keyframes": int(result.keyframe.sum()),
        "inlier_ratio_median": round(float(np.nanmedian(result.inlier_ratio)), 3),
        "vo_fps": round(fps_vo, 1),
    }


def label_runs(labels: list[str], code: str) -> list[tuple[int, int]]:
    """(start, end) inclusive runs of ``code`` in a per-frame label list."""
    runs, start = [], None
    for k, lab in enumerate(labels + [None]):
        if lab == code and start is None:
            start = k
        elif lab != code and start is not None:
            runs.append((start, k - 1))
            start = None
    return runs


def synthetic_rows(minutes: float, seed: int, as_video: bool) -> list[dict]:
    """Both synthetic routes, with the true and with the default intrinsics."""
    from annotator.media.video import open_source
    from annotator.synth.drive import DriveConfig, render_drive, write_drive

    rows = []
    for route in ("part1", "part2"):
        drive = render_drive(DriveConfig(seed=seed, route=route, minutes=minutes))
        kin = drive.world.kin
        true_xy = np.column_stack([kin.x, kin.y])
        turns = [(s.start, s.end) for s in drive.world.segments if s.label == "TR"]
        width, height = drive.config.width, drive.config.height
        truth_k = {"focal_px": 0.6 * width, "principal_px": (0.5 * width, float(round(0.42 * height)))}
        with tempfile.TemporaryDirectory() as tmp:
            video = write_drive(drive, tmp, route)["video"] if as_video else None
            for label, kwargs in (("true K", truth_k), ("default K", {})):
                frames = open_source(video) if video is not None else drive.frames()
                result, fps_vo = run_vo(frames, drive.fps, **kwargs)
                rows.append(score(f"{route} ({label}{', H.264' if as_video else ''})", result, fps_vo, true_xy,
                                  kin.heading, turns))
    return rows


def pinhole_row() -> dict:
    """The true-pinhole control clip of the tests."""
    from tests.test_odometry import render_pinhole_clip

    clip = render_pinhole_clip(n=150, turn=(30, 90), turn_deg=90.0, width=640, height=360)
    result, fps_vo = run_vo(clip.frames, 15.0, focal_px=clip.focal_px)
    return score("pinhole control (true K)", result, fps_vo, clip.xy, clip.heading, clip.turns)


def metadrive_row() -> dict | None:
    """The MetaDrive development drive, default intrinsics; None when its folder is absent."""
    video, truth = METADRIVE / "md_dev.mp4", METADRIVE / "md_dev_truth.csv"
    if not (video.exists() and truth.exists()):
        return None
    from annotator.media.video import open_source

    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    # The simulator's frame is mirrored against its own pictures (MetaDrive flips y between its
    # physics and render worlds): its truth heads +90 degrees through frames 190-240 while the
    # video turns right (the sky moves 480 px left). Mirror y and heading to match the video.
    true_xy = np.array([[float(r["x"]), -float(r["y"])] for r in rows])
    true_heading = -np.unwrap(np.radians([float(r["heading_deg"]) for r in rows]))
    turns = label_runs([r["label"] for r in rows], "TR")
    source = open_source(video)
    result, fps_vo = run_vo(source, source.fps)
    n = min(result.n_frames, len(true_xy))
    turns = [(a, b) for a, b in turns if b < n]
    trimmed = VoResult(result.xy[:n], result.heading[:n], result.n_tracked[:n], result.inlier_ratio[:n],
                       result.keyframe[:n], result.held, result.notes, result.fps, result.focal_px,
                       result.principal_px, result.frame_size)
    return score("metadrive md_dev (default K, H.264)", trimmed, fps_vo, true_xy[:n], true_heading[:n], turns)


def main(argv: list[str] | None = None) -> int:
    """Run every drive and print a table (or one JSON object with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="length of each synthetic drive")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video", action="store_true", help="write the synthetic drives as H.264 and decode them")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    rows = synthetic_rows(args.minutes, args.seed, args.video)
    rows.append(pinhole_row())
    md = metadrive_row()
    if md is not None:
        rows.append(md)
    cpu = cpu_description()  # figures from different boxes are never compared blind
    if args.json:
        print(json.dumps({"minutes": args.minutes, "seed": args.seed, "target_shape_error": 0.10, "rows": rows, "cpu": cpu}))
        return 0
    print(machine_line(cpu))
    header = f"{'drive':40s} {'frames':>6s} {'shape err':>9s} {'turns ok':>8s} {'turn ratio':>10s} {'held':>5s} {'VO fps':>7s}"
    print(header)
    for r in rows:
        ratio = "-" if r["turn_ratio_median"] is None else f"{r['turn_ratio_median']:.2f}"
        print(f"{r['drive']:40s} {r['frames']:6d} {100 * r['shape_error']:8.1f}% {r['turns_right']:>3d}/{r['turns']:<4d} "
              f"{ratio:>10s} {r['held_frames']:5d} {r['vo_fps']:7.1f}")
    print("target: shape error <= 10 % of the track length; turn ratio = estimated / true heading change")
    return 0 if all(math.isfinite(r["shape_error"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
