"""Trained default generators (one per category) and the model-file format they ship in.

    from tow3d_warp.models import load_default, available
    model = load_default("chair", device="cpu")        # TrainedModel; model.generator is a float32 GET3DGenerator
    ws_geo, ws_tex = model.ws(seed=3)                    # z ~ N(0, I) from torch.Generator().manual_seed(3)
    mesh = model.mesh(seed=3)                            # GeneratedMesh(verts, faces, rgb in ~[-1, 1])

A model file is a ``torch.save`` dict read back with ``weights_only=True`` (no pickled objects):

    format            "tow3d-model"
    format_version    1 (FORMAT_VERSION)
    category          "chair" | "table" | "car" | any name
    config            dataclasses.asdict(GeneratorConfig)
    state_dict        the generator's state dict; floating tensors in float16 except both mappings' w_avg (float32)
    w_avg_geo/_tex    (w_dim,) float32: mean mapped w of the trained codes, the truncation centre
    codes_geo/_tex    (K, z_dim) float16: the auto-decoder codes of the K training shapes
    shape_names       K strings, the training shapes in code order
    sampling          {"truncation_psi": float, ...}: defaults for sampling new seeds
    metadata          {"steps", "wall_time_s", "hardware", "data", "losses", ...}: how it was trained

Any problem with a file raises :class:`ModelFileError` (a ``ValueError``) naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch

from ..generator import CheckpointError, GeneratedMesh, GeneratorConfig, GET3DGenerator, check_state_dict

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CATEGORIES",
    "ModelFileError",
    "TrainedModel",
    "default_config",
    "model_path",
    "available",
    "load_default",
    "load_model",
    "save_model",
    "model_dict",
    "seed_latents",
]

FORMAT = "tow3d-model"
FORMAT_VERSION = 1
#: categories a default model is trained for (a shipped file may be missing; see :func:`available`)
CATEGORIES = ("chair", "table", "car")
_REQUIRED = ("category", "config", "state_dict", "w_avg_geo", "w_avg_tex", "codes_geo", "codes_tex", "shape_names",
             "sampling", "metadata")
_KEEP_FP32 = ("mapping.w_avg", "mapping_geo.w_avg")


class ModelFileError(ValueError):
    """A model file is missing, unreadable, of another format/version, or inconsistent."""


def default_config(**overrides) -> GeneratorConfig:
    """The architecture of the shipped default models: GET3D's generator at a size that trains on a 2-core CPU.

    z/w 64, 4 mapping layers, tri-planes 64^2 x 32 channels per plane, synthesis blocks of 32 channels,
    tet grid 64 for extraction, world box [-0.5, 0.5]^3 (dmtet_scale 1.0). About 0.2 M parameters.
    """
    base = dict(z_dim=64, w_dim=64, mapping_layers=4, tri_plane_resolution=64, channel_base=2048, channel_max=32,
                plane_channels=32, tet_res=64, dmtet_scale=1.0)
    return GeneratorConfig.get3d_reduced(**{**base, **overrides})


# --------------------------------------------------------------------------------------------------------------
# the loaded model


def seed_latents(seed: int, z_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(z_geo, z_tex), each (1, z_dim) float32 on the CPU, drawn from ``torch.Generator().manual_seed(seed)``
    (geometry first). The same seed gives the same codes on every machine and device."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    g = torch.Generator().manual_seed(seed)
    z_geo = torch.randn(1, z_dim, generator=g)
    z_tex = torch.randn(1, z_dim, generator=g)
    return z_geo, z_tex


@dataclass(frozen=True)
class TrainedModel:
    """A loaded model file.

    Attributes:
        generator: float32 :class:`GET3DGenerator` in eval mode on the requested device; both mappings' ``w_avg``
            hold the mean w of the trained codes, so ``truncation_psi`` pulls towards the mean training shape.
        category: the category it was trained on.
        codes_geo, codes_tex: (K, z_dim) float32 codes of the K training shapes (same device).
        shape_names: names of the training shapes, in code order.
        truncation_psi: default psi for new seeds (measured at training time; see docs/MODELS.md).
        metadata: training metadata (steps, wall time, hardware, data list, final losses).
        path: the file it came from (None for an in-memory model).
    """

    generator: GET3DGenerator
    category: str
    codes_geo: torch.Tensor
    codes_tex: torch.Tensor
    shape_names: tuple[str, ...]
    truncation_psi: float
    metadata: dict
    path: Path | None = None

    @property
    def config(self) -> GeneratorConfig:
        return self.generator.config

    @property
    def device(self) -> torch.device:
        return self.generator.mapping.fc0.weight.device

    def latents(self, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_geo, z_tex) (1, z_dim) on the model's device for a seed (see :func:`seed_latents`)."""
        z_geo, z_tex = seed_latents(seed, self.config.z_dim)
        return z_geo.to(self.device), z_tex.to(self.device)

    def ws(self, seed: int, truncation_psi: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(ws_geo (1, num_ws_geo, w_dim), ws_tex (1, num_ws_tex, w_dim)) of a seed, truncated with ``psi``
        (default: the model's ``truncation_psi``)."""
        psi = self.truncation_psi if truncation_psi is None else float(truncation_psi)
        z_geo, z_tex = self.latents(seed)
        with torch.no_grad():
            return self.generator.map(z_geo, z_tex, truncation_psi=psi)

    def training_ws(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """ws of training shape ``index`` (its trained codes, no truncation)."""
        with torch.no_grad():
            return self.generator.map(self.codes_geo[index:index + 1], self.codes_tex[index:index + 1])

    def mesh(self, seed: int, truncation_psi: float | None = None) -> GeneratedMesh:
        """The extracted mesh of a seed (no gradients): verts (V, 3), faces (F, 3), rgb (V, 3) in ~[-1, 1]."""
        ws_geo, ws_tex = self.ws(seed, truncation_psi)
        with torch.no_grad():
            return self.generator.mesh(ws_geo, ws_tex)


# --------------------------------------------------------------------------------------------------------------
# writing


def _atomic_save(obj, path: Path) -> None:
    from ..export import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def model_dict(generator: GET3DGenerator, *, category: str, codes_geo: torch.Tensor, codes_tex: torch.Tensor,
               shape_names, truncation_psi: float = 1.0, sampling: dict | None = None,
               metadata: dict | None = None) -> dict:
    """The dict that :func:`save_model` writes (all tensors on the CPU, see the module docstring)."""
    if not isinstance(generator, GET3DGenerator):
        raise TypeError(f"generator must be a GET3DGenerator, got {type(generator).__name__}")
    sd = {}
    for k, v in generator.state_dict().items():
        v = v.detach().cpu()
        if v.dtype.is_floating_point:
            v = v.float() if k in _KEEP_FP32 else v.half()
        sd[k] = v.clone()
    names = [str(n) for n in shape_names]
    if codes_geo.shape != codes_tex.shape or codes_geo.dim() != 2 or codes_geo.shape[0] != len(names):
        raise ValueError(f"codes_geo {tuple(codes_geo.shape)} and codes_tex {tuple(codes_tex.shape)} must both be "
                         f"(K, z_dim) with K = len(shape_names) = {len(names)}")
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "category": str(category),
        "config": dataclasses.asdict(generator.config),
        "state_dict": sd,
        "w_avg_geo": generator.mapping_geo.w_avg.detach().float().cpu().clone(),
        "w_avg_tex": generator.mapping.w_avg.detach().float().cpu().clone(),
        "codes_geo": codes_geo.detach().cpu().half().clone(),
        "codes_tex": codes_tex.detach().cpu().half().clone(),
        "shape_names": names,
        "sampling": {"truncation_psi": float(truncation_psi), **(sampling or {})},
        "metadata": dict(metadata or {}),
    }


def save_model(path, generator: GET3DGenerator, *, category: str, codes_geo: torch.Tensor, codes_tex: torch.Tensor,
               shape_names, truncation_psi: float = 1.0, sampling: dict | None = None,
               metadata: dict | None = None) -> Path:
    """Write a model file atomically (a temporary file beside it, then a rename). The generator's ``w_avg``
    buffers are stored as they are: set them to the mean w of the codes first (the training loop does).
    Returns the path."""
    path = Path(os.fspath(path))
    obj = model_dict(generator, category=category, codes_geo=codes_geo, codes_tex=codes_tex, shape_names=shape_names,
                     truncation_psi=truncation_psi, sampling=sampling, metadata=metadata)
    _atomic_save(obj, path)
    return path


# --------------------------------------------------------------------------------------------------------------
# reading


def _read(path: Path) -> dict:
    src = str(path)
    if not path.exists():
        raise ModelFileError(f"{src}: no such model file")
    if not path.is_file():
        raise ModelFileError(f"{src}: not a file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise ModelFileError(f"{src}: cannot be read ({exc.strerror})") from None
    if head != b"PK\x03\x04":
        raise ModelFileError(f"{src}: not a tow3d model file (not written by torch.save)")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        if bad is not None:
            raise zipfile.BadZipFile(bad)
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ModelFileError(f"{src}: not a tow3d model file (holds objects a weights-only load refuses)") from exc
    except Exception as exc:  # noqa: BLE001 - torch/zipfile raise many types for broken archives
        raise ModelFileError(f"{src}: corrupt or truncated model file") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ModelFileError(f"{src}: not a tow3d model file (no 'format': {FORMAT!r} entry)")
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{src}: unsupported model format version {version!r} "
                             f"(this tow3d_warp reads version {FORMAT_VERSION})")
    for key in _REQUIRED:
        if key not in obj:
            raise ModelFileError(f"{src}: missing entry {key!r}")
    return obj


def _tensor(obj: dict, key: str, shape: tuple, src: str) -> torch.Tensor:
    v = obj[key]
    if not isinstance(v, torch.Tensor) or not v.dtype.is_floating_point:
        raise ModelFileError(f"{src}: entry {key!r} is not a floating-point tensor")
    if tuple(v.shape) != tuple(shape):
        raise ModelFileError(f"{src}: entry {key!r} has shape {tuple(v.shape)}, expected {tuple(shape)}")
    if not bool(torch.isfinite(v).all()):
        raise ModelFileError(f"{src}: entry {key!r} contains NaN or Inf values")
    return v.float()


def load_model(path, device=None, *, sampler: str = "auto") -> TrainedModel:
    """Load any model file (the shipped ones or one written by ``tow3d train``) as a float32 model on ``device``
    (default: the CPU). Raises :class:`ModelFileError` naming the file and the first problem found."""
    path = Path(os.fspath(path))
    src = str(path)
    obj = _read(path)
    cfg_dict = obj["config"]
    if not isinstance(cfg_dict, dict):
        raise ModelFileError(f"{src}: entry 'config' is not a dict")
    try:
        config = GeneratorConfig(**cfg_dict)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{src}: invalid config ({exc})") from None
    sd = obj["state_dict"]
    if not isinstance(sd, dict):
        raise ModelFileError(f"{src}: entry 'state_dict' is not a dict")
    try:
        check_state_dict(sd, config, source=src)
    except CheckpointError as exc:
        raise ModelFileError(str(exc)) from None
    names = obj["shape_names"]
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise ModelFileError(f"{src}: entry 'shape_names' is not a list of strings")
    k = len(names)
    codes_geo = _tensor(obj, "codes_geo", (k, config.z_dim), src)
    codes_tex = _tensor(obj, "codes_tex", (k, config.z_dim), src)
    w_avg_geo = _tensor(obj, "w_avg_geo", (config.w_dim,), src)
    w_avg_tex = _tensor(obj, "w_avg_tex", (config.w_dim,), src)
    sampling, metadata = obj["sampling"], obj["metadata"]
    if not isinstance(sampling, dict) or not isinstance(metadata, dict):
        raise ModelFileError(f"{src}: entries 'sampling' and 'metadata' must be dicts")
    psi = sampling.get("truncation_psi", 1.0)
    if isinstance(psi, bool) or not isinstance(psi, (int, float)):
        raise ModelFileError(f"{src}: sampling 'truncation_psi' is not a number")

    device = torch.device("cpu") if device is None else torch.device(device)
    gen = GET3DGenerator(config, sampler=sampler)
    gen.load_state_dict({key: v.float() for key, v in sd.items()}, strict=True)
    gen.mapping_geo.w_avg.copy_(w_avg_geo)
    gen.mapping.w_avg.copy_(w_avg_tex)
    gen = gen.to(device).eval().requires_grad_(False)
    return TrainedModel(
        generator=gen,
        category=str(obj["category"]),
        codes_geo=codes_geo.to(device),
        codes_tex=codes_tex.to(device),
        shape_names=tuple(names),
        truncation_psi=float(psi),
        metadata=metadata,
        path=path,
    )


def model_path(category: str) -> Path:
    """Where the shipped model of a category lives inside the package (it may not exist)."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    return Path(__file__).resolve().parent / f"{category}.pt"


def available() -> tuple[str, ...]:
    """Categories whose default model file is shipped in this install."""
    return tuple(c for c in CATEGORIES if model_path(c).is_file())


def load_default(category: str, device=None, *, sampler: str = "auto") -> TrainedModel:
    """The shipped default model of ``category`` ('chair', 'table', 'car') on ``device`` (default: the CPU)."""
    path = model_path(category)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file (the default {category} model is not shipped in this "
                             f"install; train one with `tow3d train --category {category}`)")
    return load_model(path, device, sampler=sampler)
