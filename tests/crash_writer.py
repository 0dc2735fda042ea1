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

sys.path[0] = str(Path(__file__).resolve().parents[1])

from annotator.framecache import open_cache  # noqa: E402
from server.app import AnnotatorApp  # noqa: E402
from server.paths import DataDir  # noqa: E402
from store import open_store  # noqa: E402

CODES = ("SR", "TR", "AT")


def main() -> None:
    db, video_id, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    data = DataDir(db)
    store = open_store(db)
    video = store.get_video(video_id)
    app = AnnotatorApp.start(store, data, video, open_cache(data.cache, video.fingerprint), port=0, per_client=False)
    session = app.open_session(app.server.gui, None)
    run_id = store.list_runs(video.id)[0].id
    rng = random.Random(seed)
    print("ready", flush=True)
    for i in range(100_000):
        frame = rng.randrange(video.frame_count)
        kind = rng.random()
        session.seek(frame)
        if kind < 0.6:
            code = rng.choice(CODES)
            session.drop_anchor(code)
            print(f"ack anchor {frame} {code}", flush=True)
        elif kind < 0.75:
            code = rng.choice(CODES)
            session.handles["category"].value = code
            session.set_typical_here()
            print(f"ack typical {frame} {code}", flush=True)
        else:
            verdict = rng.choice(("FN", "AG"))
            # The review panel's own verdict path (what its FN/AG buttons call once a span is chosen).
            app.review.set_verdict(run_id, video.id, (frame, frame), verdict, f"note {i}")
            print(f"ack verdict {frame} {verdict}", flush=True)


if __name__ == "__main__":
    main()
