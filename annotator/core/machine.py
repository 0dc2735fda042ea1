"""What CPU a figure was measured on: the model and the flags that decide torch's speed.

bf16 is fast only with AMX or AVX512-BF16 (elsewhere it is emulated: a bf16 matmul ran at 17
GFLOP/s); int8 needs VNNI; AVX2 is the floor of most laptops. Every bench prints
``machine_line()`` beside its figures, so figures from different boxes are never compared blind.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

SPEED_FLAGS = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx2")


def cpu_description(cpuinfo: str | None = None) -> dict:
    """``{"model", "flags" (those of SPEED_FLAGS present), "cores"}`` from /proc/cpuinfo (or the
    text given); the model falls back to platform.processor() where there is no /proc."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    info: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        info.setdefault(key.strip(), value.strip())
    flags = set(info.get("flags", "").split())
    return {"model": info.get("model name", platform.processor()), "flags": [f for f in SPEED_FLAGS if f in flags],
            "cores": os.cpu_count()}


def machine_line(description: dict | None = None) -> str:
    """One line for a bench's output: 'CPU: MODEL · flags · N cores · load a, b, c'."""
    d = description or cpu_description()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return (f"CPU: {d['model']} · {', '.join(d['flags']) or 'no AVX2/AVX-512/AMX'} · {d['cores']} cores · "
            f"load {load}")
