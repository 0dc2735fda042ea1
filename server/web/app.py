"""The browser annotator: a viser app over one stored video, its frame cache and the store.

- ``AnnotatorApp`` holds what every browser shares: the store, data folder, video, frame cache,
  the viser server, and the latest ``VideoSnapshot`` (anchors, typical frames, categories, undo
  counts). Every committed write calls ``app.publish()``, which re-reads the snapshot and pushes
  it to every browser; a poll thread does the same when ``store.anchor_revision`` or the
  categories change under it (writes from another process, e.g. the CLI).
- Each browser gets a ``ClientSession`` (``session.py``: its player and the interface panels use).
  ``AnnotatorApp.start`` installs the panels, each a builder in ``panel_builders`` called with
  the session: anchors, typical frames and categories (``anchors_panel.py``), import/export
  (``transfer_panel.py``), the keyboard help, training and review (``review.py``, with a
  JobManager reconciled at start), the trajectory (``trajectory_view.py``) and live labelling
  (``live_view.py``). No panel imports this module.

Every action commits through the Store (whose methods return after COMMIT) before the page shows
it done. A user error (``UserError``: from the store, a file reader, the page) is shown in the
status line and as a notification, and changes nothing; anything else is logged with its traceback.
"""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import viser

from annotator.formats.scenemark import AnchorSet, VideoInfo
from annotator.media.framecache import FrameCache
from store import Store, Video

from ..runs.jobs import JobManager
from ..runs.paths import DataDir
from ..runs.pipeline import TRANSFER_PRESET, PipelineError, choose_preset, video_cache
from ..runs.prefetch import FeaturePrefetch
from . import gui as adapter
from .anchors_panel import AnchorPanel
from .sets_panel import AnchorSetsPanel
from .identity import Identities
from .live_view import LiveView
from .review import ReviewHub
from .review import install as install_review
from .session import AppError, ClientSession
from .snapshot import VideoSnapshot, read_snapshot
from .throttle import FAN_OUT_INTERVAL_S, Throttle
from .trajectory_view import TrajectoryView
from .transfer_panel import MAX_UPLOAD_BYTES, TransferPanel

log = logging.getLogger(__name__)

POLL_INTERVAL_S = 0.5

HELP_MARKDOWN = """
| key | action |
|---|---|
| Space or K | play / pause |
| J / L | back / forward 1 frame |
| Shift+J / Shift+L (or U / O) | back / forward 10 frames |
| Home / End | first / last frame |
| 1 … 9 | drop an anchor here with category 1 … 9 (relabels an anchor already here) |
| X | delete the anchor at or just before this frame |
| Z / Y | undo / redo |
| P / N | previous / next anchor |
| M / B | next / previous mismatch (review) |
| F / G | tag the selected mismatch FN (wrong) / AG (arguable) |
| C | clear the selected mismatch's verdict |
| V | next span of the doubt queue |
| R / T (Shift: 10) | nudge the anchor at or before this frame 1 frame earlier / later |
| H | snap that anchor to the reviewed run's nearest change (within 1 s) |
| Shift+N | go to the next suggested anchor (magenta on the strip) |
| Shift+Y / Shift+X | accept / dismiss the suggested anchor here |
| I / Shift+I | zoom the strips (and the Frame slider) in / out around this frame |
| 0 | show the whole video |
| Shift+U / Shift+O | slower / faster playback |

Keys work as soon as the page has loaded, also with a button or the slider focused; not while typing in a text
box (click an empty part of the page to leave it). W/A/S/D/Q/E and the arrow keys move the 3D camera, so they are
not used.
"""


def add_keyboard_help(session: ClientSession) -> None:
    """The Keyboard folder: every key the page answers."""
    with session.gui.add_folder("Keyboard", expand_by_default=False):
        session.gui.add_markdown(HELP_MARKDOWN)


@dataclass
class AnnotatorApp:
    """The annotator for one video: shared state, the viser server and one session per browser."""

    store: Store
    data: DataDir
    video: Video
    cache: FrameCache
    server: viser.ViserServer
    author: str = "browser"  # the name on every edit, unless identities names each browser's user
    identities: Identities | None = None  # a shared server: who logged in behind each websocket
    poll_interval_s: float = POLL_INTERVAL_S
    panel_builders: list[Callable[[ClientSession], None]] = field(default_factory=list)
    listeners: list[Callable[[VideoSnapshot], None]] = field(default_factory=list)
    tick_listeners: list[Callable[[], None]] = field(default_factory=list)  # called on every store poll
    sessions: dict[int, ClientSession] = field(default_factory=dict)
    jobs: JobManager | None = None
    review: ReviewHub | None = None  # training and review, when background jobs are on
    prefetch: FeaturePrefetch | None = None  # the transfer features of the shown video, computed ahead
    snapshot: VideoSnapshot | None = None
    _publish_lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _poller: threading.Thread | None = field(default=None, repr=False)
    _next_local_id: int = -1
    _seq: int = 0  # publishes so far: numbers each snapshot
    _listened_seq: int = -1  # the newest snapshot the listeners were given
    _listener_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    fan_out: Throttle | None = field(default=None, repr=False)
    _later: dict[Callable[[], None], None] = field(default_factory=dict, repr=False)  # run by the next fan-out
    _later_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def start(
        cls,
        store: Store,
        data: DataDir,
        video: Video,
        cache: FrameCache,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        author: str = "browser",
        per_client: bool = True,
        poll_interval_s: float = POLL_INTERVAL_S,
        server: viser.ViserServer | None = None,
        identities: Identities | None = None,
        jobs: JobManager | None = None,
        background_jobs: bool = True,
        train_overrides: dict[str, Any] | None = None,
        prefetch_features: bool | None = None,
    ) -> "AnnotatorApp":
        """Start a viser server on ``host:port`` (0: any free port) serving the annotator; ``server``:
        use one already started by ``start_server`` instead (e.g. one that showed ingest progress).

        With ``per_client`` every browser gets its own GUI on connect (the normal case); without it
        no GUI is built on connect and the caller opens sessions with ``open_session`` (tests).

        ``identities`` (a shared server; it must be attached to ``server`` before anyone connects, as
        ``start_server`` does): each browser's edits are stored under the name it logged in with,
        not ``author``.

        With ``background_jobs`` (the default) the page trains and reviews models: ``jobs`` (else a
        JobManager on the app's store, which first marks dead workers' jobs failed) runs them;
        ``train_overrides`` are TrainConfig fields every Train press uses (tests: ``steps=2``).
        ``prefetch_features`` (None: when the machine's default preset is transfer, as the page's
        Preset starts) computes each shown video's transfer features in a low-priority process
        while the driver anchors (``server.runs.prefetch``), so the first Train press reads them.
        """
        if cache.n_frames != video.frame_count:
            raise AppError(
                f"frame cache {cache.path} has {cache.n_frames} frames: expected {video.frame_count}, as video {video.id} "
                "(rebuild it with scenemark ingest)"
            )
        if server is None:
            server = start_server(host, port, identities)
        server.gui.set_panel_label(f"scenemark · {video.name}")
        app = cls(store, data, video, cache, server, author=author, identities=identities, poll_interval_s=poll_interval_s)
        app.snapshot = read_snapshot(store, video.id)
        app.fan_out = Throttle(app._fan_out, FAN_OUT_INTERVAL_S, name="scenemark-fan-out")
        app.panel_builders += [AnchorPanel.attach, AnchorSetsPanel.attach, TransferPanel.attach, add_keyboard_help]
        if background_jobs:
            app.jobs = jobs if jobs is not None else JobManager(data, store=store, reconcile_every_s=10.0)
            app.review = install_review(app, app.jobs, train_overrides)
            if prefetch_features is None:
                prefetch_features = choose_preset().preset == TRANSFER_PRESET
            if prefetch_features:
                app.prefetch = FeaturePrefetch(data)
                app.prefetch.start(video)
        app.panel_builders += [TrajectoryView.attach, LiveView.attach]
        if per_client:
            server.on_client_connect(app._client_connected)
            # async: viser runs it on its event loop, not its thread pool (which is already shut
            # down when server.stop() disconnects the remaining browsers).
            async def on_disconnect(client: viser.ClientHandle) -> None:
                app.close_session(client.client_id, wait=False)

            server.on_client_disconnect(on_disconnect)
        app._poller = threading.Thread(target=app._poll, name="scenemark-poll", daemon=True)
        app._poller.start()
        return app

    @property
    def url(self) -> str:
        """Where the page is served."""
        host = self.server.get_host()
        shown = "localhost" if host in ("127.0.0.1", "localhost", "::1") else host
        return f"http://{shown}:{self.server.get_port()}"

    def author_of(self, client: viser.ClientHandle | None) -> str:
        """The name stored with ``client``'s edits: the user it logged in as on a shared server, else
        ``author``. AppError for a shared server's client with no login (its websocket is closed)."""
        if self.identities is None:
            return self.author
        user = None if client is None else self.identities.user_of(client.client_id)
        if user is None:
            raise AppError(f"client {None if client is None else client.client_id}: no logged-in user (expected a "
                           "websocket opened through the login proxy)")
        return user

    def _client_connected(self, client: viser.ClientHandle) -> None:
        """A browser registered with viser: bound its uploads, then build its annotator."""
        if self.identities is not None and self.identities.user_of(client.client_id) is None:
            # Only a websocket accepted before the identity check was hooked in gets here.
            log.warning("client %d has no logged-in user; closing it", client.client_id)
            adapter.close_websocket(self.server, client.client_id)
            return

        def refused(name: str, size: int) -> None:
            session = self.sessions.get(client.client_id)
            message = (f"upload {name!r} refused: it is {size} bytes; expected an anchor file of at most "
                       f"{MAX_UPLOAD_BYTES} bytes (5 MB)")
            if session is not None:
                session.set_status(message, error=True)

        adapter.limit_uploads(client, MAX_UPLOAD_BYTES, refused)
        self.open_session(client.gui, client)

    def open_session(self, gui: viser.GuiApi, client: viser.ClientHandle | None) -> ClientSession:
        """Build one browser's annotator on ``gui`` (``client.gui``, or ``server.gui`` for tests)."""
        if client is None:
            key, self._next_local_id = self._next_local_id, self._next_local_id - 1
        else:
            key = client.client_id
        session = ClientSession(self, gui, client, author=self.author_of(client)).build()
        with self._publish_lock:
            self.sessions[key] = session
            if session.snapshot is not self.snapshot and self.snapshot is not None:
                session.apply_snapshot(self.snapshot)  # a change landed while the GUI was being built
        return session

    def close_session(self, key: int, wait: bool = True) -> None:
        """Stop the session of a browser that went away (``wait``: until its render thread ends)."""
        with self._publish_lock:
            session = self.sessions.pop(key, None)
        if session is not None:
            session.close(wait)

    def anchor_set(self) -> AnchorSet:
        """The video's anchor set as ``scenemark anchors export`` writes it."""
        v = self.video
        return AnchorSet(
            video=VideoInfo(v.name, v.frame_count, v.fps, v.fingerprint),
            categories=self.store.categories(),
            anchors=self.store.anchors(v.id),
            typical_frames=self.store.typical_frames(v.id),
        )

    def publish(self, origin: ClientSession | None = None) -> VideoSnapshot:
        """Re-read the video's state and show it in every browser (after each committed write).

        With ``origin`` (the browser whose action made the change) that browser shows the new
        anchors before this returns; what is derived from them there (the review) and every other
        browser (and the listeners) follow through ``fan_out``, on its thread: at once after a quiet
        spell, else within FAN_OUT_INTERVAL_S with the newest state. Without it (the poll, tools,
        tests) every browser and listener is updated before this returns.
        """
        # Read and number under one lock; each browser applies only a snapshot newer than the one
        # it shows, so two publishes never leave an older state on a page.
        with self._publish_lock:
            self._seq += 1
            snapshot = read_snapshot(self.store, self.video.id, self._seq)
            self.snapshot = snapshot
        if origin is None or self.fan_out is None:
            self._fan_out()
        else:
            origin.apply_snapshot(snapshot, edited_here=True)
            self.fan_out.request()
        return snapshot

    def later(self, action: Callable[[], None]) -> None:
        """Run ``action`` with the next fan-out (on the fan-out thread, at once after a quiet spell;
        the same action asked for many times meanwhile runs once): a change every page shows, e.g. a
        verdict."""
        with self._later_lock:
            self._later[action] = None
        if self.fan_out is None:
            self._fan_out()
        else:
            self.fan_out.request()

    def wait_fan_out(self, timeout: float = 5.0) -> bool:
        """Wait until no fan-out is pending or running (tests and benchmarks); False on timeout."""
        return self.fan_out is None or self.fan_out.flush(timeout)

    def _fan_out(self) -> None:
        """The newest snapshot to every browser, then to the listeners (once per snapshot), then the
        actions asked for with ``later``."""
        snapshot = self.snapshot
        if snapshot is not None:
            for session in list(self.sessions.values()):
                session.apply_snapshot(snapshot)
            with self._listener_lock:
                if snapshot.seq > self._listened_seq:
                    self._listened_seq = snapshot.seq
                    for listener in list(self.listeners):
                        listener(snapshot)
        with self._later_lock:
            actions, self._later = list(self._later), {}
        for action in actions:
            action()

    def switch_video(self, video_id: int) -> None:
        """Show another ingested video in every browser: each page is rebuilt on it (same connection)."""
        video = self.store.get_video(video_id)
        try:
            cache = video_cache(self.data, video)
        except PipelineError as exc:
            raise AppError(str(exc)) from exc
        with self._publish_lock:
            old = dict(self.sessions)
            for session in old.values():
                session.close()  # its render and listener threads end before its GUI goes
            self.video, self.cache = video, cache
            self._seq += 1
            self.snapshot = read_snapshot(self.store, video.id, self._seq)
            if self.review is not None:
                self.review.reset_for_video()
            if self.prefetch is not None:
                self.prefetch.start(video)
            self.server.gui.set_panel_label(f"scenemark · {video.name}")
            for key, session in old.items():
                session.gui.reset()
                self.sessions[key] = ClientSession(self, session.gui, session.client, author=session.author).build()

    def _poll(self) -> None:
        """Pick up writes made by other processes: a cheap revision and category check twice a second;
        then the tick listeners (job progress)."""
        while not self._stop.wait(self.poll_interval_s):
            try:
                current = self.snapshot
                revision = self.store.anchor_revision(self.video.id)
                categories = tuple(self.store.categories())
            except ValueError:  # the store was closed under us: the app is shutting down
                return
            if current is None or revision != current.revision or categories != current.categories:
                self.publish()
            for listener in list(self.tick_listeners):
                try:
                    listener()
                except ValueError:  # closed store during shutdown, or a job row gone: next tick retries
                    if self._stop.is_set():
                        return
                    log.exception("tick listener failed")
                except Exception:
                    log.exception("tick listener failed")

    def close(self) -> None:
        """Stop the poll thread, every render loop and the viser server."""
        self._stop.set()
        if self._poller is not None:
            self._poller.join(2.0)
        if self.fan_out is not None:
            self.fan_out.close()

        for key in list(self.sessions):
            self.close_session(key)
        if self.jobs is not None:
            self.jobs.close()  # workers keep running; a restarted server picks their jobs up
        if self.prefetch is not None:
            self.prefetch.stop()  # a pass no page waits for; the next server starts it again
        self.server.stop()


def start_server(host: str = "127.0.0.1", port: int = 8080, identities: Identities | None = None) -> viser.ViserServer:
    """A viser server for scenemark: no share-URL button, wide controls, no viser logo; with
    ``identities`` (a shared server) every websocket must carry a login ticket from the proxy."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if identities is not None:
        # Straight after viser starts listening (on a port only this process knows yet): a websocket
        # accepted before this line is not checked at its handshake, so the annotator closes any
        # client without a login when it registers (AnnotatorApp._client_connected).
        identities.attach(server)
    server.gui.configure_theme(show_share_button=False, control_width="large", show_logo=False)
    return server


@contextmanager
def page_progress(server: viser.ViserServer, title: str) -> Iterator[Callable[[int, int | None], None]]:
    """A progress bar in every browser's page while the block runs; yields ``update(done, total)``
    (the frame-cache progress signature). The bar is removed afterwards."""
    text = server.gui.add_markdown(f"{title}…")
    bar = server.gui.add_progress_bar(0.0, animated=True)
    shown = [-1]

    def update(done: int, total: int | None) -> None:
        percent = int(100 * done / total) if total else 0
        if percent != shown[0]:  # one message per percent, not one per frame
            shown[0] = percent
            bar.value = float(min(100, percent))
            text.content = f"{title}: {done} frames" + (f" of about {total}" if total else "")

    try:
        yield update
    finally:
        bar.remove()
        text.remove()


def serve_forever(app: AnnotatorApp, stop: threading.Event | None = None) -> None:
    """Block until Ctrl-C (or ``stop`` is set), then shut the app down cleanly."""
    stop = stop or threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        # A service manager (or `kill`) sends SIGTERM: shut down as cleanly as on Ctrl-C.
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
