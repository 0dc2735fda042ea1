"""Write RGB frames to an H.264 mp4 (PyAV/libx264): synthetic drives, test and benchmark videos."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import av
import numpy as np


def write_h264(
    path: str | Path,
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    gop: int = 250,
    crf: int = 23,
    preset: str = "veryfast",
) -> int:
    """Encode RGB uint8 frames (H, W, 3; even H and W) to ``path``; returns the number written.

    ``gop`` is the keyframe interval: a long GOP makes codec seeking slow and inexact, which is
    exactly what the frame-exactness tests and ``bench/frames.py`` need.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with av.open(str(path), "w") as container:
        stream = None
        for frame in frames:
            if stream is None:
                h, w = frame.shape[:2]
                stream = container.add_stream("libx264", rate=round(fps) if float(fps).is_integer() else fps)
                stream.width, stream.height = w, h
                stream.pix_fmt = "yuv420p"
                stream.options = {"g": str(gop), "keyint_min": str(gop), "sc_threshold": "0",
                                  "crf": str(crf), "preset": preset}
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            for packet in stream.encode(vf):
                container.mux(packet)
            n += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    if n == 0:
        path.unlink(missing_ok=True)
        raise ValueError(f"{path}: no frames to write")
    return n
