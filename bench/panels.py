"""Benchmark the review panels (issue 16): key press -> page change, and the embedding map of a long run.

On a barcode video of ``--frames`` frames (default 36,924: the pipeline bench's 20-minute drive
at 30 fps; generated once into bench/out/, ingested into bench/out/panels-data/), a run is written
straight into the store as a worker would leave it: labels = the anchors' reference a steady 10
frames late with a flipped span every 1,500 frames, a confidence per frame (low near the flips),
128-d embeddings clustered by label, and profiles. So the doubt queue, the suggested anchors and
the mismatches are those of a long, imperfect run. One app and one websocket client that speaks
viser's protocol (as bench/scrub.py) then measure:

- keys: each review command (V, M, B, Shift+N, R, T, H, I, Shift+I, and Shift+Y followed by Z) is
  triggered as a browser triggers it, a ``CommandTriggerMessage`` over the socket, ``--presses``
  times; latency, on the client, from the send to the arrival of the message that changes the page
  (the Frame slider's new value or range, or the timeline strip's new image). Target p95 <= 100 ms.
  ``--mode inprocess`` calls the command's callbacks on a thread instead, to the handle written.
- map: *Show: Embedding map (PCA)* for the whole run, the time until its points are sent; then
  random slider moves while the map is shown, slider message -> new frame sent (server side, as
  bench/scrub.py). Target p95 <= 50 ms.

    python bench/panels.py            # table
    python bench/panels.py --json     # one JSON object
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from annotator.core.anchors import Anchor, reference_labels  # noqa: E402
from annotator.core.machine import cpu_description, machine_line  # noqa: E402
from server.runs.ingest import ingest  # noqa: E402
from server.runs.paths import DataDir  # noqa: E402
from server.runs.pipeline import embeddings_path  # noqa: E402
from server.web.app import AnnotatorApp  # noqa: E402
from server.web.gui import fire_command, handle_id, last_update_time  # noqa: E402
from server.web.session import ClientSession  # noqa: E402
from server.web.trajectory_view import VIEWS  # noqa: E402
from store import Store, open_store  # noqa: E402

OUT_DIR = ROOT / "bench" / "out"
KEY_P95_TARGET_MS = 100.0
MAP_SCRUB_P95_TARGET_MS = 50.0
CODES = ("SR", "TR", "AT")
ANCHOR_EVERY = 300  # frames between anchors: 123 anchors on the default drive
LAG = 10  # frames the fake run's changes come after the anchors
FLIP_EVERY, FLIP_LENGTH = 1500, 40  # a wrong span of 40 frames every 1,500
KEYS = (  # (command label, what the page changes: "value" of the slider, its "range", or the "strip")
    ("Next in the doubt queue", "value"),
    ("Next mismatch", "value"),
    ("Previous mismatch", "value"),
    ("Next suggested anchor", "value"),
    ("Nudge anchor 1 frame later", "value"),
    ("Nudge anchor 1 frame earlier", "value"),
    ("Snap anchor to the run's change", "value"),
    ("Zoom in", "range"),
    ("Zoom out", "range"),
)


def barcode_video(frames: int) -> Path:
    """The bench's video (generated on first use): frame k shows the barcode of k."""
    from tests.test_video import write_barcode_video

    path = OUT_DIR / f"panels_barcode_{frames}.mp4"
    if not path.is_file():
        OUT_DIR.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".partial.mp4")
        write_barcode_video(partial, frames)
        partial.replace(path)
    return path


def fake_run(store: Store, data: DataDir, video, n: int, seed: int) -> int:
    """A finished run on the video, its files as a worker leaves them (see the module)."""
    rng = np.random.default_rng(seed)
    anchors = store.anchors(video.id)
    ref = reference_labels(anchors, n, list(CODES))
    pred = np.empty(n, np.int64)
    pred[:LAG] = ref[0]
    pred[LAG:] = ref[:-LAG]  # the run changes a steady 10 frames after the driver
    confidence = np.full(n, 0.9)
    for start in range(FLIP_EVERY // 2, n - FLIP_LENGTH, FLIP_EVERY):
        pred[start : start + FLIP_LENGTH] = (pred[start] + 1) % len(CODES)
        confidence[start - 20 : start + FLIP_LENGTH + 20] = 0.35
    centres = rng.normal(size=(len(CODES), 128))
    z = (centres[pred] + rng.normal(scale=1.5, size=(n, 128))).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    run = store.create_run(video.id, "fast", {"train": {}, "profile": {}}, anchor_revision=store.anchor_revision(video.id))
    data.run_dir(run.id).mkdir(parents=True, exist_ok=True)
    np.save(embeddings_path(data, run.id, video.id), z)
    bins = 32
    np.savez(data.run_dir(run.id) / "profiles.npz", profiles=np.eye(len(CODES), bins) * 0.5 + 0.01, codes=np.asarray(CODES),
             bins=bins, sigma=1.0, typical_frames=np.asarray([0, ANCHOR_EVERY, 2 * ANCHOR_EVERY]),
             auto_chosen=np.asarray([True] * len(CODES)))
    divergences = np.full((n, len(CODES)), 0.3)
    divergences[np.arange(n), pred] = 0.1
    store.put_predictions(run.id, video.id, pred, divergences, codes=list(CODES), confidence=confidence)
    store.update_run(run.id, status="running")
    store.update_run(run.id, status="done", metrics={"losses": [2.0, 1.0]})
    return run.id


class Client:
    """A websocket client speaking viser's protocol: sends the first camera message, then records
    when each message it is sent arrives (perf_counter, message type, uuid, updated keys)."""

    def __init__(self, port: int):
        self.socket = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.arrivals: list[tuple[float, str, str | None, tuple[str, ...]]] = []
        self._cond = threading.Condition()
        self._zstd = zstandard.ZstdDecompressor()
        threading.Thread(target=self._receive, daemon=True).start()
        self.send(_messages.ViewerCameraMessage((1.0, 0, 0, 0), (0, 0, 1.0), 1.0, 0.01, 100.0, 950, 816, (0, 0, 0),
                                                (0, 0, 1.0)))

    def _receive(self) -> None:
        try:
            while True:
                raw = self.socket.recv()
                at = time.perf_counter()
                size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                doc = msgspec.msgpack.decode(self._zstd.decompress(raw[16 : 16 + compressed], max_output_size=size))
                with self._cond:
                    for m in doc["messages"]:
                        updates = m.get("updates") if isinstance(m.get("updates"), dict) else {}
                        self.arrivals.append((at, m.get("type", ""), m.get("uuid"), tuple(updates)))
                    self._cond.notify_all()
        except Exception:  # closed at the end of the run
            return

    def send(self, message: _messages.Message) -> float:
        """Send one viser message; returns perf_counter just before the send."""
        at = time.perf_counter()
        self.socket.send(msgspec.msgpack.encode(message.as_serializable_dict()))
        return at

    def wait(self, after: int, match, timeout: float = 5.0) -> float | None:
        """perf_counter of the first arrival at index >= ``after`` that ``match``es (None: none in time)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for entry in self.arrivals[after:]:
                    if match(entry):
                        return entry[0]
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def close(self) -> None:
        self.socket.close()


def percentiles(ms: list[float]) -> dict:
    values = np.asarray(ms, np.float64)
    if values.size == 0:
        return {"n": 0}
    return {"n": int(values.size), "p50": round(float(np.percentile(values, 50)), 1),
            "p95": round(float(np.percentile(values, 95)), 1), "max": round(float(values.max()), 1)}


def page_change(session: ClientSession, what: str):
    """A matcher for the client's arrivals: the message that shows the effect of a key."""
    slider, strip = handle_id(session.player.slider), session.player.timeline._impl.uuid
    if what == "strip":
        return lambda e: e[1] == "GuiUpdateMessage" and e[2] == strip
    wanted = "value" if what == "value" else "max"
    return lambda e: e[1] == "GuiUpdateMessage" and e[2] == slider and wanted in e[3]


def press_websocket(client: Client, session: ClientSession, label: str, what: str) -> float | None:
    """Trigger a command over the socket; ms until the page's change arrives (None: no change)."""
    after = len(client.arrivals)
    sent = client.send(_messages.CommandTriggerMessage(session.commands[label]._impl.uuid))
    arrived = client.wait(after, page_change(session, what), timeout=3.0)
    session.wait_listeners()
    return None if arrived is None else (arrived - sent) * 1000


def press_inprocess(session: ClientSession, label: str, what: str) -> float | None:
    """Call a command's callbacks on a thread (as viser's pool does); ms until the handle is written."""
    handle = session.player.timeline if what == "strip" else session.player.slider
    field = "_data" if what == "strip" else "value" if what == "value" else "max"  # the strip: its encoded bytes
    before = getattr(handle, field)
    started = time.perf_counter()
    threading.Thread(target=lambda: fire_command(session.commands[label])).start()
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        if getattr(handle, field) != before:
            ms = (time.perf_counter() - started) * 1000
            session.wait_listeners()
            return ms
        time.sleep(0.0005)
    session.wait_listeners()
    return None


def run(frames: int, presses: int, moves: int, seed: int, mode: str) -> dict:
    """The whole bench on one app; the figures as a dict."""
    video_path = barcode_video(frames)
    data = DataDir(OUT_DIR / "panels-data" / "panels.db")
    shutil.rmtree(data.root, ignore_errors=True)
    data.root.mkdir(parents=True, exist_ok=True)
    store = open_store(data.db)
    started = time.perf_counter()
    video = ingest(store, data, video_path).video
    ingest_s = time.perf_counter() - started
    n = video.frame_count
    store.replace_anchors(video.id, [Anchor(k, CODES[i % 3]) for i, k in enumerate(range(0, n, ANCHOR_EVERY))], None,
                          "bench")
    run_id = fake_run(store, data, video, n, seed)
    from server.runs.pipeline import video_cache

    app = AnnotatorApp.start(store, data, video, video_cache(data, video), port=0)
    client = Client(app.server.get_port()) if mode == "websocket" else None
    try:
        deadline = time.monotonic() + 30
        while not app.sessions and time.monotonic() < deadline:
            time.sleep(0.01)
        session = next(iter(app.sessions.values())) if app.sessions else app.open_session(app.server.gui, None)
        session.wait_listeners()
        panel = session.panels["review"]
        rng = random.Random(seed)
        press = (lambda label, what: press_websocket(client, session, label, what)) if client else \
            (lambda label, what: press_inprocess(session, label, what))
        keys: dict[str, dict] = {}
        for label, what in KEYS:
            ms, missed = [], 0
            for _ in range(presses):
                session.seek(rng.randrange(n))  # a fresh place each time: no press may find nothing to do
                session.wait_listeners()
                if label == "Zoom out":
                    fire_command(session.commands["Zoom in"])
                    session.wait_listeners()
                got = press(label, what)
                if got is None:
                    missed += 1
                else:
                    ms.append(got)
            keys[label] = {**percentiles(ms), "no_change": missed}
        # Accept a suggested anchor, then undo it: each a page change on the strip.
        accept, undo = [], []
        for _ in range(presses):
            fire_command(session.commands["Next suggested anchor"])
            session.wait_listeners()
            got = press("Accept suggested anchor", "strip")
            if got is not None:
                accept.append(got)
            got = press("Undo", "strip")
            if got is not None:
                undo.append(got)
        keys["Accept suggested anchor"] = percentiles(accept)
        keys["Undo"] = percentiles(undo)
        fire_command(session.commands["Whole video"])
        session.wait_listeners()

        # The embedding map of the whole run, then scrubbing while it is shown.
        trajectory = session.panels["trajectory"]
        shown_before = len(client.arrivals) if client else 0
        started = time.perf_counter()
        trajectory.handles.show.value = VIEWS[1]
        map_ms = (time.perf_counter() - started) * 1000
        sent_ms = None
        if client:
            arrived = client.wait(shown_before, lambda e: e[1] == "PointCloudMessage", timeout=30.0)
            sent_ms = None if arrived is None else (arrived - started) * 1000
        slider = session.player.slider
        scrub = []
        for _ in range(moves):
            target = rng.randrange(n)
            before = last_update_time(slider)
            if client:
                client.send(_messages.GuiUpdateMessage(handle_id(slider), {"value": target}))
            else:
                threading.Thread(target=lambda: setattr(slider, "value", target)).start()
            deadline = time.monotonic() + 3.0
            while last_update_time(slider) == before and time.monotonic() < deadline:
                time.sleep(0.0005)
            received = last_update_time(slider)
            session.wait_shown()
            while session.shown_frame != target and time.monotonic() < deadline:
                time.sleep(0.0005)
            scrub.append((time.time() - received) * 1000)
            time.sleep(0.05)  # a dragging browser sends at most one value per ~50 ms
        suggestions = len(panel.suggestions)
        queue = len(panel.data.queue) if panel.data is not None else 0
        spans = len(panel.data.spans) if panel.data is not None else 0
    finally:
        if client:
            client.close()
        app.close()
        store.close()
    key_p95 = max(v.get("p95", 0.0) for v in keys.values())
    return {
        "machine": machine_line(), "cpu": cpu_description(), "mode": mode, "frames": n, "ingest_s": round(ingest_s, 1),
        "run": run_id, "anchors": len(range(0, n, ANCHOR_EVERY)), "mismatch_spans": spans, "queue": queue,
        "suggestions": suggestions, "keys_ms": keys, "worst_key_p95_ms": key_p95,
        "key_target_met": key_p95 <= KEY_P95_TARGET_MS,
        "map": {"points": n, "build_ms": round(map_ms, 1), "sent_ms": None if sent_ms is None else round(sent_ms, 1),
                "scrub_ms": percentiles(scrub)},
        "map_scrub_target_met": bool(scrub) and percentiles(scrub)["p95"] <= MAP_SCRUB_P95_TARGET_MS,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=36924)
    ap.add_argument("--presses", type=int, default=20, help="presses of each key")
    ap.add_argument("--moves", type=int, default=100, help="slider moves while the embedding map is shown")
    ap.add_argument("--mode", choices=("websocket", "inprocess"), default="websocket")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    result = run(args.frames, args.presses, args.moves, args.seed, args.mode)
    if args.json:
        print(json.dumps(result))
        return 0
    print(result["machine"])
    print(f"{result['frames']} frames, {result['anchors']} anchors, {result['mismatch_spans']} mismatch spans, "
          f"{result['queue']} spans in the doubt queue, {result['suggestions']} suggested anchors; mode {result['mode']}")
    print(f"{'key':34s} {'p50 ms':>8s} {'p95 ms':>8s} {'max ms':>8s}")
    for label, s in result["keys_ms"].items():
        if s.get("n"):
            print(f"{label:34s} {s['p50']:8.1f} {s['p95']:8.1f} {s['max']:8.1f}" + (f"  ({s['no_change']} no change)" if s.get("no_change") else ""))
        else:
            print(f"{label:34s} no page change measured")
    ok = "✔" if result["key_target_met"] else "✘"
    print(f"worst key p95 {result['worst_key_p95_ms']:.1f} ms (target <= {KEY_P95_TARGET_MS:g}) {ok}")
    m = result["map"]
    sent = "" if m["sent_ms"] is None else f", points sent after {m['sent_ms']:.0f} ms"
    print(f"embedding map of {m['points']} frames: built in {m['build_ms']:.0f} ms{sent}; slider -> frame while shown "
          f"p50 {m['scrub_ms'].get('p50', float('nan')):.1f} / p95 {m['scrub_ms'].get('p95', float('nan')):.1f} ms "
          f"(target <= {MAP_SCRUB_P95_TARGET_MS:g}) {'✔' if result['map_scrub_target_met'] else '✘'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
