"""The GUI adapter: the one module that touches viser's internals, and the app's echo guard.

viser 1.1 has no public way to push already-encoded JPEG bytes to an image (``.image = array``
re-encodes) or to change a slider's marks after it is made; both are single attribute writes on
the handle, done here so a viser upgrade breaks one file. Everything else in ``server.web`` uses
viser's public API.

The echo guard: setting ``handle.value`` from Python fires that handle's callbacks at once, in the
calling thread. While the app itself writes values (``programmatic()``) those callbacks are
echoes, not the user, and ``is_echo()`` tells them to do nothing.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator, Sequence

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


def show_jpeg(image: viser.GuiImageHandle, jpeg: bytes) -> None:
    """Send already-encoded JPEG bytes as the image's content (no decode, no re-encode)."""
    image._data = jpeg


def set_slider_marks(slider: viser.GuiSliderHandle, anchors: Sequence[Anchor], n_frames: int) -> None:
    """Slider marks: the first and last frame labelled, one unlabelled mark per anchor in between."""
    ends = (_messages.GuiSliderMark(0.0, "0"), _messages.GuiSliderMark(float(n_frames - 1), str(n_frames - 1)))
    inner = tuple(_messages.GuiSliderMark(float(a.frame), None) for a in anchors if 0 < a.frame < n_frames - 1)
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
