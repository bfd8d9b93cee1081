"""Typed architecture settings of the GET3D tri-plane generator (one config, two presets).

Only fields that change the generator's weights or its geometry are here. Rendering options of GET3D
(img_resolution, n_views, render_type, camera mode, style mixing) do not affect the generator's state dict and
are left out.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["GeneratorConfig", "DMTET_SCALE"]

#: dmtet_scale of the released ShapeNet checkpoints, per category (GET3D README commands).
DMTET_SCALE = {"car": 1.0, "motorbike": 1.0, "chair": 0.8, "table": 0.8}


def _is_pow2(n: int) -> bool:
    return n >= 1 and (n & (n - 1)) == 0


@dataclass(frozen=True)
class GeneratorConfig:
    """Architecture of the GET3D generator (``GeneratorDMTETMesh`` with one 3D generator and a DMTet surface).

    Attributes:
        z_dim: width of each latent code z (geometry and texture codes have the same width).
        w_dim: width of the intermediate latents w.
        mapping_layers: fully connected layers in each of the two mapping networks.
        mapping_lr_multiplier: equalised-lr multiplier of the mapping layers (0.01 in StyleGAN2/GET3D).
        tri_plane_resolution: resolution R of the tri-planes (the last synthesis block's resolution).
        channel_base: the synthesis block at resolution r has ``min(channel_base // r, channel_max)`` channels.
        channel_max: see ``channel_base``.
        plane_channels: channels per plane (each of the geometry/texture halves holds 3 planes of this width).
        feat_channel: width of the texture feature that ``to_rgb`` turns into colour.
        mlp_latent_channel: hidden width of the SDF / deformation / texture MLP heads.
        n_implicit_layer: hidden layers of each MLP head (only the released value 1 is supported).
        tet_res: resolution of the DMTet grid (90 for the released checkpoints); also sets the deformation
            bound ``1 / (tet_res * deformation_multiplier)``.
        dmtet_scale: the tet grid spans ``[-dmtet_scale/2, dmtet_scale/2]^3`` (1.0 car/motorbike, 0.8 chair/table).
        deformation_multiplier: see ``tet_res``.
        conv_clamp: clamp of the synthesis convs and the to-plane/to-RGB layers (256).
    """

    z_dim: int = 512
    w_dim: int = 512
    mapping_layers: int = 8
    mapping_lr_multiplier: float = 0.01
    tri_plane_resolution: int = 256
    channel_base: int = 32768
    channel_max: int = 512
    plane_channels: int = 32
    feat_channel: int = 16
    mlp_latent_channel: int = 32
    n_implicit_layer: int = 1
    tet_res: int = 90
    dmtet_scale: float = 1.0
    deformation_multiplier: float = 1.0
    conv_clamp: float | None = 256.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("mapping_lr_multiplier", "dmtet_scale", "deformation_multiplier", "conv_clamp"):
                if v is None and f.name == "conv_clamp":
                    continue
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise TypeError(f"GeneratorConfig.{f.name} must be a number, got {type(v).__name__}")
                if not v > 0:
                    raise ValueError(f"GeneratorConfig.{f.name} must be > 0, got {v}")
            else:
                if isinstance(v, bool) or not isinstance(v, int):
                    raise TypeError(f"GeneratorConfig.{f.name} must be an int, got {type(v).__name__}")
                if v < 1:
                    raise ValueError(f"GeneratorConfig.{f.name} must be >= 1, got {v}")
        if not _is_pow2(self.tri_plane_resolution) or self.tri_plane_resolution < 4:
            raise ValueError(
                f"GeneratorConfig.tri_plane_resolution must be a power of two >= 4, got {self.tri_plane_resolution}"
            )
        if self.n_implicit_layer != 1:
            raise ValueError(
                "GeneratorConfig.n_implicit_layer must be 1 (the released GET3D architecture), "
                f"got {self.n_implicit_layer}"
            )

    # ------------------------------------------------------------------------------------------------ presets

    @classmethod
    def get3d_full(cls, dmtet_scale: float = 1.0, **overrides) -> "GeneratorConfig":
        """The released ShapeNet checkpoints: dmtet_scale 1.0 for car/motorbike, 0.8 for chair/table."""
        return cls(**{**dict(dmtet_scale=dmtet_scale), **overrides})

    @classmethod
    def get3d_reduced(cls, **overrides) -> "GeneratorConfig":
        """The reduced config of the golden reference files (shared/reference/get3d/get3d_reduced_seed*.pt)."""
        base = dict(z_dim=128, w_dim=128, tri_plane_resolution=64, channel_base=2048, channel_max=64, tet_res=64)
        return cls(**{**base, **overrides})

    @classmethod
    def for_category(cls, category: str, **overrides) -> "GeneratorConfig":
        """The released config for a ShapeNet category ('car', 'motorbike', 'chair', 'table')."""
        if category not in DMTET_SCALE:
            raise ValueError(f"unknown category {category!r}; expected one of {sorted(DMTET_SCALE)}")
        return cls.get3d_full(dmtet_scale=DMTET_SCALE[category], **overrides)

    # ------------------------------------------------------------------------------------------------ derived

    @property
    def block_resolutions(self) -> tuple[int, ...]:
        """Resolutions of the synthesis blocks, 4 ... tri_plane_resolution."""
        out, r = [], 4
        while r <= self.tri_plane_resolution:
            out.append(r)
            r *= 2
        return tuple(out)

    @property
    def channels_per_res(self) -> dict[int, int]:
        """Feature channels of the synthesis block at each resolution."""
        return {r: min(self.channel_base // r, self.channel_max) for r in self.block_resolutions}

    @property
    def num_ws_geo_triplane(self) -> int:
        """Geometry ws consumed by the tri-plane: [conv1, togeo] for b4, [conv0, conv1, togeo] for the others."""
        return 2 + 3 * (len(self.block_resolutions) - 1)

    @property
    def num_ws_tex_triplane(self) -> int:
        """Texture ws consumed by the tri-plane: one (totex) per block."""
        return len(self.block_resolutions)

    @property
    def num_ws_mlp(self) -> int:
        """ws rows of each MLP head: layer 0 and the final layer."""
        return 2

    @property
    def num_ws_geo(self) -> int:
        return self.num_ws_geo_triplane + self.num_ws_mlp

    @property
    def num_ws_tex(self) -> int:
        return self.num_ws_tex_triplane + self.num_ws_mlp

    @property
    def tri_plane_channels(self) -> int:
        """Channels of each half (geometry or texture) of the synthesis output: 3 planes."""
        return 3 * self.plane_channels

    @property
    def deformation_scale(self) -> float:
        """Bound of the vertex offsets: ``tanh(raw) * deformation_scale``."""
        return 1.0 / (self.tet_res * self.deformation_multiplier)
