"""Where scenemark keeps its data: one folder holding the database, frame caches and runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

DEFAULT_DB = Path("scenemark-data") / "scenemark.db"


@dataclass(frozen=True)
class DataDir:
    """The data folder of one database: ``scenemark.db`` beside ``cache/``, ``runs/`` and ``demo/``."""

    db: Path

    @property
    def root(self) -> Path:
        return self.db.parent

    @property
    def cache(self) -> Path:
        """Frame caches, one folder per video fingerprint."""
        return self.root / "cache"

    @property
    def runs(self) -> Path:
        """Checkpoints and embeddings, one folder per training run."""
        return self.root / "runs"

    @property
    def demo(self) -> Path:
        """The generated synthetic demo drives."""
        return self.root / "demo"

    def run_dir(self, run_id: int) -> Path:
        return self.runs / f"run-{run_id:04d}"
