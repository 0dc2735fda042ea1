"""Child process of tests/test_crash.py: a burst of page actions, each acknowledged after it returns.

Runs the annotator in-process (a real viser server, one session driven through the same methods the
page's handlers call; verdicts through the review hub the FN/AG buttons use) over an existing
store and prints ``ack <op> <frame> <value>`` after every action returns, i.e. after its commit. The parent SIGKILLs this process at a random point.

    python tests/crash_writer.py DB VIDEO_ID SEED
"""

from __future__ import annotations

import random
import sys
from pathlib import Path
from typing import Iterator

if __name__ == "__main__":  # run as a script: make the repository importable (not when the test imports it)
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from annotator.media.framecache import open_cache  # noqa: E402
from server.runs.paths import DataDir  # noqa: E402
from server.web.app import AnnotatorApp  # noqa: E402
from store import open_store  # noqa: E402

CODES = ("SR", "TR", "AT")


def actions(seed: int, n_frames: int) -> Iterator[tuple[str, int, str]]:
    """The burst, (kind, frame, value) after (kind, frame, value): the same sequence for a seed, so
    the parent can tell which action was in flight when it killed the child."""
    rng = random.Random(seed)
    while True:
        frame = rng.randrange(n_frames)
        kind = rng.random()
        if kind < 0.6:
            yield "anchor", frame, rng.choice(CODES)
        elif kind < 0.75:
            yield "typical", frame, rng.choice(CODES)
        else:
            yield "verdict", frame, rng.choice(("FN", "AG"))


def main() -> None:
    db, video_id, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    data = DataDir(db)
    store = open_store(db)
    video = store.get_video(video_id)
    app = AnnotatorApp.start(store, data, video, open_cache(data.cache, video.fingerprint), port=0, per_client=False)
    session = app.open_session(app.server.gui, None)
    run_id = store.list_runs(video.id)[0].id
    print("ready", flush=True)
    for i, (kind, frame, value) in enumerate(actions(seed, video.frame_count)):
        session.seek(frame)
        if kind == "anchor":
            session.panels["anchors"].drop_anchor(value)
        elif kind == "typical":
            session.panels["anchors"].handles.category.value = value
            session.panels["anchors"].set_typical_here()
        else:
            # The review panel's own verdict path (what its FN/AG buttons call once a span is chosen).
            app.review.set_verdict(run_id, video.id, (frame, frame), value, f"note {i}", session.author)
        print(f"ack {kind} {frame} {value}", flush=True)

if __name__ == "__main__":
    main()
