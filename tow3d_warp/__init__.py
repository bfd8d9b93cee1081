"""tow3d_warp: interactive point-based mesh editing on 3D generators (ToW3D), with Warp kernels bridged to torch."""

from __future__ import annotations

import importlib.util as _ilu
import sys as _sys
from pathlib import Path as _Path

__version__ = "0.1.0"


def _alias_kernels() -> None:
    """The Warp kernels live in the top-level ``kernels/`` folder; an install maps it to ``tow3d_warp.kernels``.
    Run from a source tree without installing (PYTHONPATH=.), alias it here so both layouts import the same."""
    if "tow3d_warp.kernels" in _sys.modules or _ilu.find_spec("tow3d_warp.kernels") is not None:
        return
    folder = _Path(__file__).resolve().parent.parent / "kernels"
    if not (folder / "__init__.py").is_file():
        return
    spec = _ilu.spec_from_file_location("tow3d_warp.kernels", folder / "__init__.py",
                                        submodule_search_locations=[str(folder)])
    module = _ilu.module_from_spec(spec)
    _sys.modules["tow3d_warp.kernels"] = module
    spec.loader.exec_module(module)


_alias_kernels()
