"""What CPU a figure was measured on: the model and the flags that decide torch's speed.

bf16 is fast only with AMX or AVX512-BF16 (elsewhere it is emulated: a bf16 matmul ran at 17
GFLOP/s); int8 needs VNNI; AVX2 is the floor of most laptops. Every bench prints
``machine_line()`` beside its figures, so figures from different boxes are never compared blind.

A box without AMX can be stood in for on one with it: ``ONEDNN_MAX_CPU_ISA=AVX512_CORE``
(oneDNN, which runs torch's convolutions and bf16 matmuls, then uses no AMX or AVX512-BF16:
measured here, a bf16 matmul fell from 828 to 25 GFLOP/s, against 17 on a real box without AMX)
with ``ATEN_CPU_CAPABILITY=avx512``. :func:`bf16_allowed_by_isa_cap` and :func:`machine_line`
honour the cap, so ``precision="auto"`` picks what it would pick there and the figures say so.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

SPEED_FLAGS = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx2")

# oneDNN's ISA names in rising order (its docs, "CPU ISA hints"); from AVX512_CORE_BF16 on bf16 is native.
ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
               "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX", "AVX512_CORE_AMX",
               "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16", "DEFAULT", "ALL")
_FIRST_NATIVE_BF16 = ONEDNN_ISAS.index("AVX512_CORE_BF16")


def onednn_isa_cap(environ: dict | None = None) -> str | None:
    """The ISA oneDNN is capped at by ``ONEDNN_MAX_CPU_ISA`` (or the older ``DNNL_MAX_CPU_ISA``),
    upper-cased, or None when no cap is set."""
    env = os.environ if environ is None else environ
    cap = (env.get("ONEDNN_MAX_CPU_ISA") or env.get("DNNL_MAX_CPU_ISA") or "").strip().upper()
    return cap or None


def bf16_allowed_by_isa_cap(environ: dict | None = None) -> bool:
    """False when oneDNN is capped below AVX512_CORE_BF16 (bf16 would be emulated whatever the CPU
    has); True with no cap, an unknown name (oneDNN's own choice stands) or a cap at or above it."""
    cap = onednn_isa_cap(environ)
    return cap not in ONEDNN_ISAS or ONEDNN_ISAS.index(cap) >= _FIRST_NATIVE_BF16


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
            "cores": os.cpu_count(), "onednn_isa_cap": onednn_isa_cap()}


def machine_line(description: dict | None = None) -> str:
    """One line for a bench's output: 'CPU: MODEL · flags · N cores · load a, b, c', and the oneDNN
    ISA cap when one is set (the figures then stand for a lesser CPU)."""
    d = description or cpu_description()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    cap = onednn_isa_cap()
    capped = f" · oneDNN capped at {cap} (emulating a CPU without it)" if cap else ""
    return (f"CPU: {d['model']} · {', '.join(d['flags']) or 'no AVX2/AVX-512/AMX'} · {d['cores']} cores · "
            f"load {load}{capped}")
