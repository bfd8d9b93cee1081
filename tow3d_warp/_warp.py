"""Warp initialisation and device mapping, done once for the whole package.

The kernel cache lives in a project-local, git-ignored folder (``.warp_cache`` next to the package when that is
writable, else ``~/.cache/tow3d_warp``), and must be chosen before ``wp.init()``: Warp appends its version.
``TOW3D_WARP_CACHE`` overrides the location.
"""

from __future__ import annotations

import os
from pathlib import Path

import warp as wp

_initialised = False


def _cache_dir() -> Path:
    env = os.environ.get("TOW3D_WARP_CACHE")
    if env:
        return Path(env)
    root = Path(__file__).resolve().parent.parent
    if os.access(root, os.W_OK):
        return root / ".warp_cache"
    return Path.home() / ".cache" / "tow3d_warp"


def init() -> None:
    """Initialise Warp quietly with the project cache. Safe to call many times."""
    global _initialised
    if _initialised:
        return
    path = _cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    wp.config.kernel_cache_dir = str(path)
    wp.config.log_level = wp.LOG_WARNING
    wp.config.verbose = False
    _quiet_init()
    _initialised = True


def _quiet_init() -> None:
    """wp.init(), with the C-level "could not find CUDA driver" line (printed on fd 2) muted when torch sees no GPU."""
    import torch

    if torch.cuda.is_available():
        wp.init()
        return
    saved = os.dup(2)
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
        wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def warp_device(device) -> str:
    """The Warp device string for a torch device (``cpu`` or ``cuda:N``)."""
    import torch

    device = torch.device(device)
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"device {device} is not supported by the Warp kernels (use cpu or cuda)")
