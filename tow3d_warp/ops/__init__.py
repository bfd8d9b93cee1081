"""Torch-facing differentiable ops, each over a Warp kernel in ``tow3d_warp.kernels`` with a torch reference.

| op | module | torch reference |
|---|---|---|
| ``sample_triplane`` | ``ops.triplane`` | ``sample_triplane_torch`` |
| ``rasterize``, ``interpolate``, ``antialias``, ``render`` | ``ops.raster`` | ``*_torch`` in the same module |
| ``arap_rotations``, ``arap_energy``, ``arap_solve``, ``ArapSolver``, ``knn`` | ``ops.arap`` | ``*_torch`` in the same module |
| ``tet_grid``, ``marching_tets`` | ``ops.dmtet`` | ``marching_tets_torch`` |
| ``mesh_sdf``, ``MeshSDF`` (forward only) | ``ops.sdf`` | ``mesh_sdf_torch`` |

Names are resolved lazily so that importing one op does not import (or compile) the others.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "triplane": ["sample_triplane", "sample_triplane_torch"],
    "raster": [
        "Fragments",
        "rasterize",
        "interpolate",
        "antialias",
        "render",
        "rasterize_torch",
        "interpolate_torch",
        "antialias_torch",
        "edge_adjacency",
        "visibility_raycast",
    ],
    "camera": ["look_at", "perspective", "orbit_cameras"],
    "arap": ["knn", "arap_rotations", "arap_energy", "arap_solve", "ArapSolver", "arap_rotations_torch", "arap_energy_torch"],
    "dmtet": ["tet_grid", "marching_tets", "marching_tets_torch"],
    "sdf": ["mesh_sdf", "MeshSDF", "mesh_sdf_torch", "winding_number_torch"],
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'tow3d_warp.ops' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def __dir__():
    return __all__
