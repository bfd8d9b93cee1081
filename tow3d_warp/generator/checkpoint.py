"""Load official GET3D checkpoints (``{'G_ema': state_dict, 'G': ..., ...}`` or a bare state dict) strictly.

The architecture is inferred from the keys and shapes (or a given config is checked against them); dmtet_scale
and tet_res are not stored in a checkpoint and must be passed (1.0 car/motorbike, 0.8 chair/table; 90).
Any problem raises :class:`CheckpointError` naming the file and the first offending key.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import zipfile
from pathlib import Path

import torch

from .config import GeneratorConfig
from .network import GET3DGenerator

__all__ = ["CheckpointError", "load_get3d_checkpoint", "infer_config", "expected_shapes", "check_state_dict",
           "read_state_dict"]

_TRI = "synthesis.generator.tri_plane_synthesis"
_MLP = "synthesis.generator.mlp_synthesis_{}.layers.{}.weight"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read, or whose generator state dict does not fit the architecture."""


def expected_shapes(config: GeneratorConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the state dict GET3D's generator has for ``config`` (in GET3D's key order)."""
    with torch.device("meta"):
        g = GET3DGenerator(config, sampler="torch")
    return {k: tuple(v.shape) for k, v in g.state_dict().items()}


def _shape(sd, key: str, source: str) -> tuple[int, ...]:
    if key not in sd:
        raise CheckpointError(f"{source}: missing key {key!r}")
    v = sd[key]
    if not isinstance(v, torch.Tensor):
        raise CheckpointError(f"{source}: key {key!r} is a {type(v).__name__}, not a tensor")
    return tuple(v.shape)


def _dim(sd, key: str, source: str, ndim: int, axis: int) -> int:
    shape = _shape(sd, key, source)
    if len(shape) != ndim:
        raise CheckpointError(f"{source}: key {key!r} has shape {shape}, expected a {ndim}-d tensor")
    return shape[axis]


def infer_config(state_dict: dict, *, dmtet_scale: float = 1.0, tet_res: int = 90,
                 source: str = "state dict") -> GeneratorConfig:
    """The GeneratorConfig whose architecture has these keys and shapes (dmtet_scale/tet_res are not stored).

    Each field is read from one key; the full key/shape check is :func:`check_state_dict`.
    """
    sd = state_dict
    z_dim = _dim(sd, "mapping_geo.fc0.weight", source, 2, 1)
    w_dim = _dim(sd, "mapping_geo.fc0.weight", source, 2, 0)
    mapping_layers = 0
    while f"mapping_geo.fc{mapping_layers}.weight" in sd:
        mapping_layers += 1
    pat = re.compile(re.escape(_TRI) + r"\.b(\d+)\.conv1\.weight$")
    res = sorted(int(m.group(1)) for k in sd if (m := pat.match(k)))
    if not res:
        raise CheckpointError(f"{source}: missing key {_TRI + '.b4.conv1.weight'!r}")
    channels = {r: _dim(sd, f"{_TRI}.b{r}.conv1.weight", source, 4, 0) for r in res}
    channel_max = max(channels.values())
    # channels = min(base // r, max): any block below the max pins base (to within r); take the smallest
    below = [c * r for r, c in channels.items() if c < channel_max]
    channel_base = min(below) if below else channel_max * max(res)
    plane_out = _dim(sd, f"{_TRI}.b4.togeo.weight", source, 4, 0)
    if plane_out % 3:
        raise CheckpointError(f"{source}: key {_TRI + '.b4.togeo.weight'!r} has {plane_out} output channels, "
                              "not a multiple of 3 (three planes)")
    n_layers = 0
    while _MLP.format("sdf", n_layers) in sd:
        n_layers += 1
    try:
        return GeneratorConfig(
            z_dim=z_dim,
            w_dim=w_dim,
            mapping_layers=mapping_layers,
            tri_plane_resolution=max(res),
            channel_base=channel_base,
            channel_max=channel_max,
            plane_channels=plane_out // 3,
            feat_channel=_dim(sd, _MLP.format("tex", 1), source, 2, 0),
            mlp_latent_channel=_dim(sd, _MLP.format("sdf", 0), source, 2, 0),
            n_implicit_layer=max(n_layers - 1, 1),
            tet_res=tet_res,
            dmtet_scale=dmtet_scale,
        )
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{source}: not a GET3D generator architecture: {exc}") from exc


def check_state_dict(state_dict: dict, config: GeneratorConfig, source: str = "state dict") -> None:
    """Raise CheckpointError naming the first missing, unexpected or mis-shaped key (or non-finite tensor)."""
    want = expected_shapes(config)
    missing = [k for k in want if k not in state_dict]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise CheckpointError(f"{source}: missing key {missing[0]!r}{more}")
    unexpected = [k for k in state_dict if k not in want]
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise CheckpointError(f"{source}: unexpected key {unexpected[0]!r}{more}")
    for k, shape in want.items():
        v = state_dict[k]
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{source}: key {k!r} is a {type(v).__name__}, not a tensor")
        if tuple(v.shape) != shape:
            raise CheckpointError(f"{source}: key {k!r} has shape {tuple(v.shape)}, expected {shape}")
        if not v.dtype.is_floating_point:
            raise CheckpointError(f"{source}: key {k!r} has dtype {v.dtype}, expected a floating-point tensor")
        # a sum is finite whenever every element is (NaN/Inf propagate); only then is the full test needed
        if not bool(torch.isfinite(v.sum())) and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{source}: key {k!r} contains NaN or Inf values")


def _keep_storage(storage, location):
    return storage


def read_state_dict(path, map_location=None, *, which: str = "G_ema", allow_pickle: bool = False) -> dict:
    """Read the generator state dict from a checkpoint file (``obj[which]`` or a bare state dict)."""
    path = Path(os.fspath(path))
    source = str(path)
    if not path.is_file():
        raise CheckpointError(f"{source}: no such checkpoint file")
    with open(path, "rb") as fh:
        head = fh.read(4)
    is_zip = head[:4] == b"PK\x03\x04"
    is_legacy = head[:1] == b"\x80"  # a pickle stream: torch's legacy (pre-1.6) format
    if not (is_zip or is_legacy):
        raise CheckpointError(f"{source}: not a PyTorch checkpoint (expected a file written by torch.save)")
    if is_zip:
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise CheckpointError(f"{source}: truncated or corrupt checkpoint ({exc})") from None
        if not any(n.endswith("data.pkl") for n in names):
            raise CheckpointError(f"{source}: not a PyTorch checkpoint (a zip archive without data.pkl)")
    if map_location is None:
        map_location = _keep_storage  # tensors land on the CPU whatever device they were saved from
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if not allow_pickle:
            raise CheckpointError(
                f"{source}: holds objects that a weights-only load refuses; pass allow_pickle=True only if you "
                f"trust the file ({str(exc).splitlines()[0]})"
            ) from None
        try:
            obj = torch.load(path, map_location=map_location, weights_only=False)
        except Exception as exc2:  # noqa: BLE001 - any failure here means a broken file
            raise CheckpointError(f"{source}: truncated or corrupt checkpoint ({exc2})") from None
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError/EOFError/... for broken archives
        raise CheckpointError(f"{source}: truncated or corrupt checkpoint ({exc})") from None
    if isinstance(obj, dict) and which in obj:
        sd = obj[which]
        if hasattr(sd, "state_dict") and callable(sd.state_dict):  # a pickled module (allow_pickle=True)
            sd = sd.state_dict()
    elif isinstance(obj, dict) and any(isinstance(k, str) and k.startswith("mapping") for k in obj):
        sd = obj
    else:
        keys = sorted(map(str, obj))[:8] if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"{source}: no generator state dict (expected a dict with {which!r} or a bare "
                              f"GET3D state dict; found {keys})")
    if not isinstance(sd, dict):
        raise CheckpointError(f"{source}: {which!r} is a {type(sd).__name__}, not a state dict")
    return sd


def load_get3d_checkpoint(
    path,
    map_location=None,
    *,
    config: GeneratorConfig | None = None,
    dmtet_scale: float | None = None,
    tet_res: int | None = None,
    which: str = "G_ema",
    sampler: str = "auto",
    allow_pickle: bool = False,
) -> GET3DGenerator:
    """Build a :class:`GET3DGenerator` from an official GET3D ``.pt`` file and load its weights strictly.

    Args:
        path: the checkpoint, ``{'G_ema': state_dict, 'G': ..., 'D': ...}`` (``which`` picks the entry) or a bare
            generator state dict.
        map_location: as for ``torch.load``; the generator lives where the tensors land (by default the CPU,
            whatever device the file was saved from).
        config: check the file against this config instead of inferring one.
        dmtet_scale: 1.0 for car/motorbike, 0.8 for chair/table (default 1.0, or config's).
        tet_res: DMTet grid resolution (default 90, or config's).
        which: the checkpoint entry to load ('G_ema' for inference).
        sampler: tri-plane sampler of the generator ('auto', 'warp', 'torch').
        allow_pickle: fall back to a full (unsafe) unpickle when a weights-only load refuses the file.

    Returns:
        The generator in eval mode, on the device of the loaded tensors.

    Raises:
        CheckpointError: missing/unreadable file, not a torch file, truncated archive, or a state dict whose first
            missing, unexpected or mis-shaped key is named in the message.
    """
    source = str(path)
    sd = read_state_dict(path, map_location, which=which, allow_pickle=allow_pickle)
    if config is None:
        cfg = infer_config(sd, dmtet_scale=1.0 if dmtet_scale is None else dmtet_scale,
                           tet_res=90 if tet_res is None else tet_res, source=source)
    else:
        if not isinstance(config, GeneratorConfig):
            raise TypeError(f"config must be a GeneratorConfig, got {type(config).__name__}")
        overrides = {}
        if dmtet_scale is not None:
            overrides["dmtet_scale"] = dmtet_scale
        if tet_res is not None:
            overrides["tet_res"] = tet_res
        cfg = dataclasses.replace(config, **overrides) if overrides else config
    check_state_dict(sd, cfg, source)
    sd = {k: v if v.dtype == torch.float32 else v.to(torch.float32) for k, v in sd.items()}
    # build without allocating (or initialising) weights, then adopt the loaded tensors
    with torch.device("meta"):
        g = GET3DGenerator(cfg, sampler=sampler)
    g.load_state_dict(sd, strict=True, assign=True)
    return g.eval()
