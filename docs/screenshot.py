"""Make docs/scenemark.png: the annotator on a demo drive, in headless chromium.

    python docs/screenshot.py DATA_FOLDER [--frame K] [--out docs/scenemark.png]

DATA_FOLDER holds a scenemark.db with the demo ingested (e.g. `bench/retrain.py --keep DIR`, which
also trains a run, so the review panels and the similarity-coloured trajectory show).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script, its folder is docs/: tests/ lies beside it
    sys.path.insert(0, str(ROOT))

from annotator.media.framecache import open_cache
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from server.web.session import READY_TEXT
from store import open_store
from tests.browser import chromium_page, wait_for_clients


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--frame", type=int, default=1500)
    ap.add_argument("--out", default=str(ROOT / "docs" / "scenemark.png"))
    args = ap.parse_args()
    data = DataDir(Path(args.data) / "scenemark.db")
    store = open_store(data.db)
    video = store.get_video(1)
    app = AnnotatorApp.start(store, data, video, open_cache(data.cache, video.fingerprint), port=0)
    try:
        with chromium_page((1600, 1000)) as page:
            page.goto(app.url)
            page.get_by_text(READY_TEXT).first.wait_for(timeout=60_000)
            wait_for_clients(app.server)
            session = next(iter(app.sessions.values()))
            session.seek(args.frame)
            session.wait_shown()
            time.sleep(4)  # the 3D view renders in software in headless chromium
            page.screenshot(path=args.out)
    finally:
        app.close()
        store.close()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
