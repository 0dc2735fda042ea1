"""A shared annotator for tests: a small video, two annotators, viser on loopback behind the login
proxy, and bench/load.py's wire client (viser's protocol as a page speaks it)."""

from __future__ import annotations

import importlib.util
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.share import ShareServer
from server.web.app import AnnotatorApp, start_server
from server.web.identity import Identities
from store import Store, Video, open_store
from tests.test_video import write_barcode_video

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_load", ROOT / "bench" / "load.py")
load = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = load  # its dataclasses look their module up there
_spec.loader.exec_module(load)
WireClient = load.WireClient
update_message = load.update_message
encode = load.encode


@dataclass
class Shared:
    """Everything of one shared server, for a test."""

    app: AnnotatorApp
    store: Store
    video: Video
    identities: Identities
    front: ShareServer
    tokens: dict[str, str]

    @property
    def proxy_ws(self) -> str:
        return f"ws://127.0.0.1:{self.front.port}/"

    @property
    def viser_ws(self) -> str:
        return f"ws://127.0.0.1:{self.app.server.get_port()}/"

    @property
    def proxy_http(self) -> str:
        return f"http://127.0.0.1:{self.front.port}"


@contextmanager
def shared_server(tmp_path: Path, frames: int = 60, users: tuple[str, ...] = ("ana", "bo"), **app_options) -> Iterator[Shared]:
    """Start the annotator as ``serve --share`` does (viser on loopback, the proxy in front)."""
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", frames))
    tokens = {name: store.add_user(name)[1] for name in users}
    identities = Identities()
    server = start_server("127.0.0.1", 0, identities)
    app = AnnotatorApp.start(store, data, result.video, result.cache, server=server, identities=identities,
                             **{"background_jobs": False, **app_options})
    front = ShareServer.start(data.db, identities.tickets, server.get_port(), "127.0.0.1", 0)
    try:
        yield Shared(app, store, result.video, identities, front, tokens)
    finally:
        front.stop()
        app.close()
        store.close()


def session_of(app: AnnotatorApp, author: str):
    """The one session whose browser logged in as ``author``."""
    found = [s for s in app.sessions.values() if s.author == author]
    return found[0] if len(found) == 1 else None
