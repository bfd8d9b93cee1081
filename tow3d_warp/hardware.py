"""One description of the machine for every record the project writes (model files, profiles, reports)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

__all__ = ["cpu_model", "cpu_name", "device_description"]


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_name() -> str:
    """CPU model and the number of cores this process may use, e.g. 'Intel(R) Xeon(R) Processor, 2 cores'."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    return f"{cpu_model()}, {cores} cores"


def device_description(device: torch.device) -> str:
    """The card's name for a CUDA device, else the CPU, its cores and torch's thread count."""
    device = torch.device(device)
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA)"
    return f"{cpu_name()}, torch {torch.get_num_threads()} threads"
