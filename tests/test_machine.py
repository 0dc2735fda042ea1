"""The CPU description every bench prints beside its figures (annotator.core.machine)."""

from __future__ import annotations

import pytest
import torch

from annotator.core.machine import bf16_allowed_by_isa_cap, cpu_description, machine_line, onednn_isa_cap
from annotator.method.train import bf16_is_fast, resolve_precision

CPUINFO = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 avx512f avx512bw
processor\t: 1
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 avx512f avx512bw
"""


def test_the_model_and_the_flags_that_decide_speed_are_read_once() -> None:
    d = cpu_description(CPUINFO)
    assert d["model"] == "Intel(R) Xeon(R) Processor @ 2.00GHz"
    assert d["flags"] == ["avx512f", "avx2"]  # no AMX, no AVX512-BF16: bf16 would be emulated here
    line = machine_line(d)
    assert line.startswith("CPU: Intel(R) Xeon(R) Processor @ 2.00GHz · avx512f, avx2 · ") and " cores · load " in line


def test_a_cpu_without_any_of_the_flags_says_so() -> None:
    assert "no AVX2/AVX-512/AMX" in machine_line(cpu_description("model name : Old\nflags : fpu sse2\n"))


def test_the_onednn_cap_is_read_from_either_name_upper_cased() -> None:
    assert onednn_isa_cap({}) is None
    assert onednn_isa_cap({"ONEDNN_MAX_CPU_ISA": "avx512_core"}) == "AVX512_CORE"
    assert onednn_isa_cap({"DNNL_MAX_CPU_ISA": "AVX2"}) == "AVX2"
    assert onednn_isa_cap({"ONEDNN_MAX_CPU_ISA": " "}) is None


@pytest.mark.parametrize(("cap", "allowed"), [
    (None, True), ("AVX2", False), ("AVX512_CORE", False), ("AVX512_CORE_VNNI", False),
    ("AVX512_CORE_BF16", True), ("AVX512_CORE_AMX", True), ("DEFAULT", True), ("SOMETHING_NEWER", True),
])
def test_bf16_is_allowed_only_at_or_above_avx512_bf16(cap: str | None, allowed: bool) -> None:
    assert bf16_allowed_by_isa_cap({} if cap is None else {"ONEDNN_MAX_CPU_ISA": cap}) is allowed


def test_a_cap_below_bf16_makes_auto_pick_fp32_and_the_line_say_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")
    cpu = torch.device("cpu")
    assert not bf16_is_fast(cpu) and resolve_precision(cpu, "auto") == "fp32"
    assert resolve_precision(cpu, "bf16") == "bf16"  # asked for explicitly, it stays
    assert machine_line(cpu_description(CPUINFO)).endswith(" · oneDNN capped at AVX512_CORE (emulating a CPU without it)")
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    assert "capped" not in machine_line(cpu_description(CPUINFO))
