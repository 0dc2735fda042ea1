"""The transfer preset's features, computed while the driver anchors (``scenemark features`` in a
low-priority process of its own).

A transfer run's first Train press on a video spends most of its time computing the backbone's
features of every frame (about 60 s for the 3-minute demo on 2 cores); every later press reads
them from the cache in seconds. The page starts that pass as soon as it shows a video, so the
first press finds them too. A training worker that starts while the pass is still running waits
for it (``pipeline.features_lock``) instead of computing the same features a second time; a run
without the lane ahead waits only for the frame's features, which the pass computes first.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from store import Video

from . import pipeline
from .jobs import WORKER_NICE, start_in_project
from .paths import DataDir

log = logging.getLogger("scenemark.prefetch")


@dataclass
class FeaturePrefetch:
    """At most one background ``scenemark features`` process, for the video the page shows."""

    data: DataDir
    python: str = sys.executable
    nice: int = WORKER_NICE
    _child: subprocess.Popen | None = field(default=None, repr=False)
    video_id: int | None = None  # the video of the process started last

    def start(self, video: Video, ahead: bool = True) -> bool:
        """Compute ``video``'s features in the background unless they are cached (``ahead``: the
        lane ahead's too); stops a pass still running for another video. True when one started."""
        if self.running() and self.video_id == video.id:
            return False
        self.stop()
        if pipeline.features_cached(self.data, video, ahead):
            return False
        command = [self.python, "-m", "server.cli", "features", str(video.id), "--db", os.path.abspath(self.data.db),
                   "--nice", str(self.nice), *([] if ahead else ["--frame-alone"])]
        try:
            self._child = start_in_project(command, log_path_of(self.data, video))
        except OSError as exc:  # the first Train press computes them instead
            log.warning("could not start the features pass of video %d: %s", video.id, exc)
            return False
        self.video_id = video.id
        return True

    def running(self) -> bool:
        """Whether the process started last is still computing."""
        return self._child is not None and self._child.poll() is None

    def wait(self, timeout: float | None = None) -> int | None:
        """The exit status of the process started last (None if none was started)."""
        return None if self._child is None else self._child.wait(timeout)

    def stop(self) -> None:
        """End the running pass, if any (its lock goes with it; nothing half-written is kept:
        the features files are written atomically)."""
        child, self._child = self._child, None
        if child is None or child.poll() is not None:
            return
        child.terminate()
        try:
            child.wait(5.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def log_path_of(data: DataDir, video: Video) -> Path:
    """Where the pass for ``video`` writes its output."""
    return data.cache / video.fingerprint / "features.log"
