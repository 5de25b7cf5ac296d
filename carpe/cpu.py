"""The CPU features that change what the models compute: which int8 and float kernels onnxruntime, torch and the
BLAS pick. Recorded in every session beside the models' identities, so that a replay that re-embeds on another
machine can say that its embeddings may differ from the recording's, and why.

Only the features that select kernels are kept (not the whole flag list, which differs between two machines that
compute alike): on x86-64 avx2, avx512 (avx512f), vnni (avx512_vnni or avx_vnni: int8 dot products summed in
32 bits) and amx (amx_int8); on ARM neon (asimd), dotprod (asimddp), i8mm and sve.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

# flag in /proc/cpuinfo -> the name carpe reports (several flags may give one name)
_X86_FLAGS = {
    "avx2": "avx2",
    "avx512f": "avx512",
    "avx512_vnni": "vnni",
    "avx_vnni": "vnni",
    "amx_int8": "amx",
}
_ARM_FLAGS = {"asimd": "neon", "asimddp": "dotprod", "i8mm": "i8mm", "sve": "sve"}
X86_MACHINES = ("x86_64", "amd64", "i686", "i386")  # platform.machine() of an x86 CPU, lowercased
X86_NAMES = ("avx2", "avx512", "vnni", "amx")
ARM_NAMES = ("neon", "dotprod", "i8mm", "sve")


@dataclass(frozen=True)
class CpuFeatures:
    """What a machine's CPU offers the kernels (sorted names), its architecture and model name."""

    machine: str  # platform.machine(): x86_64, aarch64, arm64, ...
    features: tuple[str, ...]
    model: str = ""

    @property
    def is_x86(self) -> bool:
        return self.machine.lower() in X86_MACHINES

    def describe(self) -> str:
        """One line: `x86_64 (AMD EPYC): avx2, no avx512, no vnni, no amx`."""
        names = X86_NAMES if self.is_x86 else ARM_NAMES if self.machine.lower() in ("aarch64", "arm64") else ()
        have = set(self.features)
        listed = ", ".join(name if name in have else f"no {name}" for name in names) or "features unknown"
        model = f" ({self.model})" if self.model else ""
        return f"{self.machine}{model}: {listed}"

    def to_dict(self) -> dict[str, object]:
        return {"machine": self.machine, "features": list(self.features), "model": self.model}

    def kernel_key(self) -> tuple[str, tuple[str, ...]]:
        """What two machines must share to compute the same embeddings: the architecture and the features."""
        return (self.machine.lower().replace("amd64", "x86_64").replace("arm64", "aarch64"), self.features)


def parse_cpuinfo(text: str, machine: str) -> CpuFeatures:
    """The features named in a /proc/cpuinfo text (its first processor's `flags` or `Features` line)."""
    flags: set[str] = set()
    model = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("flags", "features") and not flags:
            flags = set(value.split())
        elif key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
    table = _X86_FLAGS if machine.lower() in X86_MACHINES else _ARM_FLAGS
    return CpuFeatures(machine, tuple(sorted({name for flag, name in table.items() if flag in flags})), model)


@lru_cache(maxsize=1)
def cpu_features() -> CpuFeatures:
    """This machine's features (Linux: /proc/cpuinfo; elsewhere the architecture alone, and an Apple or other ARM
    CPU counted as having neon, which every 64-bit ARM CPU has)."""
    machine = platform.machine() or "unknown"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        try:
            return parse_cpuinfo(cpuinfo.read_text(errors="replace"), machine)
        except OSError:
            pass
    if machine.lower() in ("aarch64", "arm64"):
        return CpuFeatures(machine, ("neon",), platform.processor())
    return CpuFeatures(machine, (), platform.processor())
