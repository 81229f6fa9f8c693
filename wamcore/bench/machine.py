"""What machine a benchmark ran on, and its peak memory (no psutil: /proc and resource)."""

from __future__ import annotations

import os
import platform
import resource

import torch


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> list[str]:
    """The matmul-relevant ISA flags (AVX-512, AMX), from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = line.split(":", 1)[1].split()
                    return sorted(x for x in flags if x.startswith(("avx512", "amx", "avx2", "fma")))
    except OSError:
        pass
    return []


def machine_info(device: torch.device) -> dict:
    info = {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_flags": cpu_flags(),
        "torch_threads": torch.get_num_threads(),
        "mkldnn_bf16": bool(getattr(torch.backends.mkldnn, "is_available", lambda: False)()),
        "device": str(device),
        "cuda_available": torch.cuda.is_available(),
    }
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    info["mem_total_gib"] = round(int(line.split()[1]) / 2**20, 2)
    except OSError:
        pass
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info["gpu_name"] = props.name
        info["gpu_memory_gib"] = round(props.total_memory / 2**30, 2)
        info["cuda_version"] = torch.version.cuda
    return info


class PeakMemory:
    """Peak resident memory of this process since ``reset`` (Linux VmHWM, reset through
    /proc/self/clear_refs) and, on CUDA, ``torch.cuda.max_memory_allocated``.

    Where clear_refs cannot be written the CPU peak is ru_maxrss since process start, and
    ``cpu_scope`` says so."""

    def __init__(self, device: torch.device):
        self.device = device
        self.cpu_scope = "since reset"

    def reset(self) -> None:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            self.cpu_scope = "since process start"
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)

    @staticmethod
    def _status_kib(key: str) -> int | None:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith(key + ":"):
                        return int(line.split()[1])
        except OSError:
            return None
        return None

    def read(self) -> dict:
        hwm = self._status_kib("VmHWM") if self.cpu_scope == "since reset" else None
        if hwm is None:
            hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
            self.cpu_scope = "since process start"
        out = {"peak_rss_gib": round(hwm / 2**20, 3), "peak_rss_scope": self.cpu_scope}
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            out["cuda_max_allocated_gib"] = round(torch.cuda.max_memory_allocated(self.device) / 2**30, 3)
            out["cuda_max_reserved_gib"] = round(torch.cuda.max_memory_reserved(self.device) / 2**30, 3)
        return out
