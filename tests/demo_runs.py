"""A preset trained on the generated demo's part I, and the demo's per-frame truth, for the
pipeline and transfer tests."""

from __future__ import annotations

import contextlib
import csv
from pathlib import Path
from typing import Iterator

import numpy as np

from server.runs import pipeline
from server.runs.demo import prepare_demo
from server.runs.paths import DataDir
from store import open_store


@contextlib.contextmanager
def demo_run(folder: Path, preset: str, minutes: float, seed: int, **settings) -> Iterator[tuple]:
    """(store, data, part1, part2, outcome): ``preset`` with ``settings`` run on part I; the store closes after."""
    data = DataDir(folder / "scenemark.db")
    store = open_store(data.db)
    try:
        part1, part2 = prepare_demo(store, data, minutes=minutes, seed=seed)
        config = pipeline.train_config_for(preset, part1.video.fps, **settings)
        run = pipeline.create_training_run(store, part1.video, preset, config, pipeline.profile_config_for(preset))
        yield store, data, part1, part2, pipeline.execute_run(store, data, run.id)
    finally:
        store.close()


def demo_truth(data: DataDir, name: str, codes: list[str]) -> np.ndarray:
    """The true category index of every frame of demo part ``name`` ("part1" or "part2")."""
    with open(data.demo / f"{name}.truth.csv", newline="") as f:
        return np.asarray([codes.index(r["label"]) for r in csv.DictReader(f)])
