"""StyleGAN2-family building blocks of the GET3D generator, in pure torch.

Names of modules, parameters and buffers follow GET3D's state dict exactly (see
shared/reference/get3d/NOTES.md §2-§3); their registration order reproduces its key order. No device literals:
everything runs where the parameters are.

Shapes use B (batch), N (points), C/I/O (channels), H/W (image size).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "SQRT2",
    "normalize_2nd_moment",
    "setup_fir_filter",
    "upfirdn2d",
    "upsample2d",
    "modulated_conv2d",
    "FullyConnectedLayer",
    "MappingNetwork",
    "SynthesisLayer",
    "ToPlaneLayer",
    "SynthesisBlock",
    "TriPlaneSynthesis",
    "ModulatedLinear",
    "ImplicitMLP",
]

SQRT2 = math.sqrt(2.0)
_LRELU_SLOPE = 0.2


def _lrelu(x: torch.Tensor) -> torch.Tensor:
    """leaky_relu(0.2) followed by the StyleGAN gain sqrt(2)."""
    return F.leaky_relu(x, _LRELU_SLOPE) * SQRT2


def _clamp(x: torch.Tensor, clamp: float | None) -> torch.Tensor:
    return x if clamp is None else x.clamp(-clamp, clamp)


def normalize_2nd_moment(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``x * rsqrt(mean(x^2, dim=1) + eps)`` for x of shape (B, D)."""
    return x * (x.square().mean(dim=1, keepdim=True) + eps).rsqrt()


def setup_fir_filter(taps=(1.0, 3.0, 3.0, 1.0)) -> torch.Tensor:
    """The non-separable 2D FIR filter outer(taps, taps) / sum, e.g. (4, 4) for [1, 3, 3, 1]."""
    f = torch.as_tensor(taps, dtype=torch.float32)
    f = torch.outer(f, f)
    return f / f.sum()


def upfirdn2d(x: torch.Tensor, f: torch.Tensor, up: int = 1, pad=(0, 0, 0, 0), gain: float = 1.0) -> torch.Tensor:
    """Upsample by zero insertion, zero-pad, then convolve each channel with the 2D filter ``f``.

    Args:
        x: (B, C, H, W).
        f: (fh, fw) filter (its dtype/device follow ``x``).
        up: integer upsampling factor; inserted samples are zeros and the input lands on multiples of ``up``.
        pad: (left, right, top, bottom) zero padding, each >= 0, applied after the upsampling.
        gain: the filter is multiplied by ``gain`` (a 2D filter takes the full gain).

    Returns:
        (B, C, H*up + top + bottom - fh + 1, W*up + left + right - fw + 1).
    """
    b, c, h, w = x.shape
    if up > 1:
        x = x.reshape(b, c, h, 1, w, 1)
        x = F.pad(x, [0, up - 1, 0, 0, 0, up - 1])
        x = x.reshape(b, c, h * up, w * up)
    if any(p < 0 for p in pad):
        raise ValueError(f"upfirdn2d supports non-negative padding only, got {pad}")
    if any(pad):
        x = F.pad(x, list(pad))
    # conv2d is a correlation: flip the filter to get a true convolution (a no-op for symmetric filters)
    k = (f.to(dtype=x.dtype) * gain).flip([0, 1])
    k = k[None, None].expand(c, 1, *k.shape)
    return F.conv2d(x, k, groups=c)


def upsample2d(x: torch.Tensor, f: torch.Tensor, up: int = 2) -> torch.Tensor:
    """2x upsampling of a skip image: zero insertion, pad so the output is exactly (H*up, W*up), FIR at gain up^2."""
    fh, fw = f.shape
    pad = ((fw + up - 1) // 2, (fw - up) // 2, (fh + up - 1) // 2, (fh - up) // 2)
    return upfirdn2d(x, f, up=up, pad=pad, gain=up * up)


def modulated_conv2d(
    x: torch.Tensor,
    weight: torch.Tensor,
    styles: torch.Tensor,
    *,
    demodulate: bool = True,
    up: int = 1,
    padding: int = 0,
    resample_filter: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample modulated (and optionally demodulated) convolution, done as one grouped conv.

    Args:
        x: (B, I, H, W).
        weight: (O, I, kh, kw).
        styles: (B, I), multiplied into the input channels of the kernel.
        demodulate: normalise each output filter by rsqrt(sum w^2 + 1e-8).
        up: 1 (correlation with ``padding``) or 2 (stride-2 transposed conv with the kernel as is, then the FIR
            filter at gain 4, giving exactly (2H, 2W) for a 3x3 kernel with padding 1).
        padding: conv padding.
        resample_filter: (fh, fw) FIR filter, required for ``up > 1``.

    Returns:
        (B, O, H*up, W*up).
    """
    b = x.shape[0]
    o, i, kh, kw = weight.shape
    w = weight.unsqueeze(0) * styles.reshape(b, 1, -1, 1, 1)  # (B, O, I, kh, kw)
    if demodulate:
        w = w * (w.square().sum(dim=[2, 3, 4]) + 1e-8).rsqrt().reshape(b, -1, 1, 1, 1)
    x = x.reshape(1, b * i, *x.shape[2:])
    if up == 1:
        x = F.conv2d(x, w.reshape(b * o, i, kh, kw), padding=padding, groups=b)
    else:
        if resample_filter is None:
            raise ValueError("modulated_conv2d with up > 1 needs a resample_filter")
        fh, fw = resample_filter.shape
        # padding left for the FIR after a padding-free transposed conv (StyleGAN's conv2d_resample bookkeeping)
        px0 = padding + (fw + up - 1) // 2 - (kw - 1)
        px1 = padding + (fw - up) // 2 - (kw - up)
        py0 = padding + (fh + up - 1) // 2 - (kh - 1)
        py1 = padding + (fh - up) // 2 - (kh - up)
        wt = w.transpose(1, 2).reshape(b * i, o, kh, kw)  # transposed conv: (in, out/groups, kh, kw)
        x = F.conv_transpose2d(x, wt, stride=up, groups=b)
        x = upfirdn2d(x, resample_filter, pad=(px0, px1, py0, py1), gain=up * up)
    return x.reshape(b, o, *x.shape[2:])


# --------------------------------------------------------------------------------------------------------------
# fully connected layers and the mapping networks


class FullyConnectedLayer(nn.Module):
    """Equalised-lr linear layer: ``act(x @ (weight * lr/sqrt(in)).T + bias * lr)``.

    Args:
        in_features, out_features: widths.
        activation: 'linear' or 'lrelu' (leaky 0.2, times sqrt(2)).
        lr_multiplier: equalised-lr multiplier (0.01 for mapping layers, 1 for affine/style layers).
        bias_init: initial effective bias (1 for style layers).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        activation: str = "linear",
        lr_multiplier: float = 1.0,
        bias_init: float = 0.0,
    ):
        super().__init__()
        if activation not in ("linear", "lrelu"):
            raise ValueError(f"activation must be 'linear' or 'lrelu', got {activation!r}")
        self.in_features, self.out_features, self.activation = in_features, out_features, activation
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_multiplier)
        self.bias = nn.Parameter(torch.full((out_features,), float(bias_init)))
        self.weight_gain = lr_multiplier / math.sqrt(in_features)
        self.bias_gain = lr_multiplier

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_features) -> (B, out_features)."""
        w = self.weight * self.weight_gain
        b = self.bias * self.bias_gain if self.bias_gain != 1 else self.bias
        if self.activation == "linear":
            return torch.addmm(b.unsqueeze(0), x, w.t())
        return _lrelu(x.matmul(w.t()) + b)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, activation={self.activation}"


class MappingNetwork(nn.Module):
    """z -> w: 2nd-moment normalisation, ``num_layers`` lrelu FC layers, broadcast to ``num_ws`` rows.

    State: ``w_avg`` (w_dim,) buffer (the truncation centre) and ``fc0 ... fc{num_layers-1}``.
    """

    def __init__(self, z_dim: int, w_dim: int, num_layers: int = 8, lr_multiplier: float = 0.01):
        super().__init__()
        self.z_dim, self.w_dim, self.num_layers = z_dim, w_dim, num_layers
        self.register_buffer("w_avg", torch.zeros(w_dim))
        for idx in range(num_layers):
            fin = z_dim if idx == 0 else w_dim
            setattr(self, f"fc{idx}", FullyConnectedLayer(fin, w_dim, "lrelu", lr_multiplier=lr_multiplier))

    def map_w(self, z: torch.Tensor) -> torch.Tensor:
        """(B, z_dim) -> (B, w_dim), one w per code, before broadcasting and truncation."""
        x = normalize_2nd_moment(z)
        for idx in range(self.num_layers):
            x = getattr(self, f"fc{idx}")(x)
        return x

    def forward(self, z: torch.Tensor, num_ws: int, truncation_psi: float = 1.0) -> torch.Tensor:
        """(B, z_dim) -> (B, num_ws, w_dim); each row is ``w_avg + psi * (w - w_avg)``."""
        x = self.map_w(z).unsqueeze(1).repeat(1, num_ws, 1)
        if truncation_psi != 1:
            x = self.w_avg.lerp(x, truncation_psi)
        return x


# --------------------------------------------------------------------------------------------------------------
# tri-plane synthesis


class SynthesisLayer(nn.Module):
    """Modulated 3x3 conv (optionally upsampling 2x), const noise, bias, lrelu*sqrt(2), clamp.

    State: weight (O, I, 3, 3), noise_strength (), bias (O,), buffers resample_filter (4, 4) and
    noise_const (res, res), child ``affine`` (w_dim -> I, bias init 1).
    """

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int, up: int = 1,
                 conv_clamp: float | None = 256.0, kernel_size: int = 3):
        super().__init__()
        self.in_channels, self.out_channels, self.resolution, self.up = in_channels, out_channels, resolution, up
        self.conv_clamp = conv_clamp
        self.padding = kernel_size // 2
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size, kernel_size))
        self.noise_strength = nn.Parameter(torch.zeros([]))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.register_buffer("resample_filter", setup_fir_filter())
        self.register_buffer("noise_const", torch.randn(resolution, resolution))
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1.0)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """x (B, I, res/up, res/up), w (B, w_dim) -> (B, O, res, res). Noise is GET3D's 'const' mode."""
        styles = self.affine(w)
        x = modulated_conv2d(x, self.weight, styles, demodulate=True, up=self.up, padding=self.padding,
                             resample_filter=self.resample_filter)
        x = x + self.noise_const * self.noise_strength
        x = _lrelu(x + self.bias.reshape(1, -1, 1, 1))
        return _clamp(x, self.conv_clamp)


class ToPlaneLayer(nn.Module):
    """StyleGAN's ToRGB layer: 1x1 modulated conv without demodulation, bias, clamp, no activation.

    Used as ``togeo``/``totex`` (-> 3*32 plane channels) and as GET3D's ``to_rgb`` (16 -> 3). The styles are
    scaled by 1/sqrt(in_channels * k^2).

    State: weight (O, I, 1, 1), bias (O,), child ``affine`` (w_dim -> I, bias init 1).
    """

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, conv_clamp: float | None = 256.0,
                 kernel_size: int = 1):
        super().__init__()
        self.in_channels, self.out_channels, self.conv_clamp = in_channels, out_channels, conv_clamp
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1.0)
        self.weight_gain = 1.0 / math.sqrt(in_channels * kernel_size * kernel_size)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """x (B, I, H, W), w (B, w_dim) -> (B, O, H, W)."""
        styles = self.affine(w) * self.weight_gain
        x = modulated_conv2d(x, self.weight, styles, demodulate=False)
        return _clamp(x + self.bias.reshape(1, -1, 1, 1), self.conv_clamp)

    def forward_points(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The same 1x1 layer on per-point features: x (B, N, I), w (B, w_dim) -> (B, N, O)."""
        if self.weight.shape[2:] != (1, 1):
            raise ValueError("forward_points needs a 1x1 kernel")
        styles = self.affine(w) * self.weight_gain  # (B, I)
        wmod = self.weight[:, :, 0, 0].unsqueeze(0) * styles.unsqueeze(1)  # (B, O, I)
        return _clamp(torch.baddbmm(self.bias.reshape(1, 1, -1), x, wmod.transpose(1, 2)), self.conv_clamp)


class SynthesisBlock(nn.Module):
    """One resolution of the "skip" tri-plane generator.

    b4 starts from the learned ``const`` (C, 4, 4) and applies ``conv1``; later blocks apply ``conv0`` (2x up)
    and ``conv1``. The running skip image (B, 6*plane_channels, res, res) is upsampled (FIR) and
    ``cat(togeo(x), totex(x))`` is added. Geometry ws rows: [conv1, togeo] (b4) or [conv0, conv1, togeo];
    one texture row for ``totex``.

    State (in this order): [const,] resample_filter, [conv0,] conv1, totex, togeo.
    """

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int, plane_out: int,
                 conv_clamp: float | None = 256.0):
        super().__init__()
        self.in_channels, self.out_channels, self.resolution = in_channels, out_channels, resolution
        self.is_first = in_channels == 0
        if self.is_first:
            self.const = nn.Parameter(torch.randn(out_channels, resolution, resolution))
        self.register_buffer("resample_filter", setup_fir_filter())
        if not self.is_first:
            self.conv0 = SynthesisLayer(in_channels, out_channels, w_dim, resolution, up=2, conv_clamp=conv_clamp)
        self.conv1 = SynthesisLayer(out_channels, out_channels, w_dim, resolution, conv_clamp=conv_clamp)
        self.totex = ToPlaneLayer(out_channels, plane_out, w_dim, conv_clamp=conv_clamp)
        self.togeo = ToPlaneLayer(out_channels, plane_out, w_dim, conv_clamp=conv_clamp)

    @property
    def num_ws_geo(self) -> int:
        return 2 if self.is_first else 3

    def forward(self, x: torch.Tensor | None, img: torch.Tensor | None, ws_geo: torch.Tensor,
                w_tex: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, C_in, res/2, res/2) or None (b4), img (B, 2P, res/2, res/2) or None, ws_geo (B, num_ws_geo,
        w_dim), w_tex (B, w_dim) -> (x (B, C_out, res, res), img (B, 2P, res, res)) with P = 3*plane_channels.
        With ``w_tex`` None only the geometry half is produced (img has P channels)."""
        if self.is_first:
            x = self.const.unsqueeze(0).repeat(ws_geo.shape[0], 1, 1, 1)
            x = self.conv1(x, ws_geo[:, 0])
        else:
            x = self.conv0(x, ws_geo[:, 0])
            x = self.conv1(x, ws_geo[:, 1])
        y = self.togeo(x, ws_geo[:, -1])
        if w_tex is not None:
            y = torch.cat([y, self.totex(x, w_tex)], dim=1)
        img = y if img is None else upsample2d(img, self.resample_filter) + y
        return x, img


class TriPlaneSynthesis(nn.Module):
    """Blocks ``b4 ... b{R}``; ws -> the (B, 6*plane_channels, R, R) tri-plane image (geometry half first)."""

    def __init__(self, w_dim: int, block_resolutions, channels_per_res: dict[int, int], plane_channels: int,
                 conv_clamp: float | None = 256.0):
        super().__init__()
        self.block_resolutions = tuple(block_resolutions)
        prev = 0
        for res in self.block_resolutions:
            ch = channels_per_res[res]
            setattr(self, f"b{res}", SynthesisBlock(prev, ch, w_dim, res, 3 * plane_channels, conv_clamp))
            prev = ch

    def blocks(self):
        return [getattr(self, f"b{res}") for res in self.block_resolutions]

    def forward(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None) -> torch.Tensor:
        """ws_geo (B, num_ws_geo_triplane, w_dim), ws_tex (B, num_ws_tex_triplane, w_dim) ->
        (B, 6*plane_channels, R, R), geometry half first; (B, 3*plane_channels, R, R) when ws_tex is None."""
        x = img = None
        g = 0
        for t, block in enumerate(self.blocks()):
            n = block.num_ws_geo
            x, img = block(x, img, ws_geo[:, g:g + n], None if ws_tex is None else ws_tex[:, t])
            g += n
        return img


# --------------------------------------------------------------------------------------------------------------
# MLP heads


class ModulatedLinear(nn.Module):
    """Modulated + demodulated fully connected layer of GET3D's implicit MLPs (no weight gain, noise or clamp).

    State: weight (O, I), bias (O,), child ``affine`` (w_dim -> I, bias init 1).
    """

    def __init__(self, in_features: int, out_features: int, w_dim: int, activation: str = "lrelu"):
        super().__init__()
        if activation not in ("linear", "lrelu"):
            raise ValueError(f"activation must be 'linear' or 'lrelu', got {activation!r}")
        self.in_features, self.out_features, self.activation = in_features, out_features, activation
        self.weight = nn.Parameter(torch.randn(out_features, in_features))
        self.bias = nn.Parameter(torch.zeros(out_features))
        self.affine = FullyConnectedLayer(w_dim, in_features, bias_init=1.0)

    def forward(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """x (B, N, I), w (B, w_dim) -> (B, N, O)."""
        styles = self.affine(w)  # (B, I)
        wmod = self.weight.unsqueeze(0) * styles.unsqueeze(1)  # (B, O, I)
        wmod = wmod * (wmod.square().sum(dim=2, keepdim=True) + 1e-8).rsqrt()
        x = torch.baddbmm(self.bias.reshape(1, 1, -1), x, wmod.transpose(1, 2))
        return _lrelu(x) if self.activation == "lrelu" else x


class ImplicitMLP(nn.Module):
    """GET3D's ImplicitSynthesisNetwork with one hidden layer: ``layers.0`` (lrelu) and ``layers.1`` (linear).

    ws rows: row 0 feeds layer 0, row 1 the final layer.
    """

    def __init__(self, in_features: int, hidden: int, out_features: int, w_dim: int):
        super().__init__()
        self.layers = nn.ModuleList([
            ModulatedLinear(in_features, hidden, w_dim, "lrelu"),
            ModulatedLinear(hidden, out_features, w_dim, "linear"),
        ])

    def forward(self, x: torch.Tensor, ws: torch.Tensor) -> torch.Tensor:
        """x (B, N, in_features), ws (B, 2, w_dim) -> (B, N, out_features)."""
        h = self.layers[0](x, ws[:, 0])
        return self.layers[1](h, ws[:, 1])
