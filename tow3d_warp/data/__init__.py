"""Training data for the default models (issue 4): shapes with signed distances and colours.

| module | what |
|---|---|
| ``data.procedural`` | seeded parametric chairs, tables and cars with analytic SDFs, colours and parameter edits |
| ``data.sweethome`` | the real CC0/CC-BY furniture and car meshes of Debian's sweethome3d-furniture, with a fixed held-out split |

:class:`SDFSamples` is the one sample container every data module returns. Public names of the modules are
resolved lazily (as in ``tow3d_warp.ops``), so importing this package imports none of them; a module adds its
names to ``_EXPORTS``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SDFSamples:
    """Points with signed distance (POSITIVE INSIDE) and colour: ``points (N, 3)``, ``sdf (N,)``, ``rgb (N, 3)`` in
    ``[0, 1]``, float32 tensors on one device."""

    points: torch.Tensor
    sdf: torch.Tensor
    rgb: torch.Tensor

    def __post_init__(self):
        for name in ("points", "sdf", "rgb"):
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"SDFSamples.{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dtype != torch.float32:
                raise TypeError(f"SDFSamples.{name} must be float32, got {str(t.dtype).replace('torch.', '')}")
        n = self.points.shape[0]
        if self.points.shape != (n, 3) or self.sdf.shape != (n,) or self.rgb.shape != (n, 3):
            raise ValueError(
                "SDFSamples needs points (N, 3), sdf (N,), rgb (N, 3); got "
                f"{tuple(self.points.shape)}, {tuple(self.sdf.shape)}, {tuple(self.rgb.shape)}"
            )
        if not (self.points.device == self.sdf.device == self.rgb.device):
            raise ValueError("SDFSamples tensors must be on one device")

    def __len__(self) -> int:
        return self.points.shape[0]

    def to(self, device) -> "SDFSamples":
        return SDFSamples(self.points.to(device), self.sdf.to(device), self.rgb.to(device))

    @staticmethod
    def cat(parts) -> "SDFSamples":
        parts = list(parts)
        if not parts:
            raise ValueError("SDFSamples.cat needs at least one SDFSamples")
        return SDFSamples(*(torch.cat([getattr(p, k) for p in parts]) for k in ("points", "sdf", "rgb")))


_EXPORTS = {
    "procedural": [
        "CATEGORIES",
        "EDITABLE",
        "FLOOR",
        "HALF_EXTENT",
        "PARAM_RANGES",
        "ChairParams",
        "TableParams",
        "CarParams",
        "ParamEdit",
        "ProceduralShape",
        "sample_params",
        "params_from_dict",
        "make_shape",
        "handle_point",
        "handle_points",
        "edit_range",
        "edit_shape",
        "sample_edit",
    ],
    "sweethome": ["catalog", "load_mesh", "split", "MeshShape", "credits", "HELDOUT_IDS", "is_available"],
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(["SDFSamples", *_WHERE])


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'tow3d_warp.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def __dir__():
    return __all__
