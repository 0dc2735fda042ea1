"""The demo: two synthetic drives (part I with the simulated driver's anchors, part II new) ingested."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tqdm import tqdm

from annotator.synth.drive import generate_demo
from store import Store

from .ingest import IngestResult, ingest
from .paths import DataDir


def demo_files(data: DataDir, minutes: float, seed: int) -> dict[str, dict[str, Path]]:
    """The demo drives under ``data.demo``, rendered only when missing or made with other settings."""
    marker = data.demo / "demo.json"
    wanted = {"seed": seed, "minutes": minutes}
    if marker.exists():
        saved = json.loads(marker.read_text())
        paths = {part: {k: Path(v) for k, v in files.items()} for part, files in saved["paths"].items()}
        if saved.get("settings") == wanted and all(p.exists() for files in paths.values() for p in files.values()):
            return paths
    paths = render_drives(data.demo, seed=seed, minutes=minutes)
    marker.write_text(json.dumps({"settings": wanted, "paths": {p: {k: str(v) for k, v in f.items()} for p, f in paths.items()}}, indent=2))
    return paths


def render_drives(outdir: Path, seed: int, minutes: float) -> dict[str, dict[str, Path]]:
    """``generate_demo`` with one progress bar per drive on stderr."""
    bars: dict[str, tqdm] = {}

    def progress(name: str, done: int, total: int) -> None:
        if name not in bars:
            bars[name] = tqdm(desc=f"rendering {name}", total=total, unit="frame", leave=False, file=sys.stderr)
        bars[name].update(done - bars[name].n)

    try:
        return generate_demo(outdir, seed=seed, minutes=minutes, progress=progress)
    finally:
        for bar in bars.values():
            bar.close()


def prepare_demo(store: Store, data: DataDir, minutes: float = 3.0, seed: int = 0) -> list[IngestResult]:
    """Render (if needed) and ingest both demo drives with their anchors and trajectories."""
    results = []
    for part, files in demo_files(data, minutes, seed).items():
        with tqdm(desc=f"caching {part}", unit="frame", leave=False, file=sys.stderr) as bar:
            def update(done: int, total: int | None, bar=bar) -> None:
                bar.total = total
                bar.update(done - bar.n)

            results.append(
                ingest(
                    store, data, files["video"], trajectory=files["trajectory"], anchors=files["anchors"],
                    trajectory_source="synthetic", author="simulated driver", progress=update,
                )
            )
    return results


def describe(results: list[IngestResult]) -> str:
    lines = ["demo ready:"]
    for r in results:
        v = r.video
        lines.append(f"  video {v.id}: {v.name}  {v.frame_count} frames at {v.fps:g} fps, {r.anchors_imported} anchors, "
                     f"{r.trajectory_points} trajectory points")
    return "\n".join(lines)
