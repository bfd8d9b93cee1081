"""The GET3D generator (``GeneratorDMTETMesh`` with one tri-plane generator and a DMTet surface) in pure torch.

Data flow (shared/reference/get3d/NOTES.md):

    z_geo --mapping_geo--> ws_geo (B, num_ws_geo, w_dim) --+-- tri-plane synthesis --> geometry planes --+
    z_tex --mapping------> ws_tex (B, num_ws_tex, w_dim) --+                       --> texture planes  --|
                                                                                                          |
    points (world/tet space) --normalize_points--> [-1, 1]^3 --sample_triplane--> (B, N, 32) features ---+
        geometry features --mlp_synthesis_sdf--> sdf (>0 inside);  --mlp_synthesis_def--> tanh(.)/tet_res
        texture features  --mlp_synthesis_tex--> tex_feat (B, N, 16) --to_rgb--> rgb (B, N, 3)

Every output is differentiable w.r.t. the ws. The tet grid (and with it shape_min / shape_length of the point
normalisation) is state of the generator, set with :meth:`GET3DGenerator.set_tet_grid` or built lazily from
``tow3d_warp.ops.tet_grid(config.tet_res)``; it is not part of the state dict.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .config import GeneratorConfig
from .layers import ImplicitMLP, MappingNetwork, ToPlaneLayer, TriPlaneSynthesis

__all__ = [
    "GET3DGenerator",
    "TriPlanes",
    "PointGeometry",
    "PointQuery",
    "GridGeometry",
    "TextureImage",
    "GeneratedMesh",
    "SAMPLERS",
    "normalize_points",
    "shape_bounds",
    "scale_tet_vertices",
    "center_boundary_indices",
    "split_planes",
    "resolve_sampler",
]

SAMPLERS = ("auto", "warp", "torch")


# --------------------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class TriPlanes:
    """Channel-last tri-planes of a batch: ``geo`` and ``tex`` are (B, 3, R, R, plane_channels) or None.

    Plane 0 is sampled at (x, y), plane 1 at (y, z), plane 2 at (x, z). ``planes.geo[b]`` is the contiguous
    (3, R, R, C) tensor that ``tow3d_warp.ops.sample_triplane`` takes.
    """

    geo: torch.Tensor | None
    tex: torch.Tensor | None


@dataclass(frozen=True)
class PointGeometry:
    """sdf (B, N, 1) (>0 inside), deformation (B, N, 3) = tanh(raw) / (tet_res * mult), deformation_raw (B, N, 3)."""

    sdf: torch.Tensor
    deformation: torch.Tensor
    deformation_raw: torch.Tensor


@dataclass(frozen=True)
class PointQuery:
    """Everything at query points: sdf (B,N,1), deformation/deformation_raw (B,N,3), tex_feat (B,N,F), rgb (B,N,3)."""

    sdf: torch.Tensor
    deformation: torch.Tensor
    deformation_raw: torch.Tensor
    tex_feat: torch.Tensor
    rgb: torch.Tensor


@dataclass(frozen=True)
class GridGeometry:
    """SDF and deformation on the tet grid after the empty-shape fix.

    sdf (B, Nv, 1), deformation (B, Nv, 3), sdf_reg_loss (B,) (mean |sdf| of empty items before the fix, else 0),
    empty (B,) bool, sdf_before_fix (B, Nv, 1).
    """

    sdf: torch.Tensor
    deformation: torch.Tensor
    sdf_reg_loss: torch.Tensor
    empty: torch.Tensor
    sdf_before_fix: torch.Tensor


@dataclass(frozen=True)
class TextureImage:
    """GET3D's masked texture path: tex_feat (B, H, W, F) (zero where the mask is 0), rgb (B, 3, H, W)."""

    tex_feat: torch.Tensor
    rgb: torch.Tensor


@dataclass(frozen=True)
class GeneratedMesh:
    """One extracted surface: verts (V, 3) in tet space, faces (F, 3) int64, rgb (V, 3) (roughly [-1, 1])."""

    verts: torch.Tensor
    faces: torch.Tensor
    rgb: torch.Tensor


# --------------------------------------------------------------------------------------------------------------
# coordinates and the tet grid


def normalize_points(points: torch.Tensor, shape_min, shape_length) -> torch.Tensor:
    """World (tet-space) points -> tri-plane coordinates: ``clamp((p - shape_min) / shape_length, 0, 1) * 2 - 1``.

    The one normalisation used for geometry and texture queries alike. ``shape_min``/``shape_length`` are
    scalars (floats or 0-dim tensors) from :func:`shape_bounds` of the tet vertices. Any shape (..., 3).
    """
    return torch.clamp((points - shape_min) / shape_length, 0, 1) * 2.0 - 1.0


def shape_bounds(verts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(shape_min, shape_length) of tet vertices (Nv, 3): the min of all coordinates, and max - min (0-dim)."""
    shape_min = verts.min()
    return shape_min, verts.max() - shape_min


def scale_tet_vertices(verts: torch.Tensor, dmtet_scale: float) -> torch.Tensor:
    """Centre (Nv, 3) vertices at their bbox centre, divide by the largest bbox extent, multiply by dmtet_scale."""
    vmax, vmin = verts.max(dim=0).values, verts.min(dim=0).values
    length = (vmax - vmin).max()
    mid = (vmax + vmin) / 2.0
    return (verts - mid.unsqueeze(0)) / length * dmtet_scale


def center_boundary_indices(verts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The vertex nearest the origin (0-dim int64) and the boundary vertices (K,) int64: those with any
    coordinate equal to the max or min over all coordinates."""
    center = torch.argmin(verts.square().sum(dim=-1))
    on_boundary = ((verts == verts.max()) | (verts == verts.min())).any(dim=-1)
    return center, torch.nonzero(on_boundary).squeeze(-1)


def split_planes(img: torch.Tensor, plane_channels: int) -> torch.Tensor:
    """(B, K*3*P, R, R) channel-first synthesis output -> (K, B, 3, R, R, P) channel-last, with one copy.

    Channel c of half k (0 geometry, 1 texture), plane p is ``img[:, k*3*P + p*P + c]`` (P consecutive channels
    per plane). Halves come first so that ``out[k]`` and ``out[k][b]`` are contiguous without another copy.
    """
    b, ch, r, r2 = img.shape
    if ch % (3 * plane_channels):
        raise ValueError(f"img has {ch} channels, not a multiple of 3 * plane_channels = {3 * plane_channels}")
    k = ch // (3 * plane_channels)
    return img.view(b, k, 3, plane_channels, r, r2).permute(1, 0, 2, 4, 5, 3).contiguous()


def _sample_triplane_grid_sample(planes: torch.Tensor, points: torch.Tensor, align_corners: bool = False):
    """Private grid_sample reference with the signature/semantics of ``tow3d_warp.ops.sample_triplane``.

    planes (3, R, R, C) channel-last, points (N, 3) in [-1, 1] -> (N, C): the sum of bilinear zero-padded samples
    of plane 0 at (x, y), plane 1 at (y, z), plane 2 at (x, z) (first coordinate of a pair indexes width).
    Used only when ``tow3d_warp.ops.triplane`` cannot be imported.
    """
    pl = planes.permute(0, 3, 1, 2)
    uv = torch.stack([points[:, [0, 1]], points[:, [1, 2]], points[:, [0, 2]]])[:, :, None, :]
    s = F.grid_sample(pl, uv, mode="bilinear", padding_mode="zeros", align_corners=align_corners)
    return s[..., 0].sum(0).t()


def resolve_sampler(name: str) -> tuple[str, Callable]:
    """The tri-plane sampler for 'warp' (the Warp op), 'torch' (its torch reference) or 'auto' (warp if it
    imports). Returns (resolved name, fn(planes, points, points_grad) -> (N, C))."""
    if name not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {name!r}")
    if name in ("warp", "auto"):
        try:
            from ..ops.triplane import sample_triplane
        except ImportError as exc:
            if name == "warp":
                raise RuntimeError(f"sampler='warp' needs tow3d_warp.ops.sample_triplane, which failed to import: {exc}"
                                   ) from exc
        else:
            return "warp", lambda planes, points, points_grad: sample_triplane(planes, points, False, points_grad)
    try:
        from ..ops.triplane import sample_triplane_torch as ref
    except ImportError:
        ref = _sample_triplane_grid_sample
    return "torch", lambda planes, points, points_grad: ref(planes, points, False)


# --------------------------------------------------------------------------------------------------------------
# modules whose names give GET3D's state-dict keys


class _TriPlaneGenerator(nn.Module):
    """``synthesis.generator``: the tri-plane synthesis and the three MLP heads."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.tri_plane_synthesis = TriPlaneSynthesis(cfg.w_dim, cfg.block_resolutions, cfg.channels_per_res,
                                                     cfg.plane_channels, cfg.conv_clamp)
        p, h, w = cfg.plane_channels, cfg.mlp_latent_channel, cfg.w_dim
        self.mlp_synthesis_tex = ImplicitMLP(p, h, cfg.feat_channel, w)
        self.mlp_synthesis_sdf = ImplicitMLP(p, h, 1, w)
        self.mlp_synthesis_def = ImplicitMLP(p, h, 3, w)


class _Synthesis(nn.Module):
    """``synthesis``: the generator and ``to_rgb`` (feat_channel -> 3, styled by the last texture w)."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.generator = _TriPlaneGenerator(cfg)
        self.to_rgb = ToPlaneLayer(cfg.feat_channel, 3, cfg.w_dim, conv_clamp=cfg.conv_clamp)


class GET3DGenerator(nn.Module):
    """GET3D's generator with exactly GET3D's state-dict keys (``synthesis.*``, ``mapping.*``, ``mapping_geo.*``).

    Args:
        config: the architecture (default: the released config, ``GeneratorConfig.get3d_full()``).
        sampler: tri-plane sampler, 'auto' (Warp op if available), 'warp' or 'torch' (grid_sample reference).

    ws rows (NOTES §5): ws_geo[:, :num_ws_geo_triplane] feed the tri-plane blocks in order, the next row layer 0
    of both the SDF and the deformation MLP, the last row their final layers; ws_tex[:, :num_ws_tex_triplane]
    feed ``totex`` of each block, the next row layer 0 of the texture MLP and the last row its final layer and
    ``to_rgb``. The modulated convs always use the grouped ("fused", GET3D eval) formulation.
    """

    def __init__(self, config: GeneratorConfig | None = None, *, sampler: str = "auto"):
        super().__init__()
        cfg = GeneratorConfig.get3d_full() if config is None else config
        if not isinstance(cfg, GeneratorConfig):
            raise TypeError(f"config must be a GeneratorConfig, got {type(cfg).__name__}")
        self._config = cfg
        self.synthesis = _Synthesis(cfg)
        self.mapping = MappingNetwork(cfg.z_dim, cfg.w_dim, cfg.mapping_layers, cfg.mapping_lr_multiplier)
        self.mapping_geo = MappingNetwork(cfg.z_dim, cfg.w_dim, cfg.mapping_layers, cfg.mapping_lr_multiplier)
        # tet grid state: not in the state dict (GET3D recomputes it too)
        for name in ("tet_verts", "tet_indices", "shape_min", "shape_length", "center_index", "boundary_indices"):
            self.register_buffer(name, None, persistent=False)
        self.sampler = sampler

    # ------------------------------------------------------------------------------------------------ basics

    @property
    def config(self) -> GeneratorConfig:
        return self._config

    @property
    def sampler(self) -> str:
        return self._sampler

    @sampler.setter
    def sampler(self, name: str) -> None:
        resolve_sampler(name)  # validates and fails early for 'warp' without the op
        self._sampler = name

    @property
    def _g(self) -> _TriPlaneGenerator:
        return self.synthesis.generator

    def _ref(self) -> torch.Tensor:
        return self.mapping.fc0.weight

    def _check_ws(self, name: str, ws, num_ws: int) -> torch.Tensor:
        ref = self._ref()
        if not isinstance(ws, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(ws).__name__}")
        if ws.dtype != ref.dtype:
            raise TypeError(f"{name} must have the generator's dtype {ref.dtype}, got {ws.dtype}")
        if ws.device != ref.device:
            raise ValueError(f"{name} is on {ws.device} but the generator is on {ref.device}")
        want = (num_ws, self._config.w_dim)
        if ws.dim() != 3 or tuple(ws.shape[1:]) != want:
            raise ValueError(f"{name} must have shape (B, {want[0]}, {want[1]}), got {tuple(ws.shape)}")
        return ws

    def _check_z(self, name: str, z) -> torch.Tensor:
        ref = self._ref()
        if not isinstance(z, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(z).__name__}")
        if z.dtype != ref.dtype:
            raise TypeError(f"{name} must have the generator's dtype {ref.dtype}, got {z.dtype}")
        if z.device != ref.device:
            raise ValueError(f"{name} is on {z.device} but the generator is on {ref.device}")
        if z.dim() != 2 or z.shape[1] != self._config.z_dim:
            raise ValueError(f"{name} must have shape (B, {self._config.z_dim}), got {tuple(z.shape)}")
        return z

    def _check_points(self, points, batch: int | None) -> torch.Tensor:
        ref = self._ref()
        if not isinstance(points, torch.Tensor):
            raise TypeError(f"points must be a torch.Tensor, got {type(points).__name__}")
        if points.dtype != ref.dtype:
            raise TypeError(f"points must have the generator's dtype {ref.dtype}, got {points.dtype}")
        if points.device != ref.device:
            raise ValueError(f"points are on {points.device} but the generator is on {ref.device}")
        ok = (points.dim() == 2 and points.shape[1] == 3) or (
            points.dim() == 3 and points.shape[2] == 3 and (batch is None or points.shape[0] == batch))
        if not ok:
            raise ValueError(f"points must have shape (N, 3) or (B, N, 3) with B={batch}, got {tuple(points.shape)}")
        return points

    def _check_planes(self, name: str, planes, batch: int) -> torch.Tensor:
        cfg = self._config
        r, p = cfg.tri_plane_resolution, cfg.plane_channels
        if not isinstance(planes, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(planes).__name__}")
        if tuple(planes.shape) != (batch, 3, r, r, p):
            raise ValueError(f"{name} must have shape ({batch}, 3, {r}, {r}, {p}), got {tuple(planes.shape)}")
        return planes

    # ------------------------------------------------------------------------------------------------ mapping

    def map_geo(self, z_geo: torch.Tensor, truncation_psi: float = 1.0) -> torch.Tensor:
        """Geometry code (B, z_dim) -> ws_geo (B, num_ws_geo, w_dim), truncated towards ``mapping_geo.w_avg``."""
        return self.mapping_geo(self._check_z("z_geo", z_geo), self._config.num_ws_geo, truncation_psi)

    def map_tex(self, z_tex: torch.Tensor, truncation_psi: float = 1.0) -> torch.Tensor:
        """Texture code (B, z_dim) -> ws_tex (B, num_ws_tex, w_dim), truncated towards ``mapping.w_avg``."""
        return self.mapping(self._check_z("z_tex", z_tex), self._config.num_ws_tex, truncation_psi)

    def map(self, z_geo: torch.Tensor, z_tex: torch.Tensor,
            truncation_psi: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_geo (B, z_dim), z_tex (B, z_dim)) -> (ws_geo (B, num_ws_geo, w_dim), ws_tex (B, num_ws_tex, w_dim))."""
        return self.map_geo(z_geo, truncation_psi), self.map_tex(z_tex, truncation_psi)

    @torch.no_grad()
    def update_w_avg(self, num_samples: int = 100_000, batch_size: int = 10_000,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Overwrite both w_avg buffers with the mean w of ``num_samples`` fresh N(0, I) codes, as GET3D's
        inference helpers do before truncating (psi=0.7). z is drawn on the CPU from ``generator`` (so a seeded
        generator gives the same result on every device). Returns (mapping.w_avg, mapping_geo.w_avg) (w_dim,)."""
        if num_samples < 1 or batch_size < 1:
            raise ValueError(f"num_samples and batch_size must be >= 1, got {num_samples}, {batch_size}")
        ref = self._ref()
        for net in (self.mapping, self.mapping_geo):
            total = torch.zeros(self._config.w_dim, dtype=torch.float64, device=ref.device)
            done = 0
            while done < num_samples:
                n = min(batch_size, num_samples - done)
                z = torch.randn(n, self._config.z_dim, generator=generator).to(device=ref.device, dtype=ref.dtype)
                total += net.map_w(z).to(torch.float64).sum(dim=0)
                done += n
            net.w_avg.copy_((total / num_samples).to(net.w_avg.dtype))
        return self.mapping.w_avg, self.mapping_geo.w_avg

    # ------------------------------------------------------------------------------------------------ synthesis

    def synthesize_image(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None) -> torch.Tensor:
        """Channel-first tri-plane image: (B, 6*P, R, R) (geometry channels 0..3P-1, texture 3P..6P-1), or
        (B, 3*P, R, R) geometry only when ``ws_tex`` is None. P = plane_channels, R = tri_plane_resolution."""
        cfg = self._config
        ws_geo = self._check_ws("ws_geo", ws_geo, cfg.num_ws_geo)
        if ws_tex is not None:
            ws_tex = self._check_ws("ws_tex", ws_tex, cfg.num_ws_tex)
            if ws_tex.shape[0] != ws_geo.shape[0]:
                raise ValueError(f"ws_geo and ws_tex batch sizes differ: {ws_geo.shape[0]} vs {ws_tex.shape[0]}")
            ws_tex = ws_tex[:, :cfg.num_ws_tex_triplane]
        return self._g.tri_plane_synthesis(ws_geo[:, :cfg.num_ws_geo_triplane], ws_tex)

    def synthesize(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None) -> TriPlanes:
        """ws -> channel-last tri-planes ``TriPlanes(geo, tex)``, each (B, 3, R, R, P); ``tex`` is None when
        ``ws_tex`` is None (geometry-only edits skip the texture half)."""
        planes = split_planes(self.synthesize_image(ws_geo, ws_tex), self._config.plane_channels)
        return TriPlanes(planes[0], planes[1] if planes.shape[0] > 1 else None)

    # ------------------------------------------------------------------------------------------------ tet grid

    def set_tet_grid(self, verts: torch.Tensor, tets: torch.Tensor | None = None, *, rescale: bool = True) -> None:
        """Use these tet vertices (Nv, 3) and tets (Nt, 4) for the grid outputs, mesh() and the normalisation.

        ``rescale=True`` applies GET3D's placement (centre, divide by the largest extent, times dmtet_scale);
        pass False for vertices already in tet space (e.g. the golden 'grid_verts'). shape_min/shape_length,
        the centre and the boundary vertices are recomputed from the result.
        """
        if not isinstance(verts, torch.Tensor) or not verts.dtype.is_floating_point:
            raise TypeError("verts must be a floating-point torch.Tensor")
        if verts.dim() != 2 or verts.shape[1] != 3 or verts.shape[0] < 2:
            raise ValueError(f"verts must have shape (Nv, 3) with Nv >= 2, got {tuple(verts.shape)}")
        if tets is not None:
            if not isinstance(tets, torch.Tensor) or tets.dtype.is_floating_point or tets.dtype == torch.bool:
                raise TypeError("tets must be an integer torch.Tensor")
            if tets.dim() != 2 or tets.shape[1] != 4:
                raise ValueError(f"tets must have shape (Nt, 4), got {tuple(tets.shape)}")
        ref = self._ref()
        v = verts.detach().to(device=ref.device, dtype=ref.dtype)
        if rescale:
            v = scale_tet_vertices(v, self._config.dmtet_scale)
        smin, slen = shape_bounds(v)
        if not slen > 0:
            raise ValueError("tet vertices span no volume")
        center, boundary = center_boundary_indices(v)
        self.tet_verts, self.shape_min, self.shape_length = v, smin, slen
        self.center_index, self.boundary_indices = center, boundary
        self.tet_indices = None if tets is None else tets.detach().to(device=ref.device, dtype=torch.int64)

    def ensure_tet_grid(self) -> None:
        """Build the grid from ``tow3d_warp.ops.tet_grid(config.tet_res)`` if none was set."""
        if self.tet_verts is not None:
            return
        try:
            from ..ops.dmtet import tet_grid
        except ImportError as exc:
            raise RuntimeError(
                "no tet grid set and tow3d_warp.ops.tet_grid is unavailable; call set_tet_grid(verts, tets)"
            ) from exc
        ref = self._ref()
        verts, tets = tet_grid(self._config.tet_res, device=ref.device, dtype=ref.dtype)
        self.set_tet_grid(verts, tets, rescale=True)

    def normalize(self, points: torch.Tensor) -> torch.Tensor:
        """Tet-space points (..., 3) -> tri-plane coordinates in [-1, 1] (:func:`normalize_points`)."""
        self.ensure_tet_grid()
        return normalize_points(points, self.shape_min, self.shape_length)

    # ------------------------------------------------------------------------------------------------ queries

    def sample_features(self, planes: torch.Tensor, points: torch.Tensor, *, normalized: bool = False) -> torch.Tensor:
        """Sum of the three plane samples: planes (B, 3, R, R, P), points (N, 3) or (B, N, 3) in tet space (or
        already in [-1, 1] with ``normalized=True``) -> (B, N, P)."""
        b = planes.shape[0] if isinstance(planes, torch.Tensor) and planes.dim() else 0
        self._check_planes("planes", planes, b)
        points = self._check_points(points, b)
        if not normalized:
            points = self.normalize(points)
        _, fn = resolve_sampler(self._sampler)
        pg = points.requires_grad
        out = [fn(planes[i], points if points.dim() == 2 else points[i], pg) for i in range(b)]
        return torch.stack(out)

    def sdf_deformation(self, ws_geo: torch.Tensor, points: torch.Tensor,
                        planes_geo: torch.Tensor | None = None) -> PointGeometry:
        """SDF and deformation at tet-space points.

        Args:
            ws_geo: (B, num_ws_geo, w_dim).
            points: (N, 3) or (B, N, 3).
            planes_geo: (B, 3, R, R, P) geometry planes of these ws (computed when None).

        Returns:
            PointGeometry(sdf (B, N, 1), deformation (B, N, 3), deformation_raw (B, N, 3)).
        """
        cfg = self._config
        ws_geo = self._check_ws("ws_geo", ws_geo, cfg.num_ws_geo)
        self._check_points(points, ws_geo.shape[0])  # before the (costly) synthesis
        if planes_geo is None:
            planes_geo = self.synthesize(ws_geo, None).geo
        self._check_planes("planes_geo", planes_geo, ws_geo.shape[0])
        feat = self.sample_features(planes_geo, points)
        ws_mlp = ws_geo[:, cfg.num_ws_geo_triplane:]
        sdf = self._g.mlp_synthesis_sdf(feat, ws_mlp)
        raw = self._g.mlp_synthesis_def(feat, ws_mlp)
        return PointGeometry(sdf, cfg.deformation_scale * torch.tanh(raw), raw)

    def sdf(self, ws_geo: torch.Tensor, points: torch.Tensor, planes_geo: torch.Tensor | None = None) -> torch.Tensor:
        """SDF only (>0 inside): ws_geo (B, num_ws_geo, w_dim), points (N, 3)/(B, N, 3) -> (B, N, 1)."""
        cfg = self._config
        ws_geo = self._check_ws("ws_geo", ws_geo, cfg.num_ws_geo)
        self._check_points(points, ws_geo.shape[0])
        if planes_geo is None:
            planes_geo = self.synthesize(ws_geo, None).geo
        self._check_planes("planes_geo", planes_geo, ws_geo.shape[0])
        return self.sdf_from_features(ws_geo, self.sample_features(planes_geo, points))

    def sdf_from_features(self, ws_geo: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """SDF from already sampled geometry features (``sample_features``' output, (B, N, P)): ws_geo (B, num_ws_geo,
        w_dim) -> (B, N, 1). For callers that need both the features and the SDF at the same points."""
        cfg = self._config
        ws_geo = self._check_ws("ws_geo", ws_geo, cfg.num_ws_geo)
        if not isinstance(features, torch.Tensor) or features.dim() != 3 or features.shape[0] != ws_geo.shape[0] \
                or features.shape[2] != cfg.plane_channels:
            raise ValueError(f"features must have shape ({ws_geo.shape[0]}, N, {cfg.plane_channels}), got "
                             f"{tuple(getattr(features, 'shape', ()))}")
        return self._g.mlp_synthesis_sdf(features, ws_geo[:, cfg.num_ws_geo_triplane:])

    def texture_features(self, ws_tex: torch.Tensor, points: torch.Tensor, planes_tex: torch.Tensor) -> torch.Tensor:
        """Texture features: ws_tex (B, num_ws_tex, w_dim), points (N, 3)/(B, N, 3), planes_tex (B, 3, R, R, P)
        -> (B, N, feat_channel). (Texture planes depend on ws_geo too, so they must be passed in.)"""
        cfg = self._config
        ws_tex = self._check_ws("ws_tex", ws_tex, cfg.num_ws_tex)
        self._check_planes("planes_tex", planes_tex, ws_tex.shape[0])
        feat = self.sample_features(planes_tex, points)
        return self._g.mlp_synthesis_tex(feat, ws_tex[:, cfg.num_ws_tex_triplane:])

    def features_to_rgb(self, tex_feat: torch.Tensor, ws_tex: torch.Tensor) -> torch.Tensor:
        """to_rgb on per-point features: tex_feat (B, N, feat_channel), ws_tex (B, num_ws_tex, w_dim) -> (B, N, 3).
        No final tanh/sigmoid: GET3D's colours live in roughly [-1, 1]."""
        ws_tex = self._check_ws("ws_tex", ws_tex, self._config.num_ws_tex)
        return self.synthesis.to_rgb.forward_points(tex_feat, ws_tex[:, -1])[..., :3]

    def rgb(self, ws_tex: torch.Tensor, points: torch.Tensor, planes_tex: torch.Tensor) -> torch.Tensor:
        """Colour at points: ws_tex (B, num_ws_tex, w_dim), points (N, 3)/(B, N, 3), planes_tex (B, 3, R, R, P)
        -> (B, N, 3)."""
        return self.features_to_rgb(self.texture_features(ws_tex, points, planes_tex), ws_tex)

    def query(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor, points: torch.Tensor,
              planes: TriPlanes | None = None) -> PointQuery:
        """All per-point outputs: ws_geo (B, num_ws_geo, w_dim), ws_tex (B, num_ws_tex, w_dim), points (N, 3) or
        (B, N, 3) -> PointQuery(sdf (B,N,1), deformation (B,N,3), deformation_raw (B,N,3), tex_feat (B,N,F),
        rgb (B,N,3))."""
        ws_geo = self._check_ws("ws_geo", ws_geo, self._config.num_ws_geo)
        ws_tex = self._check_ws("ws_tex", ws_tex, self._config.num_ws_tex)
        self._check_points(points, ws_geo.shape[0])
        if planes is None:
            planes = self.synthesize(ws_geo, ws_tex)
        geo = self.sdf_deformation(ws_geo, points, planes.geo)
        tex_feat = self.texture_features(ws_tex, points, planes.tex)
        rgb = self.features_to_rgb(tex_feat, ws_tex)
        return PointQuery(geo.sdf, geo.deformation, geo.deformation_raw, tex_feat, rgb)

    def forward(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor, points: torch.Tensor) -> PointQuery:
        """Same as :meth:`query`."""
        return self.query(ws_geo, ws_tex, points)

    # ------------------------------------------------------------------------------------------------ full grid

    def grid_sdf_deformation(self, ws_geo: torch.Tensor, planes_geo: torch.Tensor | None = None, *,
                             fix_empty: bool = True) -> GridGeometry:
        """SDF and deformation at every tet vertex, with GET3D's empty-shape fix (NOTES §10).

        Args:
            ws_geo: (B, num_ws_geo, w_dim).
            planes_geo: (B, 3, R, R, P) (computed when None).
            fix_empty: apply the fix to items whose SDF has no strictly positive or no strictly negative vertex:
                the centre vertex gets 1 - min(sdf), the boundary vertices -1 - max(sdf) (min/max over the whole
                batch); such items are detached and get sdf_reg_loss = mean |sdf| (before the fix).

        Returns:
            GridGeometry(sdf (B, Nv, 1), deformation (B, Nv, 3), sdf_reg_loss (B,), empty (B,), sdf_before_fix).
        """
        self.ensure_tet_grid()
        geo = self.sdf_deformation(ws_geo, self.tet_verts, planes_geo)
        sdf, deformation = geo.sdf, geo.deformation
        s = sdf[..., 0]
        empty = ((s > 0).sum(dim=-1) == 0) | ((s < 0).sum(dim=-1) == 0)
        reg = torch.zeros(sdf.shape[0], dtype=sdf.dtype, device=sdf.device)
        fixed = sdf
        if fix_empty and bool(empty.any()):
            reg = sdf.abs().mean(dim=(1, 2)) * empty.to(sdf.dtype)
            update = torch.zeros_like(sdf[0])  # (Nv, 1)
            update[self.center_index] += 1.0 - sdf.min().detach()
            update[self.boundary_indices] += -1.0 - sdf.max().detach()
            new = update.unsqueeze(0) * empty.to(sdf.dtype).reshape(-1, 1, 1)
            keep = (new == 0).to(sdf.dtype)  # GET3D's update mask: replaced only where the update is non-zero
            fixed = sdf * keep + new * (1 - keep)
            e = empty.reshape(-1, 1, 1)
            fixed = torch.where(e, fixed.detach(), fixed)
            deformation = torch.where(e, deformation.detach(), deformation)
        return GridGeometry(fixed, deformation, reg, empty, sdf)

    def texture_image(self, ws_tex: torch.Tensor, tex_pos: torch.Tensor, hard_mask: torch.Tensor,
                      planes_tex: torch.Tensor) -> TextureImage:
        """GET3D's image-space texture path: features at rasterised surface positions, zeroed outside the mask,
        then to_rgb as a 1x1 conv (so the background is to_rgb's bias).

        Args:
            ws_tex: (B, num_ws_tex, w_dim).
            tex_pos: (B, H, W, 3) tet-space positions.
            hard_mask: (B, H, W, 1), 1 on the surface.
            planes_tex: (B, 3, R, R, P).

        Returns:
            TextureImage(tex_feat (B, H, W, F), rgb (B, 3, H, W)).
        """
        if tex_pos.dim() != 4 or tex_pos.shape[-1] != 3:
            raise ValueError(f"tex_pos must have shape (B, H, W, 3), got {tuple(tex_pos.shape)}")
        b, h, w, _ = tex_pos.shape
        if tuple(hard_mask.shape) != (b, h, w, 1):
            raise ValueError(f"hard_mask must have shape ({b}, {h}, {w}, 1), got {tuple(hard_mask.shape)}")
        feat = self.texture_features(ws_tex, tex_pos.reshape(b, h * w, 3), planes_tex).reshape(b, h, w, -1)
        feat = feat * hard_mask
        rgb = self.synthesis.to_rgb(feat.permute(0, 3, 1, 2), ws_tex[:, -1])[:, :3]
        return TextureImage(feat, rgb)

    # ------------------------------------------------------------------------------------------------ meshes

    def meshes(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor,
               planes: TriPlanes | None = None) -> list[GeneratedMesh]:
        """Extract one textured surface per batch item through ``tow3d_warp.ops.marching_tets`` (its torch
        reference ``marching_tets_torch`` when ``sampler == 'torch'``).

        Args:
            ws_geo: (B, num_ws_geo, w_dim); ws_tex: (B, num_ws_tex, w_dim).
            planes: precomputed :meth:`synthesize` output of these ws.

        Returns:
            B GeneratedMesh(verts (V, 3), faces (F, 3), rgb (V, 3)): vertices of the deformed tet grid's
            zero level set (sdf > 0 inside) and the colour at each vertex. Differentiable w.r.t. the ws
            as far as marching_tets is.
        """
        if self._sampler == "torch":
            from ..ops.dmtet import marching_tets_torch as marching_tets
        else:
            from ..ops.dmtet import marching_tets

        if planes is None:
            planes = self.synthesize(ws_geo, ws_tex)
        self.ensure_tet_grid()
        if self.tet_indices is None:
            raise RuntimeError("the tet grid has no tets; call set_tet_grid(verts, tets) with the tets")
        grid = self.grid_sdf_deformation(ws_geo, planes.geo)
        out = []
        for i in range(ws_geo.shape[0]):
            mv, mf = marching_tets(self.tet_verts, self.tet_indices, grid.sdf[i, :, 0], grid.deformation[i])
            rgb = self.rgb(ws_tex[i:i + 1], mv, planes.tex[i:i + 1])[0] if mv.shape[0] else mv.new_zeros(0, 3)
            out.append(GeneratedMesh(mv, mf, rgb))
        return out

    def mesh(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor, planes: TriPlanes | None = None) -> GeneratedMesh:
        """One textured surface: ws_geo (1, num_ws_geo, w_dim) or (num_ws_geo, w_dim), ws_tex likewise ->
        GeneratedMesh(verts (V, 3), faces (F, 3), rgb (V, 3)). See :meth:`meshes`."""
        if isinstance(ws_geo, torch.Tensor) and ws_geo.dim() == 2:
            ws_geo = ws_geo.unsqueeze(0)
        if isinstance(ws_tex, torch.Tensor) and ws_tex.dim() == 2:
            ws_tex = ws_tex.unsqueeze(0)
        if isinstance(ws_geo, torch.Tensor) and ws_geo.dim() == 3 and ws_geo.shape[0] != 1:
            raise ValueError(f"mesh() takes one latent (batch 1), got batch {ws_geo.shape[0]}; use meshes()")
        return self.meshes(ws_geo, ws_tex, planes)[0]
