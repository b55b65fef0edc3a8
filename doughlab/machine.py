"""The machine a result was measured on: CPU model, cores, memory, load, OS and library versions; and the memory
available now (for the budgets of the simulator's kept segments and SAC's replay buffer).

The project's hosts differ between sessions (the same "2-core x86_64" has been an Intel Xeon and an AMD EPYC), so
every report and benchmark JSON records the CPU model beside its numbers.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def machine_info() -> dict[str, Any]:
    """CPU model, core count, memory, 1-minute load average, OS and library versions (for reports and benchmarks)."""
    info: dict[str, Any] = {"platform": platform.platform(), "python": platform.python_version(),
                            "cpu_count": os.cpu_count()}
    if hasattr(os, "getloadavg"):
        info["load_avg_1min"] = round(os.getloadavg()[0], 2)
    try:
        info["cores_available"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_gb"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    for mod in ("torch", "warp", "numpy"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            pass
    try:
        import torch

        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        info["torch_cpu_capability"] = torch_cpu_capability()
    except Exception:  # noqa: BLE001
        info.setdefault("cuda", None)
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
        info["cpu_bf16"] = any(f in flags.split() for f in ("avx512_bf16", "amx_bf16"))
    except (OSError, StopIteration):
        pass
    return info


def torch_cpu_capability() -> str | None:
    """The CPU kernels torch runs here (``DEFAULT``, ``AVX2``, ``AVX512``, …; None where unknown): bfloat16 is fast only
    with native support (README "Precision")."""
    try:
        import torch

        return torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 — no torch, an older one or an unusual build
        return None


def available_memory() -> int | None:
    """Bytes of memory available now (``MemAvailable`` of /proc/meminfo; None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
