"""What machine a run ran on: a description for timings, and what decides a step's arithmetic.

Exact resume is bit-identical only on the machine kind that started the run: two 2-core machines
both named "AMD EPYC" trained the same run to losses that differ from step 10 (docs/results.md).
So the CPU's family, model and instruction set extensions count, not its name alone.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# /proc/cpuinfo keys that name the silicon (x86: family/model/stepping; ARM: implementer/part).
_CPU_ID_KEYS = ("cpu family", "model", "stepping", "CPU implementer", "CPU part")


# Fixed for the process: read once, not at every checkpoint (the file is large on many cores).
@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's /proc/cpuinfo fields; empty where there is none (macOS, Windows)."""
    fields: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                break
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_model() -> str:
    """E.g. "AMD EPYC (family 26, model 2, stepping 1)": the name, and the ids that tell
    same-named CPUs apart."""
    info = _cpuinfo()
    name = info.get("model name") or platform.processor() or platform.machine()
    ids = ", ".join(f"{key.removeprefix('cpu ').removeprefix('CPU ')} {info[key]}"
                    for key in _CPU_ID_KEYS if key in info)
    return f"{name} ({ids})" if ids else name


def describe() -> str:
    """One line for timings and reports: CPU, logical CPUs, operating system."""
    return f"{cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def arithmetic_fingerprint(device: torch.device) -> dict[str, str]:
    """What, besides the run's own state, decides a training step's floating-point results.

    Equal fingerprints are what exact resume needs; the kernel and the hostname are left out, as
    they do not change the arithmetic.
    """
    import torch

    info = _cpuinfo()
    flags = " ".join(sorted((info.get("flags") or info.get("Features") or "").split()))
    fingerprint = {
        "cpu": cpu_model(),
        "cpu_flags": hashlib.sha256(flags.encode()).hexdigest()[:12] if flags else "unknown",
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": str(torch.get_num_threads()),
        "torch": torch.__version__,
    }
    if device.type == "cuda":
        fingerprint["gpu"] = torch.cuda.get_device_name(device)
        fingerprint["cuda"] = str(torch.version.cuda)
    return fingerprint


def fingerprint_differences(saved: dict[str, str], current: dict[str, str]) -> list[str]:
    """``"key: saved -> current"`` for each differing field, in the current fingerprint's order."""
    return [f"{key}: {saved.get(key, 'not recorded')} -> {value}"
            for key, value in current.items() if saved.get(key) != value]
