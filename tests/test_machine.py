"""The CPU description every bench prints beside its figures (annotator.core.machine)."""

from __future__ import annotations

from annotator.core.machine import cpu_description, machine_line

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
