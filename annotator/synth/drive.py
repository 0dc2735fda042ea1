"""Synthetic drives: configuration, the in-memory Drive, and writing video + truth + anchors."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import queue as queue_module
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ..core.anchors import Anchor, anchors_from_labels, segments_from_anchors
from ..core.categories import DEFAULT_CATEGORIES
from ..core.errors import UserError
from ..formats.scenemark import AnchorSet, VideoInfo, anchor_set_to_json
from ..media.videowrite import write_h264
from .campus import build_world
from .plan import CODES, driver_anchors
from .render import Renderer
from .styles import ZONE_STYLES
from .world import World

# Routes: the zones driven through, in order. part2 is the paper's "new scenes": a new route and
# new traffic through the same city (the teaching area revisited with facades part1 never showed).
ROUTES: dict[str, tuple[str, ...]] = {"part1": ("A", "B", "C"), "part2": ("D", "C", "B")}
_ROUTE_SALT = {"part1": 1, "part2": 2}

Progress = Callable[[str, int, int], None]  # (drive name, frames done, frames total)

# x264 settings for synthetic drives: "superfast" needs about half the CPU of "veryfast" for
# files ~1.8x larger (about 5 kB a frame at 640x360); the long GOP stays (write_h264's default).
VIDEO_PRESET = "superfast"
VIDEO_CRF = 26


class SynthConfigError(UserError):
    """A synthetic-drive setting is out of range."""


@dataclass(frozen=True)
class DriveConfig:
    """One synthetic drive: ``route`` ("part1" | "part2"), length, frame rate and size."""

    seed: int = 0
    route: str = "part1"
    minutes: float = 3.0
    fps: float = 15.0
    width: int = 640
    height: int = 360

    def __post_init__(self) -> None:
        if self.route not in ROUTES:
            raise SynthConfigError(f"route {self.route!r}: expected one of {sorted(ROUTES)}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise SynthConfigError(f"seed {self.seed!r}: expected an integer >= 0")
        if not (isinstance(self.minutes, (int, float)) and math.isfinite(self.minutes) and 0 < self.minutes <= 60):
            raise SynthConfigError(f"minutes {self.minutes!r}: expected a number in (0, 60]")
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and 1 <= self.fps <= 120):
            raise SynthConfigError(f"fps {self.fps!r}: expected a number in [1, 120]")
        for name, value, lo in (("width", self.width, 64), ("height", self.height, 36)):
            if not isinstance(value, (int, np.integer)) or value < lo or value > 4096 or value % 2:
                raise SynthConfigError(f"{name} {value!r}: expected an even integer in [{lo}, 4096]")

    @property
    def n_frames(self) -> int:
        """Frames in the drive: minutes * 60 * fps, rounded."""
        return max(1, int(round(self.minutes * 60.0 * self.fps)))


@dataclass
class Drive:
    """A synthetic drive in memory: truth per frame, the car's path, the driver's anchors.

    Frames are rendered on demand (a 3-minute drive at 640x360 would be 1.9 GB): ``frame(k)``,
    ``frames()`` or ``frames_array()``. Rendering is deterministic: the same config gives the
    same pixels.
    """

    config: DriveConfig
    world: World
    anchors: list[Anchor]
    _renderer: Renderer | None = field(default=None, repr=False)

    @property
    def n_frames(self) -> int:
        """Frames in the drive."""
        return self.world.n_frames

    @property
    def fps(self) -> float:
        """Frame rate."""
        return self.config.fps

    @property
    def codes(self) -> tuple[str, ...]:
        """Category codes that ``label_index`` indexes: ("SR", "TR", "AT")."""
        return CODES

    @property
    def label_index(self) -> np.ndarray:
        """Truth per frame as an index into ``codes`` (int64)."""
        return self.world.labels

    @property
    def labels(self) -> list[str]:
        """Truth per frame as category codes."""
        return [CODES[i] for i in self.world.labels]

    @property
    def heading_deg(self) -> np.ndarray:
        """Heading per frame in degrees, wrapped to (-180, 180]."""
        deg = np.rad2deg(self.world.kin.heading)
        return -((-deg + 180.0) % 360.0 - 180.0)

    def renderer(self) -> Renderer:
        """The frame renderer (built on first use: it bakes the ground texture, about a second)."""
        if self._renderer is None:
            self._renderer = Renderer(self.world, self.config.width, self.config.height)
        return self._renderer

    def frame(self, k: int) -> np.ndarray:
        """RGB frame ``k`` (height, width, 3) uint8."""
        return self.renderer().render(k)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Frames ``start`` .. ``stop - 1`` in order."""
        stop = self.n_frames if stop is None else stop
        if not 0 <= start <= stop <= self.n_frames:
            raise ValueError(f"frames {start}..{stop}: expected 0 <= start <= stop <= {self.n_frames}")
        for k in range(start, stop):
            yield self.frame(k)

    def frames_array(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Frames ``start`` .. ``stop - 1`` stacked as (N, height, width, 3) uint8."""
        stop = self.n_frames if stop is None else stop
        out = np.empty((stop - start, self.config.height, self.config.width, 3), dtype=np.uint8)
        for i, img in enumerate(self.frames(start, stop)):
            out[i] = img
        return out

    def anchor_set(self, name: str) -> AnchorSet:
        """The driver's anchors as a scenemark anchor set (no fingerprint, no typical frames)."""
        return AnchorSet(VideoInfo(name=f"{name}.mp4", frames=self.n_frames, fps=float(self.fps), fingerprint=None),
                         list(DEFAULT_CATEGORIES), list(self.anchors), {})

    def truth_csv(self) -> str:
        """``frame,label,x,y,heading_deg,speed_mps`` per frame."""
        kin = self.world.kin
        heading = self.heading_deg
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["frame", "label", "x", "y", "heading_deg", "speed_mps"])
        for k, code in enumerate(self.labels):
            w.writerow([k, code, f"{kin.x[k]:.3f}", f"{kin.y[k]:.3f}", f"{heading[k]:.3f}", f"{kin.speed[k]:.3f}"])
        return buf.getvalue()

    def trajectory_csv(self) -> str:
        """``frame,x,y`` in metres per frame (integrated from speed and heading)."""
        kin = self.world.kin
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["frame", "x", "y"])
        for k in range(self.n_frames):
            w.writerow([k, f"{kin.x[k]:.3f}", f"{kin.y[k]:.3f}"])
        return buf.getvalue()


def render_drive(config: DriveConfig) -> Drive:
    """Plan and build a drive (road, traffic, truth, anchors); frames render on demand."""
    if not isinstance(config, DriveConfig):
        raise SynthConfigError(f"config: expected a DriveConfig, got {type(config).__name__}")
    seed = np.random.SeedSequence([int(config.seed), _ROUTE_SALT[config.route]])
    world_seed, driver_seed = seed.spawn(2)
    zones = tuple(ZONE_STYLES[k] for k in ROUTES[config.route])
    world = build_world(world_seed, zones, config.n_frames, float(config.fps))
    truth_segments = segments_from_anchors(anchors_from_labels(world.labels, CODES), world.n_frames)
    anchors = driver_anchors(np.random.default_rng(driver_seed), truth_segments, float(config.fps))
    return Drive(config=config, world=world, anchors=anchors)


def write_drive(drive_or_config: Drive | DriveConfig, outdir: str | Path, name: str | None = None,
                progress: Progress | None = None) -> dict[str, Path]:
    """Write ``NAME.mp4``, ``NAME.truth.csv``, ``NAME.trajectory.csv``, ``NAME.anchors.json``.

    ``name`` defaults to the route ("part1"). Returns the paths keyed video/truth/trajectory/anchors.
    """
    drive = drive_or_config if isinstance(drive_or_config, Drive) else render_drive(drive_or_config)
    name = drive.config.route if name is None else name
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise SynthConfigError(f"drive name {name!r}: expected a plain file name without '/'")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "video": out / f"{name}.mp4",
        "truth": out / f"{name}.truth.csv",
        "trajectory": out / f"{name}.trajectory.csv",
        "anchors": out / f"{name}.anchors.json",
    }
    total = drive.n_frames

    def frames() -> Iterator[np.ndarray]:
        for k, img in enumerate(drive.frames()):
            yield img
            if progress is not None and ((k + 1) % 30 == 0 or k + 1 == total):
                progress(name, k + 1, total)

    written = write_h264(paths["video"], frames(), drive.fps, preset=VIDEO_PRESET, crf=VIDEO_CRF)
    if written != total:
        raise RuntimeError(f"{paths['video']}: wrote {written} frames, expected {total}")
    paths["truth"].write_text(drive.truth_csv())
    paths["trajectory"].write_text(drive.trajectory_csv())
    paths["anchors"].write_text(anchor_set_to_json(drive.anchor_set(name)))
    return paths


def demo_configs(seed: int = 0, minutes: float = 3.0, width: int = 640, height: int = 360,
                 fps: float = 15.0) -> list[DriveConfig]:
    """The two default drives: part1 (training, with anchors) and part2 (new route, same city)."""
    return [DriveConfig(seed=seed, route=r, minutes=minutes, fps=fps, width=width, height=height) for r in ROUTES]


def generate_demo(outdir: str | Path, seed: int = 0, minutes: float = 3.0, progress: Progress | None = None,
                  workers: int | None = None) -> dict[str, dict[str, Path]]:
    """Write both default drives to ``outdir``; returns {"part1": paths, "part2": paths}.

    The drives are independent, so with two or more cores each is rendered and encoded in its own
    process (``workers``: default min(2, cores); 1 writes them one after the other in this one).
    ``progress(name, done, total)`` is called in the caller's thread.
    """
    configs = demo_configs(seed, minutes)
    if workers is None:
        workers = min(len(configs), os.cpu_count() or 1)
    if workers <= 1:
        return {cfg.route: write_drive(cfg, outdir, cfg.route, progress) for cfg in configs}
    Path(outdir).mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Path]] = {}
    for start in range(0, len(configs), workers):
        results.update(_write_in_subprocesses(configs[start : start + workers], Path(outdir), progress))
    return {cfg.route: results[cfg.route] for cfg in configs}


def _write_in_subprocesses(configs: list[DriveConfig], outdir: Path, progress: Progress | None) -> dict[str, dict[str, Path]]:
    """Run ``python -m annotator.synth.worker`` per config (a fresh interpreter: nothing of the
    caller's threads or main module is inherited) and relay its progress lines."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    lines: queue_module.Queue = queue_module.Queue()
    procs = []
    for cfg in configs:
        err = tempfile.TemporaryFile()
        proc = subprocess.Popen(
            [sys.executable, "-m", "annotator.synth.worker", json.dumps(dataclasses.asdict(cfg)), str(outdir)],
            stdout=subprocess.PIPE, stderr=err, text=True, env=env)
        reader = threading.Thread(target=_relay, args=(cfg.route, proc, lines), daemon=True)
        reader.start()
        procs.append((cfg, proc, err, reader))
    results: dict[str, dict[str, Path]] = {}
    finished = 0
    while finished < len(procs):
        route, line = lines.get()
        if line is None:
            finished += 1
        elif line.startswith("progress ") and progress is not None:
            _, name, done, total = line.split()
            progress(name, int(done), int(total))
        elif line.startswith("done "):
            results[route] = {k: Path(v) for k, v in json.loads(line[5:]).items()}
    failures = []
    for cfg, proc, err, reader in procs:
        proc.wait()
        reader.join()
        err.seek(0)
        tail = err.read().decode(errors="replace")[-2000:]
        err.close()
        if proc.returncode != 0 or cfg.route not in results:
            failures.append(f"{cfg.route}: exit status {proc.returncode}\n{tail}")
    if failures:
        raise RuntimeError("synthetic drive generation failed:\n" + "\n".join(failures))
    return results


def _relay(route: str, proc: subprocess.Popen, lines: queue_module.Queue) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.put((route, line.strip()))
    lines.put((route, None))


def label_shares(labels: Sequence[str] | np.ndarray) -> dict[str, float]:
    """Share of frames per category code."""
    labels = list(labels)
    n = max(1, len(labels))
    return {c: sum(1 for x in labels if x == c) / n for c in CODES}
