"""Shared fixtures: every device-generic test runs on each available device (cpu always, cuda:0 if present)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tow3d_warp import _warp

DEVICES = ["cpu"] + (["cuda:0"] if torch.cuda.is_available() else [])
SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", DEVICES)


@pytest.fixture(scope="session", autouse=True)
def _warp_session():
    """Initialise Warp once per session with the project-local kernel cache."""
    _warp.init()


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"../shared not found at {SHARED}: the reference data lives there (present in CI)")
    return SHARED
