"""What machine a figure came from: the CPU's model and widest vector ISA.

Used by the benchmarks under experiments/. The 2-core VMs that ran them changed (an Intel Xeon with AVX512 until 2026-12-17, an
AMD EPYC with AVX2 after, the EPYC training HEPN ~2.4x faster), so every benchmark header
and every run's timing record names the CPU beside its timings.
"""
from __future__ import annotations

import platform
from pathlib import Path


def cpu_model() -> str:
    """e.g. "AMD EPYC, avx2"; the platform's processor name where /proc/cpuinfo is missing."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines()
                 if line.startswith("model name")), platform.machine())
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines()
                      if line.startswith("flags")), []))
    isa = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    return f"{name}, {isa}" if isa else name
