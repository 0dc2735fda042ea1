"""The GUI adapter: the one module that touches viser's internals, and the app's echo guard.

viser 1.1 has no public way to push already-encoded JPEG bytes to an image (``.image = array``
re-encodes) or to change a slider's marks after it is made; both are single attribute writes on
the handle, done here so a viser upgrade breaks one file. Nor does it show a client's websocket
handshake (a shared server reads who logged in from it) or bound an upload's memory; those hooks
are here too. Everything else in ``server.web`` uses viser's public API.

The echo guard: setting ``handle.value`` from Python fires that handle's callbacks at once, in the
calling thread. While the app itself writes values (``programmatic()``) those callbacks are
echoes, not the user, and ``is_echo()`` tells them to do nothing.
"""

from __future__ import annotations

import asyncio
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, Mapping, Sequence

import viser
from viser import _gui_handles, _messages

from annotator.core.anchors import Anchor

# viser 1.1 exports most handle classes but not this one; the typed handle dataclasses need it.
GuiProgressBarHandle = _gui_handles.GuiProgressBarHandle

_applying = threading.local()  # set while the app itself writes GUI values: their callbacks are echoes


@contextmanager
def programmatic() -> Iterator[None]:
    """Mark the GUI writes inside the block as the app's own (their callbacks see ``is_echo()``)."""
    previous = getattr(_applying, "active", False)
    _applying.active = True
    try:
        yield
    finally:
        _applying.active = previous


def is_echo() -> bool:
    """True inside ``programmatic()``: a callback fired by the app's own write, not by the user."""
    return getattr(_applying, "active", False)


def set_content(markdown: viser.GuiMarkdownHandle, text: str) -> None:
    """Set a markdown's content only when it differs: viser re-parses and re-sends it on every
    assignment, and a fan-out to many browsers assigns mostly unchanged text."""
    if markdown.content != text:
        markdown.content = text


def show_jpeg(image: viser.GuiImageHandle, jpeg: bytes) -> None:
    """Send already-encoded JPEG bytes as the image's content (no decode, no re-encode)."""
    image._data = jpeg


def set_slider_marks(slider: viser.GuiSliderHandle, anchors: Sequence[Anchor], n_frames: int,
                     view: tuple[int, int] | None = None) -> None:
    """Slider marks over ``view`` (None: the whole video): its first and last frame labelled, one
    unlabelled mark per anchor in between."""
    first, last = (0, n_frames - 1) if view is None else view
    ends = (_messages.GuiSliderMark(float(first), str(first)), _messages.GuiSliderMark(float(last), str(last)))
    inner = tuple(_messages.GuiSliderMark(float(a.frame), None) for a in anchors if first < a.frame < last)
    slider._marks = (ends[0], *inner, ends[1])


def jpeg_of(image: viser.GuiImageHandle) -> bytes:
    """The encoded bytes the image handle last sent (tests and benchmarks read what the page got)."""
    return image._data


# ---------------------------------------------------------------------------- driving handles without a browser
# Tests and benchmarks act as a browser would; what that needs of viser's internals is here too.


def fire_command(command: viser.CommandHandle) -> None:
    """Trigger a keyboard command's callbacks as viser does when its hotkey arrives."""
    for callback in command._impl.trigger_cb:
        callback(None)


def fire_upload(upload: viser.GuiUploadButtonHandle, name: str, content: bytes) -> None:
    """Deliver a file to an upload button as viser does: set its value, call its callbacks."""
    upload._impl.value = _gui_handles.UploadedFile(name, content)
    for callback in upload._impl.update_cb:
        callback(None)


def slider_marks_of(slider: viser.GuiSliderHandle) -> list[tuple[float, str | None]]:
    """The slider's marks as (value, label) pairs."""
    return [(m.value, m.label) for m in slider._marks or ()]


def handle_id(handle: viser.GuiSliderHandle) -> str:
    """The id a browser uses to address this widget in its update messages."""
    return handle._impl.uuid


def last_update_time(handle: viser.GuiSliderHandle) -> float:
    """When the handle's value last changed (from the browser or from Python)."""
    return handle._impl.update_timestamp


# ---------------------------------------------------------------------------- websocket handshakes and uploads
# viser 1.1 gives a ClientHandle nothing of its HTTP request, and buffers every part of an upload
# in memory until the file is whole; a shared server needs both (server.web.identity, the upload limit).


def on_websocket_open(server: viser.ViserServer, accept: Callable[[int, Mapping[str, str]], bool]) -> None:
    """Call ``accept(client_id, handshake_headers)`` on viser's event loop as each websocket opens,
    before viser sends it any message; when it returns False the connection is closed (1008)."""
    websock = server._websock_server

    async def opened(conn) -> None:
        connection = websock._live_connections.get(conn.client_id)
        request = getattr(connection, "request", None)
        headers: Mapping[str, str] = request.headers if request is not None else {}
        if connection is not None and not accept(conn.client_id, headers):
            await connection.close(1008, "not logged in")

    websock.on_client_connect(opened)


def close_websocket(server: viser.ViserServer, client_id: int, code: int = 1008, reason: str = "not logged in") -> None:
    """Close one client's websocket from any thread (nothing happens if it is already gone)."""
    websock = server._websock_server
    connection, loop = websock._live_connections.get(client_id), websock._background_event_loop
    if connection is not None and loop is not None:
        asyncio.run_coroutine_threadsafe(connection.close(code, reason), loop)


def on_websocket_close(server: viser.ViserServer, closed: Callable[[int], None]) -> None:
    """Call ``closed(client_id)`` once a websocket has gone (after viser's own disconnect callbacks)."""

    async def gone(conn) -> None:
        closed(conn.client_id)

    server._websock_server.on_client_disconnect(gone)


def limit_uploads(client: viser.ClientHandle, max_bytes: int, refused: Callable[[str, int], None]) -> None:
    """Refuse an upload from ``client`` that declares more than ``max_bytes`` as it starts, and drop one
    whose parts outgrow what it declared, so no more than one message of it is ever held in memory;
    ``refused(filename, bytes)`` is called for each. Call once per client."""
    states = (client.gui._current_file_upload_states, client._viser_server.gui._current_file_upload_states)

    def drop(transfer_uuid: str) -> None:
        for pending in states:
            pending.pop(transfer_uuid, None)

    def started(_client_id: int, message: _messages.FileTransferStartUpload) -> None:
        # Runs after viser's own handler (registered when the client connected) has made the state.
        declared = message.size_bytes if isinstance(message.size_bytes, int) else max_bytes + 1
        if declared > max_bytes or not isinstance(message.part_count, int) or message.part_count > max(declared, 1):
            drop(message.transfer_uuid)
            refused(str(message.filename), declared)

    def part(_client_id: int, message: _messages.FileTransferPart) -> None:
        for pending in states:
            state = pending.get(message.transfer_uuid)
            if state is not None and state["transferred_bytes"] > min(state["total_bytes"], max_bytes):
                drop(message.transfer_uuid)
                refused(str(state["filename"]), state["transferred_bytes"])
                return

    client._websock_connection.register_handler(_messages.FileTransferStartUpload, started)
    client._websock_connection.register_handler(_messages.FileTransferPart, part)
