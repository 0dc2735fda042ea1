"""Nothing acknowledged is lost: SIGKILL the annotator in the middle of a burst of writes, restart,
and find every acknowledged write, with ``PRAGMA integrity_check`` ok, at many kill points.

The child (tests/crash_writer.py) drives the page's own action methods; it prints an ack only after
an action returned, i.e. after its transaction committed. At most one action is in flight when the
kill lands, so the stored state is the acked state, or the acked state plus that one action.
``SCENEMARK_KILL_POINTS`` sets how many kill points to try (default 12).
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from itertools import islice
from pathlib import Path

import pytest

from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import open_store
from tests.crash_writer import actions
from tests.test_video import write_barcode_video

WRITER = Path(__file__).with_name("crash_writer.py")
KILL_POINTS = int(os.environ.get("SCENEMARK_KILL_POINTS", "12"))
N = 120


def apply(state: dict, op: tuple[str, int, str]) -> dict:
    kind, frame, value = op
    out = {k: dict(v) for k, v in state.items()}
    if kind == "anchor":
        out["anchors"][frame] = value
    elif kind == "typical":
        out["typical"][value] = frame
    else:
        out["verdicts"][frame] = value
    return out


def stored_state(db: Path, video_id: int, run_id: int) -> dict:
    with open_store(db) as store:
        return {
            "anchors": {a.frame: a.label for a in store.anchors(video_id)},
            "typical": dict(store.typical_frames(video_id)),
            "verdicts": {v.start_frame: v.verdict for v in store.verdicts(run_id, video_id)},
        }


@pytest.mark.slow
def test_every_acknowledged_write_survives_sigkill(tmp_path):
    data = DataDir(tmp_path / "data" / "scenemark.db")
    with open_store(data.db) as store:
        video = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", N)).video
        run = store.create_run(video.id, "fast", {"steps": 1})  # verdicts belong to a run
        store.update_run(run.id, status="running")
        store.update_run(run.id, status="done")
    rng = random.Random(7)
    expected = {"anchors": {}, "typical": {}, "verdicts": {}}
    total_acked = 0
    for point in range(KILL_POINTS):
        child = subprocess.Popen(
            [sys.executable, str(WRITER), str(data.db), str(video.id), str(point)],
            stdout=subprocess.PIPE, text=True, cwd=WRITER.parents[1],
        )
        for line in child.stdout:  # viser prints its banner first
            if line.strip() == "ready":
                break
        kill_after = rng.randrange(1, 120)
        acked = []
        for line in child.stdout:
            if not line.startswith("ack "):
                continue
            _, kind, frame, value = line.split()
            acked.append((kind, int(frame), value))
            if len(acked) == kill_after:
                time.sleep(rng.random() * 0.005)  # land inside the next write, or between writes
                break
        child.send_signal(signal.SIGKILL)
        # Read the rest through the same buffered file: communicate(timeout=...) reads the raw pipe and
        # would drop lines the iteration above had already buffered.
        rest = child.stdout.read()
        child.wait(timeout=30)
        # Acks the child managed to print before dying count too.
        for line in rest.splitlines():
            if not line.startswith("ack "):
                continue
            _, kind, frame, value = line.split()
            acked.append((kind, int(frame), value))
        assert child.returncode == -signal.SIGKILL
        for op in acked:
            expected = apply(expected, op)
        total_acked += len(acked)

        with sqlite3.connect(data.db) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        found = stored_state(data.db, video.id, run.id)
        if found != expected:
            # The one action in flight may have committed without its ack reaching us: replay the
            # child's next action (same seed, same sequence) and accept that state only.
            in_flight = next(islice(actions(point, video.frame_count), len(acked), None))
            want = apply(expected, in_flight)
            diff = {k: {f: (want[k].get(f), found[k].get(f)) for f in set(want[k]) | set(found[k]) if want[k].get(f) != found[k].get(f)} for k in want}
            assert found == want, f"kill point {point}: acknowledged writes missing or extra: {diff}, in flight {in_flight}"
            expected = found
    print(f"{KILL_POINTS} kill points, {total_acked} acknowledged writes, all found")
