"""Load on a shared annotator: N websocket clients editing at a fixed rate, then every ack checked.

One annotator app with its ``--share`` login proxy runs in this process on loopback (``--direct``:
no proxy, the clients talk to viser itself). A second process runs the clients, each a minimal
stand-in for a browser: it logs in with its own user's token, speaks viser's protocol, decodes what
it is sent and finds the widgets by their labels, as the page does. Each client, at ``--rate``
edits a second for ``--seconds`` (then it stops by itself), does one of:

- drop: move the Frame slider to one of its frames, wait until the page shows that frame, press
  "Drop anchor here" SR; the ack is the status line saying "anchored frame F as SR";
- move: choose one of its anchors in the Anchor list, seek elsewhere, press "Move anchor here";
- delete: choose one of its anchors, press "Delete anchor";
- verdict: seek into one of its mismatch spans of the reviewed run (the page selects it), press FN
  or AG.

Client ``i`` uses only frames ``f % N == i`` and spans ``j % N == i``: clients never race on one
anchor, so each knows exactly what the store must hold, and every refusal is an error. All anchors
carry SR and frame 0 holds a fixed SR anchor, so the reference labels (hence the run's mismatch
spans) stay the same whatever the clients do.

Reported: ack latency (the press to the page's status saying it is done) p50/p95/max, seek latency,
edits/s, errors (a refusal, a timeout, a closed connection). Then, with every client gone: every
acknowledged edit must be in the store's history under its client's name, in order, and nothing
else; the final anchors and verdicts are what the clients think; ``PRAGMA integrity_check`` is ok.

``--with-training`` runs ``scenemark train`` (fast preset, many steps) on a second video of the
same database beside the load, and stops it at the end.

    python bench/load.py                          # 10 clients x 5 edits/s x 600 s (the target run)
    python bench/load.py --clients 3 --seconds 20 # the short mode `make test` runs
    python bench/load.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402
import viser  # noqa: E402
import zstandard  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

P95_TARGET_MS = 100.0
ACK_TIMEOUT_S = 10.0
READY_TEXT = "scenemark ready"  # = server.web.session.READY_TEXT (the client process imports nothing of the app)
CODES = ("SR", "TR", "AT")
MARKDOWN = "_markdown"  # a markdown widget's text on the wire (its content, images inlined)
BINS = 50

# ----------------------------------------------------------------------------- the wire


def camera_message() -> dict:
    """The first message a page sends (viser registers a client only after it)."""
    return {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 1.0), "fov": 1.0,
            "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280, "look_at": (0.0, 0.0, 0.0),
            "up_direction": (0.0, 0.0, 1.0)}


def encode(message: dict) -> bytes:
    """A client->server viser message (a msgpack map with its ``type``)."""
    return msgspec.msgpack.encode(message)


def update_message(uuid: str, **updates: Any) -> bytes:
    """What the page sends when a widget changes: a slider's value, a button press (value True), a
    button group's option, a dropdown's choice."""
    return encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})


_decompressor = threading.local()


def decode_frame(raw: bytes) -> list[dict]:
    """The messages of one server->client websocket message (viser's layout: two little-endian
    uint64 sizes, zstd-compressed msgpack, then binary buffers the messages point into)."""
    size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    if not hasattr(_decompressor, "d"):
        _decompressor.d = zstandard.ZstdDecompressor()
    inner = msgspec.msgpack.decode(_decompressor.d.decompress(raw[16:16 + compressed], max_output_size=size))
    return inner["messages"]


@dataclass
class Widget:
    """What a client knows of one GUI element: its type, label and latest value/content."""

    uuid: str
    type: str
    label: str | None
    value: Any = None
    content: str | None = None  # a markdown widget's text


class WireClient:
    """One browser stand-in on viser's websocket (through the login proxy or straight to viser).

    A reader thread decodes every message, keeps each widget's latest value and content, and
    records every value/content update in order (``seq``); ``wait_update`` waits for one after a
    given ``seq`` that satisfies a predicate. ``closed`` says whether (and how) the server ended it.
    """

    def __init__(self, url: str, token: str | None = None, headers: dict[str, str] | None = None,
                 keep_updates: int = 4096, send_camera: bool = True) -> None:
        extra = dict(headers or {})
        if token is not None:
            extra["Cookie"] = f"scenemark_token={token}"
        self.socket = connect(url, subprotocols=[f"viser-v{viser.__version__}"], additional_headers=extra,
                              max_size=None, open_timeout=10)
        self.widgets: dict[str, Widget] = {}
        self.updates: deque[tuple[int, float, str, dict]] = deque(maxlen=keep_updates)
        self.seq = 0
        self.received_messages = 0
        self.closed: str | None = None
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if send_camera:
            try:
                self.send(encode(camera_message()))
            except ConnectionClosed:  # refused at once (no login): ``closed`` says how
                pass

    def _read(self) -> None:
        try:
            while True:
                raw = self.socket.recv()
                now = time.monotonic()
                messages = decode_frame(raw)
                with self._cond:
                    for m in messages:
                        self._apply(m, now)
                    self._cond.notify_all()
        except Exception as exc:  # the server closed it, or this side did
            with self._cond:
                rcvd = self.socket.protocol.close_rcvd
                self.closed = f"{type(exc).__name__}: {exc}" if rcvd is None else f"{rcvd.code} {rcvd.reason}"
                self._cond.notify_all()

    def _apply(self, m: dict, now: float) -> None:
        self.received_messages += 1
        kind, uuid = m.get("type", ""), m.get("uuid")
        if not isinstance(uuid, str):
            return
        if kind == "GuiUpdateMessage":
            widget = self.widgets.get(uuid)
            updates = m.get("updates") or {}
            if widget is not None:
                if "value" in updates:
                    widget.value = updates["value"]
                if MARKDOWN in updates:
                    widget.content = updates[MARKDOWN]
            if "value" in updates or MARKDOWN in updates:
                self.seq += 1
                self.updates.append((self.seq, now, uuid, updates))
        elif kind == "GuiRemoveMessage":
            self.widgets.pop(uuid, None)
        elif kind.startswith("Gui") and isinstance(m.get("props"), dict):
            props = m["props"]
            self.widgets[uuid] = Widget(uuid, kind, props.get("label"), m.get("value"), props.get(MARKDOWN))

    def send(self, data: bytes) -> float:
        """Send raw bytes; returns the monotonic time just before sending."""
        sent = time.monotonic()
        self.socket.send(data)
        return sent

    def find(self, kind: str, label: str | None = None, content_prefix: str | None = None, timeout: float = 30.0) -> Widget:
        """The widget of message type ``kind`` (e.g. 'GuiButtonMessage') with ``label`` (or whose
        content starts with ``content_prefix``), waiting for the page to be built."""
        def match() -> Widget | None:
            for w in self.widgets.values():
                if w.type == kind and (label is None or w.label == label) and (
                        content_prefix is None or (w.content or "").startswith(content_prefix)):
                    return w
            return None

        with self._cond:
            if not self._cond.wait_for(lambda: match() is not None or self.closed is not None, timeout):
                raise TimeoutError(f"no {kind} {label or content_prefix!r} on the page within {timeout:g} s")
            found = match()
            if found is None:
                raise ConnectionError(f"connection closed while waiting for {kind} {label!r}: {self.closed}")
            return found

    def wait_update(self, uuid: str, after: int, predicate: Callable[[dict], bool], timeout: float = ACK_TIMEOUT_S
                    ) -> tuple[float, dict] | None:
        """The (time, updates) of the first update of ``uuid`` after ``after`` satisfying ``predicate``;
        None on timeout or close."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for seq, at, target, updates in self.updates:
                    if seq > after and target == uuid and predicate(updates):
                        return at, updates
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.closed is not None:
                    return None
                self._cond.wait(remaining)

    def close(self) -> None:
        """Close the connection."""
        try:
            self.socket.close()
        except Exception:
            pass
        self._reader.join(5)


# ----------------------------------------------------------------------------- one client's work


@dataclass
class Edit:
    """One acknowledged edit: what, by whom, and the press -> ack time."""

    kind: str  # add | move | delete | verdict
    frame_before: int | None
    frame_after: int | None
    verdict: str | None
    span: tuple[int, int] | None
    ack_ms: float


@dataclass
class ClientResult:
    """What one client did and saw."""

    user: str
    edits: list[Edit] = field(default_factory=list)
    seek_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    late_ticks: int = 0  # edits that started more than one period after their slot (behind the rate)
    edit_seconds: float = 0.0  # from the first slot to the end of the last edit
    anchors: dict[int, str] = field(default_factory=dict)  # frame -> label, as this client believes the store holds
    verdicts: dict[str, str] = field(default_factory=dict)  # "s-e" -> verdict, the last acknowledged


class Editor:
    """Client ``index`` of ``count``: edits its own frames and spans on the page at ``rate`` a second."""

    def __init__(self, wire: WireClient, result: ClientResult, index: int, count: int, n_frames: int,
                 spans: list[tuple[int, int]], run_id: int, seed: int) -> None:
        self.wire, self.result = wire, result
        self.rng = random.Random(seed * 1000 + index)
        self.frames = [f for f in range(1, n_frames) if f % count == index]
        self.spans = [(j, s) for j, s in enumerate(spans) if j % count == index]
        self.n_spans = len(spans)
        self.run_id = run_id
        self.current = 0
        self.next_span = 0
        w = wire
        self.slider = w.find("GuiSliderMessage", "Frame")
        self.frame_box = w.find("GuiNumberMessage", "Go to frame")
        self.status = w.find("GuiMarkdownMessage", content_prefix=READY_TEXT, timeout=60.0)
        self.drop = w.find("GuiButtonGroupMessage", "Drop anchor here")
        self.anchor = w.find("GuiDropdownMessage", "Anchor")
        self.move = w.find("GuiButtonMessage", "Move anchor here")
        self.delete = w.find("GuiButtonMessage", "Delete anchor")
        self.mismatch = w.find("GuiDropdownMessage", "Mismatch")
        self.verdict = w.find("GuiButtonGroupMessage", "Verdict")
        self.review_text = w.find("GuiMarkdownMessage", content_prefix="Reviewing **run")

    def _seek(self, frame: int) -> bool:
        after = self.wire.seq
        sent = self.wire.send(update_message(self.slider.uuid, value=frame))
        # The page shows a frame by writing its number into the "Go to frame" box (the slider, which
        # asked, is not written back): that is when the session's current frame is this one.
        got = self.wire.wait_update(self.frame_box.uuid, after, lambda u: u.get("value") == frame)
        if got is None:
            self.result.errors.append(f"seek to {frame}: no frame shown within {ACK_TIMEOUT_S:g} s ({self.wire.closed or 'open'})")
            return False
        self.result.seek_ms.append((got[0] - sent) * 1000)
        self.current = frame
        return True

    def _press(self, message: bytes, expected: str, what: str) -> float | None:
        """Send the press and wait for the status line to say ``expected``; the ack time in ms."""
        after = self.wire.seq
        sent = self.wire.send(message)
        got = self.wire.wait_update(self.status.uuid, after, lambda u: MARKDOWN in u)
        if got is None:
            self.result.errors.append(f"{what}: no status within {ACK_TIMEOUT_S:g} s ({self.wire.closed or 'open'})")
            return None
        text = got[1][MARKDOWN]
        if text != expected:
            self.result.errors.append(f"{what}: the page said {text!r}, expected {expected!r}")
            return None
        return (got[0] - sent) * 1000

    def _free_frame(self) -> int:
        while True:
            frame = self.rng.choice(self.frames)
            if frame not in self.result.anchors and frame != self.current:
                return frame

    def _select(self, frame: int) -> None:
        # The dropdown's value is set on viser's event loop as the message arrives, before any
        # later press is handled: no wait is needed between the two.
        self.wire.send(update_message(self.anchor.uuid, value=f"{frame} · {self.result.anchors[frame]}"))

    def edit_once(self) -> None:
        """One edit of a kind chosen by the client's state."""
        anchors = self.result.anchors
        kinds = ["drop"] if len(anchors) < 2 else (["move", "delete", "verdict"] if len(anchors) >= 8 else
                                                   ["drop", "drop", "move", "delete", "verdict"])
        kind = self.rng.choice(kinds)
        r = self.result
        if kind == "drop":
            frame = self._free_frame()
            if not self._seek(frame):
                return
            ms = self._press(update_message(self.drop.uuid, value="SR"), f"anchored frame {frame} as SR", f"drop at {frame}")
            if ms is not None:
                anchors[frame] = "SR"
                r.edits.append(Edit("add", None, frame, None, None, ms))
        elif kind == "move":
            source, target = self.rng.choice(sorted(anchors)), self._free_frame()
            if not self._seek(target):
                return
            self._select(source)
            ms = self._press(update_message(self.move.uuid, value=True),
                             f"moved the anchor at frame {source} to frame {target}", f"move {source}->{target}")
            if ms is not None:
                anchors[target] = anchors.pop(source)
                r.edits.append(Edit("move", source, target, None, None, ms))
        elif kind == "delete":
            source = self.rng.choice(sorted(anchors))
            self._select(source)
            ms = self._press(update_message(self.delete.uuid, value=True),
                             f"deleted the anchor at frame {source} ({anchors[source]})", f"delete {source}")
            if ms is not None:
                del anchors[source]
                r.edits.append(Edit("delete", source, None, None, None, ms))
        else:
            index, (s, e) = self.spans[self.next_span % len(self.spans)]
            self.next_span += 1
            after = self.wire.seq
            # Go into the mismatch, as a reviewer does: the page selects the mismatch the current
            # frame is in (then F/G/C, or the Verdict buttons, act on it).
            if not self._seek(s if self.current != s else s + 1):
                return
            if self.wire.wait_update(self.review_text.uuid, after, lambda u: f"frames {s}–{e} " in u.get(MARKDOWN, "")) is None \
                    and f"frames {s}–{e} " not in (self.review_text.content or ""):
                r.errors.append(f"go to mismatch {s}-{e}: not selected within {ACK_TIMEOUT_S:g} s ({self.wire.closed or 'open'})")
                return
            verdict = self.rng.choice(("FN", "AG"))
            ms = self._press(update_message(self.verdict.uuid, value=verdict),
                             f"mismatch {s}–{e} of run {self.run_id} is {verdict}", f"tag {s}-{e} {verdict}")
            if ms is not None:
                r.verdicts[f"{s}-{e}"] = verdict
                r.edits.append(Edit("verdict", None, None, verdict, (s, e), ms))

    def run(self, seconds: float, rate: float, start_at: float) -> None:
        """Edit at ``rate`` a second from ``start_at`` (monotonic) for ``seconds``, then stop."""
        period, k = 1.0 / rate, 0
        while True:
            slot = start_at + k * period
            self.result.edit_seconds = time.monotonic() - start_at
            if slot >= start_at + seconds:
                return
            now = time.monotonic()
            if now < slot:
                time.sleep(slot - now)
            elif now - slot > period:
                self.result.late_ticks += 1
            if self.wire.closed is not None:
                self.result.errors.append(f"connection closed: {self.wire.closed}")
                return
            self.edit_once()
            k += 1


def run_clients(config: dict) -> list[ClientResult]:
    """Connect every client (one thread each), run them all for the same span, return their results."""
    count = len(config["users"])
    results = [ClientResult(user) for user, _ in config["users"]]
    wires: list[WireClient] = []
    editors: list[Editor] = []
    try:
        for i, (user, token) in enumerate(config["users"]):
            wire = WireClient(config["url"], token)
            wires.append(wire)
            editors.append(Editor(wire, results[i], i, count, config["frames"], [tuple(s) for s in config["spans"]],
                                  config["run"], config["seed"]))
        start_at = time.monotonic() + 0.5
        threads = [threading.Thread(target=e.run, args=(config["seconds"], config["rate"], start_at), daemon=True)
                   for e in editors]
        for t in threads:
            t.start()
        for t in threads:
            t.join(config["seconds"] + 4 * ACK_TIMEOUT_S)
    finally:
        for wire in wires:
            wire.close()
    return results


def client_process_main() -> int:
    """``--client-process``: read the config (JSON) on stdin, run the clients, print their results."""
    config = json.loads(sys.stdin.read())
    results = run_clients(config)
    json.dump([{**r.__dict__, "edits": [e.__dict__ for e in r.edits], "anchors": {str(k): v for k, v in r.anchors.items()}}
               for r in results], sys.stdout)
    return 0


# ----------------------------------------------------------------------------- the server side


def write_video(path: Path, frames: int, fps: float = 30.0) -> Path:
    """A small H.264 clip (320x180) whose frames differ (the content does not matter here)."""
    from annotator.media.videowrite import write_h264

    def frame(k: int) -> np.ndarray:
        image = np.zeros((180, 320, 3), np.uint8)
        image[:, :, 0] = (k * 7) % 256
        image[:, : 1 + (k % 320), 1] = 200
        return image

    write_h264(path, (frame(k) for k in range(frames)), fps)
    return path


def fixed_spans(n_frames: int, count: int) -> list[tuple[int, int]]:
    """``count`` mismatch spans of 5 frames, spread over the video."""
    step = n_frames // (count + 1)
    return [(step * (j + 1), step * (j + 1) + 4) for j in range(count)]


def reviewed_run(store, data, video, spans: list[tuple[int, int]]):
    """A finished run whose labels are SR except TR on ``spans`` (as a worker would store it)."""
    from server.runs.pipeline import embeddings_path

    n = video.frame_count
    run = store.create_run(video.id, "fast", {"train": {}, "profile": {}}, anchor_revision=store.anchor_revision(video.id))
    data.run_dir(run.id).mkdir(parents=True, exist_ok=True)
    z = np.random.default_rng(0).normal(size=(n, 8)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    np.save(embeddings_path(data, run.id, video.id), z)
    np.savez(data.run_dir(run.id) / "profiles.npz", profiles=np.eye(len(CODES), BINS) * 0.5 + 0.05, codes=np.asarray(CODES),
             bins=BINS, sigma=1.0, typical_frames=np.asarray([0, 1, 2]), auto_chosen=np.asarray([True] * 3))
    labels = ["SR"] * n
    for s, e in spans:
        labels[s:e + 1] = ["TR"] * (e - s + 1)
    store.put_predictions(run.id, video.id, labels, np.tile(np.asarray([0.1, 0.2, 0.3]), (n, 1)), codes=list(CODES))
    store.update_run(run.id, status="running")
    return store.update_run(run.id, status="done", metrics={"losses": [2.0, 1.0]})


def percentiles(ms: list[float]) -> dict[str, float] | None:
    """p50, p95 and max (ms), or None for no samples."""
    if not ms:
        return None
    values = np.asarray(ms)
    return {"p50": round(float(np.percentile(values, 50)), 2), "p95": round(float(np.percentile(values, 95)), 2),
            "max": round(float(values.max()), 2)}


def verify(store, video_id: int, run_id: int, results: list[dict], ordered: bool = True) -> dict:
    """Every acknowledged edit in the store under its client's name (in order when each user is one
    client; as a multiset when they share a name), nothing else; the final anchors and verdicts as
    the clients believe; the file's integrity check."""
    history = store.history(video_id)
    lost = unexpected = 0
    for user in dict.fromkeys(r["user"] for r in results):
        expected = [(e["kind"], e["frame_before"], e["frame_after"]) for r in results if r["user"] == user
                    for e in r["edits"] if e["kind"] != "verdict"]
        stored = [(h.action, h.frame_before, h.frame_after) for h in history if h.author == user]
        if ordered:
            same = 0  # the longest common prefix matches; anything past it on either side is lost or extra
            while same < min(len(expected), len(stored)) and expected[same] == stored[same]:
                same += 1
            lost += len(expected) - same
            unexpected += len(stored) - same
        else:
            want, have = Counter(expected), Counter(stored)
            lost += sum((want - have).values())
            unexpected += sum((have - want).values())
    anchors = {a.frame: a.label for a in store.anchors(video_id)}
    believed = {0: "SR"}
    for r in results:
        believed.update({int(k): v for k, v in r["anchors"].items()})
    verdicts = {f"{v.start_frame}-{v.end_frame}": (v.verdict, v.author) for v in store.verdicts(run_id, video_id)}
    believed_verdicts = {span: (verdict, r["user"]) for r in results for span, verdict in r["verdicts"].items()}
    integrity = store.db.conn.execute("PRAGMA integrity_check").fetchone()[0]
    return {
        "acked_edits_lost": lost,
        "stored_edits_without_ack": unexpected,
        "anchors_match": anchors == believed,
        "verdicts_match": verdicts == believed_verdicts,
        "integrity_check": integrity,
    }


def start_training_beside(db: Path, video_id: int, log_path: Path) -> subprocess.Popen:
    """``scenemark train`` (fast preset, steps enough to outlast the bench) on another video."""
    log = open(log_path, "w")
    return subprocess.Popen([sys.executable, "-m", "server.cli", "train", str(video_id), "--steps", "100000", "--db", str(db)],
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def wait_training(log_path: Path, process: subprocess.Popen, timeout: float = 300.0) -> None:
    """Until the training prints its first step (torch imported, frames loaded, training)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"scenemark train ended before the load: {log_path.read_text()[-2000:]}")
        if re.search(r"\b[1-9][0-9]*/100000\b", log_path.read_text(errors="replace")):
            return
        time.sleep(0.5)
    raise TimeoutError(f"scenemark train trained no step within {timeout:g} s")


def run(clients: int = 10, rate: float = 5.0, seconds: float = 600.0, frames: int = 1800, direct: bool = False,
        with_training: bool = False, seed: int = 0, workdir: Path | None = None) -> dict:
    """The whole bench; the figures and checks as a dict."""
    from server.runs.ingest import ingest
    from server.runs.paths import DataDir
    from server.share import ShareServer
    from server.web.app import AnnotatorApp, start_server
    from server.web.identity import Identities
    from store import open_store

    own = workdir is None
    root = Path(tempfile.mkdtemp(prefix="scenemark-load-")) if own else workdir
    data = DataDir(root / "data" / "scenemark.db")
    data.root.mkdir(parents=True, exist_ok=True)
    store = open_store(data.db)
    training = None
    front = app = None
    try:
        video = ingest(store, data, write_video(root / "load.mp4", frames)).video
        store.set_anchor(video.id, 0, "SR", "bench")
        spans = fixed_spans(frames, max(4 * clients, 8))
        review_run = reviewed_run(store, data, video, spans)
        users = [(f"load-{i}", store.add_user(f"load-{i}")[1]) for i in range(clients)]
        training_info = None
        if with_training:
            other = ingest(store, data, write_video(root / "train.mp4", 600)).video
            from annotator.core.anchors import Anchor
            store.replace_anchors(other.id, [Anchor(k, CODES[i % 3]) for i, k in enumerate(range(0, 600, 60))], None, "bench")
            log_path = root / "train.log"
            training = start_training_beside(data.db, other.id, log_path)
            started = time.monotonic()
            wait_training(log_path, training)
            training_info = {"video": other.id, "seconds_to_first_step": round(time.monotonic() - started, 1)}
        identities = None if direct else Identities()
        server = start_server("127.0.0.1", 0, identities)
        app = AnnotatorApp.start(store, data, video, video_cache_of(data, video), server=server, identities=identities)
        if direct:
            url = f"ws://127.0.0.1:{server.get_port()}/"
        else:
            front = ShareServer.start(data.db, identities.tickets, server.get_port(), "127.0.0.1", 0)
            url = f"ws://127.0.0.1:{front.port}/"
        # Without a login every page's edits carry the app's one author name.
        config = {"url": url, "users": [("browser", None)] * clients if direct else users,
                  "frames": frames, "spans": spans, "run": review_run.id, "seconds": seconds, "rate": rate, "seed": seed}
        began = time.monotonic()
        done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--client-process"], input=json.dumps(config),
                              capture_output=True, text=True, cwd=ROOT, timeout=seconds + 300)
        wall = time.monotonic() - began
        if done.returncode != 0:
            raise RuntimeError(f"client process failed ({done.returncode}): {done.stderr[-3000:]}")
        results = json.loads(done.stdout)
        if training is not None:
            training_info["alive_at_end"] = training.poll() is None
        app.close()
        app = None
        if front is not None:
            front.stop()
            front = None
        checks = verify(store, video.id, review_run.id, results, ordered=not direct)
        acks = [e["ack_ms"] for r in results for e in r["edits"]]
        errors = [m for r in results for m in r["errors"]]
        return {
            "clients": clients, "rate_per_client": rate, "seconds": seconds, "frames": frames,
            "through": "viser directly" if direct else "the --share login proxy",
            "with_training": training_info,
            "edits_acked": len(acks),
            # Over the time the clients really took: behind the rate, the edits spread past --seconds.
            "edits_per_s": round(len(acks) / max(seconds, *(r["edit_seconds"] for r in results)), 2),
            "edit_seconds": round(max(r["edit_seconds"] for r in results), 1),
            "by_kind": {k: sum(1 for r in results for e in r["edits"] if e["kind"] == k) for k in ("add", "move", "delete", "verdict")},
            "ack_ms": percentiles(acks), "seek_ms": percentiles([s for r in results for s in r["seek_ms"]]),
            "p95_target_ms": P95_TARGET_MS,
            "errors": len(errors), "error_samples": errors[:5],
            "late_ticks": sum(r["late_ticks"] for r in results),
            "client_wall_s": round(wall, 1),
            **checks,
        }
    finally:
        if training is not None and training.poll() is None:
            os.killpg(training.pid, signal.SIGINT)
            try:
                training.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(training.pid, signal.SIGKILL)
        if app is not None:
            app.close()
        if front is not None:
            front.stop()
        store.close()
        if own:
            shutil.rmtree(root, ignore_errors=True)


def video_cache_of(data, video):
    """The video's frame cache (just built by ingest)."""
    from server.runs.pipeline import video_cache

    return video_cache(data, video)


def print_table(r: dict) -> None:
    """The figures as a few lines."""
    ack, seek = r["ack_ms"] or {}, r["seek_ms"] or {}
    met = "met" if ack and ack["p95"] <= r["p95_target_ms"] and r["errors"] == 0 and r["acked_edits_lost"] == 0 else "MISSED"
    print(f"load.py: {r['clients']} clients x {r['rate_per_client']:g} edits/s x {r['seconds']:g} s through {r['through']}"
          + (" with scenemark train beside it" if r["with_training"] else ""))
    print(f"  acked edits {r['edits_acked']} ({r['edits_per_s']:g}/s; {r['by_kind']}); ack p50 {ack.get('p50')} ms, "
          f"p95 {ack.get('p95')} ms, max {ack.get('max')} ms (target p95 <= {r['p95_target_ms']:g} ms, 0 lost, 0 errors: {met})")
    print(f"  seek (slider -> frame shown) p50 {seek.get('p50')} ms, p95 {seek.get('p95')} ms; late ticks {r['late_ticks']}; "
          f"the edits took {r['edit_seconds']:g} s")
    print(f"  errors {r['errors']} {r['error_samples']}; acked edits lost {r['acked_edits_lost']}, stored without ack "
          f"{r['stored_edits_without_ack']}; anchors match {r['anchors_match']}, verdicts match {r['verdicts_match']}, "
          f"integrity {r['integrity_check']}")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--rate", type=float, default=5.0, help="edits a second per client (default 5)")
    parser.add_argument("--seconds", type=float, default=600.0, help="how long the clients edit (default 600)")
    parser.add_argument("--frames", type=int, default=1800, help="frames of the generated video (default 1800)")
    parser.add_argument("--direct", action="store_true", help="clients talk to viser itself, without the login proxy")
    parser.add_argument("--with-training", action="store_true", help="run scenemark train on another video beside the load")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--client-process", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.client_process:
        return client_process_main()
    if args.clients < 1 or args.rate <= 0 or args.seconds <= 0 or args.frames < 10 * args.clients:
        parser.error("--clients, --rate and --seconds must be positive and --frames at least 10 per client")
    from annotator.core.machine import cpu_description, machine_line

    result = run(args.clients, args.rate, args.seconds, args.frames, args.direct, args.with_training, args.seed)
    result["cpu"] = cpu_description()
    if args.json:
        print(json.dumps(result))
    else:
        print(machine_line(result["cpu"]))
        print_table(result)
    ok = result["errors"] == 0 and result["acked_edits_lost"] == 0 and result["stored_edits_without_ack"] == 0 \
        and result["anchors_match"] and result["verdicts_match"] and result["integrity_check"] == "ok"
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
