"""Image metrics of the evaluation (the paper's Table 1 and the Frechet column of Table 2), and the fixed
evaluation views they are computed on.

Images are float tensors ``(B, 3, H, W)``, RGB in ``[0, 1]`` (data range 1), compared pairwise (``a[i]`` with
``b[i]``); every per-image function returns ``(B,)`` float64 on the inputs' device.

* :func:`psnr`: ``10 log10(1 / MSE)`` over all pixels and channels of each image. Identical images would give
  infinity; the MSE is floored at ``1e-10`` so the value is capped at 100 dB.
* :func:`ssim`: Wang, Bovik, Sheikh and Simoncelli (2004): an 11 x 11 Gaussian window of sigma 1.5, ``K1 = 0.01``,
  ``K2 = 0.03``, ``L = 1``, population (not sample) statistics, computed per colour channel over the *valid*
  windows (no padding; the border of 5 pixels is not a window centre), averaged over the windows and then over
  the three channels. This is scikit-image's ``structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=...)`` (a test checks it). torchmetrics 1.9's SSIM
  instead reflect-pads the images by 5 pixels and averages over every pixel, border windows included;
  ``padding="reflect"`` computes that variant (tested against torchmetrics), which the evaluation does not use.
* :class:`EffNetPerceptual` (reported as **"EffNet-perceptual"**, not LPIPS): LPIPS's formula (Zhang et al. 2018)
  on ImageNet EfficientNet-Lite0 features with *uniform* layer weights instead of LPIPS's learned linear heads.
  For each of the 5 taps (the last block output at each of the network's spatial strides 2, 4, 8, 16, 32) the
  features are unit-normalised along channels, the squared difference is summed over channels and averaged over
  positions; the distance is the mean over the 5 taps (so it lies in ``[0, 4]``, 0 for identical images). The
  network runs at the images' own size (>= 32 px), input normalised as ``(x - 0.5) / 0.5``.
* :func:`frechet_distance`: ``|mu1 - mu2|^2 + Tr(S1 + S2 - 2 (S1 S2)^(1/2))`` between two Gaussians; with the
  Gaussian fits (:func:`gaussian_stats`) of EfficientNet-Lite0 embeddings (``extract_features(x).mean((2, 3))``,
  1280-d) of renders it is the evaluation's **"FD-EffNet"** (not FID: another network, and a few hundred images,
  so it is biased upwards and only comparable at equal sample counts).
* Real LPIPS and FID only from user-supplied local weights (nothing is downloaded): :class:`LpipsAlex` (LPIPS
  v0.1 with AlexNet, from one state-dict file holding the AlexNet ``features.*`` (or LPIPS's ``net.slice*``)
  weights and LPIPS's ``lin*`` heads) and :class:`TorchScriptFeatures` (a TorchScript Inception feature
  extractor such as the ``inception-2015-12-05`` file of the StyleGAN / clean-fid metrics, called as
  ``net(x_0_255_299px, return_features=True)``). Missing or unsuitable files raise :class:`WeightsError`.

Views (:func:`render_views`): ``n_views`` orbit cameras (fovy 49.1 degrees) at radius 1.6, elevation 25 degrees,
azimuths ``30 + 360 k / n_views`` degrees, i.e. *between* the engine's semantic-loss views (azimuths
``360 k / n``, elevation 20), so the image metrics are not measured on the very views ToW3D optimises. Vertex
colours ``(rgb + 1) / 2`` are lit by a head light and a key light from above (:func:`tow3d_warp.export.
render_preview`'s shading) and composited over white.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "VIEW_DEFAULTS",
    "EffNetPerceptual",
    "LpipsAlex",
    "TorchScriptFeatures",
    "WeightsError",
    "eval_cameras",
    "frechet_distance",
    "frechet_distance_features",
    "gaussian_stats",
    "gaussian_window",
    "psnr",
    "render_views",
    "ssim",
]

#: the evaluation cameras (see the module docstring)
VIEW_DEFAULTS = {"radius": 1.6, "elevation_deg": 25.0, "azimuth_offset_deg": 30.0}
PSNR_MSE_FLOOR = 1e-10


class WeightsError(ValueError):
    """A user-supplied weights file for LPIPS or FID is missing, unreadable, or not the expected network."""


def _pair(a: torch.Tensor, b: torch.Tensor, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    for name, t in (("a", a), ("b", b)):
        if not isinstance(t, torch.Tensor) or t.ndim != 4 or t.shape[1] != 3 or not t.is_floating_point():
            shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"{what}: {name} must be a float (B, 3, H, W) tensor, got {shape}")
    if a.shape != b.shape:
        raise ValueError(f"{what}: the two image batches differ in shape: {tuple(a.shape)} and {tuple(b.shape)}")
    if a.device != b.device:
        raise ValueError(f"{what}: the image batches are on {a.device} and {b.device}")
    return a.to(torch.float64), b.to(torch.float64)


# --------------------------------------------------------------------------------------------------------------
# PSNR and SSIM


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR in dB of images in [0, 1] (data range 1): ``(B,)`` float64, capped at 100 dB."""
    a, b = _pair(a, b, "psnr")
    mse = (a - b).square().flatten(1).mean(1).clamp_min(PSNR_MSE_FLOOR)
    return -10.0 * torch.log10(mse)


def gaussian_window(size: int = 11, sigma: float = 1.5, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """Normalised 1-D Gaussian ``(size,)`` centred on the middle sample (``size`` odd)."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"the SSIM window size must be odd and >= 1, got {size}")
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, *, window: int = 11, sigma: float = 1.5, k1: float = 0.01,
         k2: float = 0.03, padding: str = "valid") -> torch.Tensor:
    """Per-image mean SSIM of images in [0, 1] (see the module docstring): ``(B,)`` float64. ``padding``:
    "valid" (Wang et al., scikit-image; the default) or "reflect" (torchmetrics' border handling)."""
    a, b = _pair(a, b, "ssim")
    if padding not in ("valid", "reflect"):
        raise ValueError(f"ssim: padding must be 'valid' or 'reflect', got {padding!r}")
    if padding == "reflect":
        r = window // 2
        a = F.pad(a, (r, r, r, r), mode="reflect")
        b = F.pad(b, (r, r, r, r), mode="reflect")
    h, w = a.shape[-2:]
    if h < window or w < window:
        raise ValueError(f"ssim: images of {h}x{w} px are smaller than the {window}x{window} window")
    g = gaussian_window(window, sigma, device=a.device)
    c = a.shape[1]
    gx = g.view(1, 1, 1, -1).expand(c, 1, 1, window)
    gy = g.view(1, 1, -1, 1).expand(c, 1, window, 1)

    def blur(x):  # separable Gaussian, valid windows only
        return F.conv2d(F.conv2d(x, gx, groups=c), gy, groups=c)

    mu_a, mu_b = blur(a), blur(b)
    s_aa = blur(a * a) - mu_a ** 2
    s_bb = blur(b * b) - mu_b ** 2
    s_ab = blur(a * b) - mu_a * mu_b
    c1, c2 = k1 ** 2, k2 ** 2
    s = ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (s_aa + s_bb + c2))
    return s.flatten(2).mean(2).mean(1)


# --------------------------------------------------------------------------------------------------------------
# EfficientNet-Lite0 features: EffNet-perceptual and the embeddings of FD-EffNet


class EffNetPerceptual:
    """EfficientNet-Lite0 (the wheel's ImageNet weights) as a perceptual distance and an embedding network.

    ``distance(a, b) -> (B,)`` is "EffNet-perceptual" (module docstring); ``embed(images) -> (B, 1280)`` the
    pooled embedding used for FD-EffNet. ``resolution`` is the square size the network runs at (images of another
    size are resized bilinearly); the evaluation passes its render size.
    """

    name = "EffNet-perceptual"

    def __init__(self, resolution: int = 128, device=None):
        from ..encoders import EfficientNetLite0Encoder

        self.encoder = EfficientNetLite0Encoder(device=device, resolution=int(resolution))
        self.resolution = int(resolution)
        self.device = self.encoder.device

    def _taps(self, images: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        net = self.encoder.net
        x = self.encoder.preprocess(images.to(self.device, torch.float32))
        x = net._swish(net._bn0(net._conv_stem(x)))
        taps = {}
        for block in net._blocks:
            x = block(x, drop_connect_rate=None)
            taps[tuple(x.shape[-2:])] = x  # the last block at each spatial size
        head = net._swish(net._bn1(net._conv_head(x)))
        return list(taps.values()), head.mean((2, 3))

    @torch.no_grad()
    def embed(self, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
        """``(B, 1280)`` float32 pooled embeddings of ``(B, 3, H, W)`` images in [0, 1] (CPU tensor)."""
        out = [self._taps(chunk)[1].float().cpu() for chunk in images.split(batch)]
        return torch.cat(out) if out else torch.zeros(0, self.encoder.embed_dim)

    @torch.no_grad()
    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Per-image EffNet-perceptual distance ``(B,)`` float64 (CPU)."""
        _pair(a, b, "effnet-perceptual")
        taps_a, _ = self._taps(a)
        taps_b, _ = self._taps(b)
        terms = []
        for fa, fb in zip(taps_a, taps_b):
            na = fa / (fa.square().sum(1, keepdim=True).sqrt() + 1e-10)
            nb = fb / (fb.square().sum(1, keepdim=True).sqrt() + 1e-10)
            terms.append((na - nb).square().sum(1).flatten(1).mean(1))
        return torch.stack(terms).mean(0).double().cpu()


def gaussian_stats(features) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(D,)`` and covariance ``(D, D)`` (unbiased, ``N - 1``; zero for one sample) of ``(N, D)`` features,
    float64 numpy."""
    x = np.asarray(features.detach().cpu() if isinstance(features, torch.Tensor) else features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"features must be (N, D) with N >= 1, got shape {x.shape}")
    mu = x.mean(0)
    if x.shape[0] == 1:
        return mu, np.zeros((x.shape[1], x.shape[1]))
    return mu, np.cov(x, rowvar=False)


def _sym_sqrt(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((s + s.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """Frechet distance between N(mu1, sigma1) and N(mu2, sigma2) (covariances symmetric PSD).

    ``Tr (S1 S2)^(1/2)`` is computed as ``sum sqrt(eig(S1^(1/2) S2 S1^(1/2)))`` (a symmetric PSD matrix similar to
    ``S1 S2``), so rank-deficient covariances of few samples need no regularisation. Returns a float >= 0."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    s1, s2 = np.asarray(sigma1, np.float64), np.asarray(sigma2, np.float64)
    if mu1.shape != mu2.shape or mu1.ndim != 1 or s1.shape != (mu1.size,) * 2 or s2.shape != s1.shape:
        raise ValueError(f"frechet_distance: shapes do not match: mu {mu1.shape}, {mu2.shape}; "
                         f"sigma {s1.shape}, {s2.shape}")
    r1 = _sym_sqrt(s1)
    m = r1 @ s2 @ r1
    tr_sqrt = float(np.sqrt(np.clip(np.linalg.eigvalsh((m + m.T) / 2), 0.0, None)).sum())
    d = float(np.square(mu1 - mu2).sum() + np.trace(s1) + np.trace(s2) - 2.0 * tr_sqrt)
    return max(d, 0.0)


def frechet_distance_features(a, b) -> float:
    """Frechet distance between the Gaussian fits (:func:`gaussian_stats`) of two feature sets ``(N1, D)`` and
    ``(N2, D)``, exactly, without forming ``D x D`` matrices when the sets are small: with the centred features
    ``A``, ``B`` and ``S1 = A^T A / (N1 - 1)``, ``S2 = B^T B / (N2 - 1)``, the non-zero eigenvalues of ``S1 S2`` are
    the squared singular values of ``C = A B^T / sqrt((N1 - 1)(N2 - 1))``, so ``Tr (S1 S2)^(1/2)`` is the sum of the
    singular values of the ``N1 x N2`` matrix ``C``. Falls back to :func:`frechet_distance` when ``min(N1, N2) >
    D``. Needs N1, N2 >= 2."""
    x = np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=np.float64)
    y = np.asarray(b.detach().cpu() if isinstance(b, torch.Tensor) else b, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or min(x.shape[0], y.shape[0]) < 2:
        raise ValueError(f"frechet_distance_features: need (N1, D) and (N2, D) with N >= 2, got {x.shape} and "
                         f"{y.shape}")
    if min(x.shape[0], y.shape[0]) > x.shape[1]:
        return frechet_distance(*gaussian_stats(x), *gaussian_stats(y))
    mx, my = x.mean(0), y.mean(0)
    xa, yb = x - mx, y - my
    n1, n2 = x.shape[0] - 1, y.shape[0] - 1
    c = (xa @ yb.T) / math.sqrt(n1 * n2)
    tr_sqrt = float(np.linalg.svd(c, compute_uv=False).sum())
    d = float(np.square(mx - my).sum() + np.square(xa).sum() / n1 + np.square(yb).sum() / n2 - 2.0 * tr_sqrt)
    return max(d, 0.0)


# --------------------------------------------------------------------------------------------------------------
# user-supplied weights: LPIPS (AlexNet) and a TorchScript FID feature network


def _weights_file(path, what: str) -> Path:
    p = Path(os.fspath(path)).expanduser()
    if not p.exists():
        raise WeightsError(f"{p}: {what} weights file not found")
    if not p.is_file():
        raise WeightsError(f"{p}: {what} weights path is not a file")
    return p


_ALEX = ((3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1))
_ALEX_INDEX = (0, 3, 6, 8, 10)  # torchvision alexnet.features indices of the five convolutions
_LPIPS_SLICE = {0: 1, 3: 2, 6: 3, 8: 4, 10: 5}  # conv index -> LPIPS slice number


class LpipsAlex:
    """LPIPS v0.1 (Zhang et al. 2018) with the AlexNet backbone, from ONE local state-dict file (never downloaded).

    The file holds the backbone as torchvision's ``alexnet().state_dict()`` names (``features.{0,3,6,8,10}.weight``
    and ``.bias``; other keys are ignored) or as LPIPS's own model (``net.slice{k}.{i}.weight``), plus LPIPS's
    linear heads ``lin{0..4}.model.1.weight`` (shape ``(1, C, 1, 1)``, from the lpips package's
    ``weights/v0.1/alex.pth``). Merge two files with
    ``torch.save({**torch.load("alexnet.pth"), **torch.load("alex.pth")}, "lpips_alex.pth")``.
    ``distance(a, b)`` takes images in [0, 1] and returns ``(B,)`` (spatially averaged, as ``lpips.LPIPS()``)."""

    name = "LPIPS"

    def __init__(self, weights, device=None):
        path = _weights_file(weights, "LPIPS")
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - torch raises many types for foreign files
            raise WeightsError(f"{path}: not a torch state-dict file ({type(exc).__name__})") from None
        if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
            sd = sd["state_dict"]
        if not isinstance(sd, dict):
            raise WeightsError(f"{path}: holds a {type(sd).__name__}, not a state dict")
        self.path = str(path)
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.convs = []
        for (cin, cout, k, stride, pad), idx in zip(_ALEX, _ALEX_INDEX):
            w = self._get(sd, path, (f"features.{idx}.weight", f"net.slice{_LPIPS_SLICE[idx]}.{idx}.weight"),
                          (cout, cin, k, k))
            b = self._get(sd, path, (f"features.{idx}.bias", f"net.slice{_LPIPS_SLICE[idx]}.{idx}.bias"), (cout,))
            self.convs.append((w, b, stride, pad))
        self.lins = [self._get(sd, path, (f"lin{i}.model.1.weight", f"lin{i}.weight"), (1, c[1], 1, 1))
                     for i, c in enumerate(_ALEX)]
        self.shift = torch.tensor([-0.030, -0.088, -0.188], device=self.device).view(1, 3, 1, 1)
        self.scale = torch.tensor([0.458, 0.448, 0.450], device=self.device).view(1, 3, 1, 1)

    def _get(self, sd, path, names, shape):
        for n in names:
            if n in sd:
                t = sd[n]
                if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
                    got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                    raise WeightsError(f"{path}: {n} has shape {got}, expected {shape}")
                return t.float().to(self.device)
        raise WeightsError(f"{path}: missing LPIPS-AlexNet weight {names[0]!r} (or {names[1]!r})")

    def _features(self, x):
        x = (x * 2 - 1 - self.shift) / self.scale
        feats = []
        for i, (w, b, stride, pad) in enumerate(self.convs):
            if i in (1, 2):
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(F.conv2d(x, w, b, stride=stride, padding=pad))
            feats.append(x)
        return feats

    @torch.no_grad()
    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        _pair(a, b, "lpips")
        fa = self._features(a.to(self.device, torch.float32))
        fb = self._features(b.to(self.device, torch.float32))
        total = 0.0
        for x, y, lin in zip(fa, fb, self.lins):
            nx = x / (x.square().sum(1, keepdim=True).sqrt() + 1e-10)
            ny = y / (y.square().sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + F.conv2d((nx - ny).square(), lin).mean((2, 3))[:, 0]
        return total.double().cpu()


class TorchScriptFeatures:
    """A user-supplied TorchScript feature network for real FID (e.g. the ``inception-2015-12-05`` TorchScript
    file of the StyleGAN / clean-fid metrics). Images in [0, 1] are resized to ``resolution`` (299), scaled to
    [0, 255] and passed as ``net(x, return_features=True)`` (or ``net(x)`` if the network takes no such
    argument); the output must be ``(B, D)`` features."""

    name = "FID"

    def __init__(self, weights, device=None, resolution: int = 299):
        path = _weights_file(weights, "FID")
        self.device = torch.device("cpu") if device is None else torch.device(device)
        try:
            with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; the FID networks ship as TorchScript
                warnings.simplefilter("ignore", DeprecationWarning)
                self.net = torch.jit.load(str(path), map_location=self.device).eval()
        except Exception as exc:  # noqa: BLE001
            raise WeightsError(f"{path}: not a TorchScript file (torch.jit.load failed: {type(exc).__name__}); "
                               f"give an Inception feature network saved with torch.jit.save") from None
        self.path = str(path)
        self.resolution = int(resolution)

    @torch.no_grad()
    def embed(self, images: torch.Tensor, batch: int = 16) -> torch.Tensor:
        out = []
        for chunk in images.split(batch):
            x = F.interpolate(chunk.to(self.device, torch.float32), size=(self.resolution,) * 2, mode="bilinear",
                              align_corners=False) * 255.0
            try:
                f = self.net(x, return_features=True)
            except Exception:  # noqa: BLE001 - a network without that argument
                try:
                    f = self.net(x)
                except Exception as exc:  # noqa: BLE001
                    raise WeightsError(f"{self.path}: the network failed on a (B, 3, {self.resolution}, "
                                       f"{self.resolution}) batch: {exc}") from None
            if not isinstance(f, torch.Tensor) or f.ndim != 2 or f.shape[0] != x.shape[0]:
                shape = tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__
                raise WeightsError(f"{self.path}: the network must return (B, D) features, got {shape}")
            out.append(f.float().cpu())
        return torch.cat(out)


# --------------------------------------------------------------------------------------------------------------
# evaluation views


def eval_cameras(n_views: int = 6, *, device=None, **overrides) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mvp (n, 4, 4), eye (n, 3))`` of the evaluation views (module docstring)."""
    from ..ops import orbit_cameras

    kw = {**VIEW_DEFAULTS, **overrides}
    return orbit_cameras(n_views, radius=kw["radius"], elevation_deg=kw["elevation_deg"],
                         azimuth_offset_deg=kw["azimuth_offset_deg"], device=device)


def render_views(verts: torch.Tensor, faces: torch.Tensor, rgb: torch.Tensor, n_views: int = 6,
                 resolution: int = 128) -> torch.Tensor:
    """``(n_views, 3, R, R)`` float32 images in [0, 1] (row 0 at the top) of a generated mesh from the evaluation
    views; ``rgb`` is the generator's vertex colour in ~[-1, 1]. An empty mesh gives white images."""
    from ..export import vertex_normals
    from ..ops import render

    dev = verts.device
    if verts.shape[0] == 0 or faces.shape[0] == 0:
        return torch.ones(n_views, 3, resolution, resolution)
    mvp, eye = eval_cameras(n_views, device=dev)
    v = verts.detach().float().contiguous()
    f = faces.detach().to(torch.int32).contiguous()
    colors = ((rgb.detach().float() + 1.0) * 0.5).clamp(0, 1)
    n = vertex_normals(v, f)
    key = torch.tensor([0.3, 1.0, 0.4], device=dev)
    key = key / key.norm()
    out = []
    with torch.no_grad():
        for i in range(n_views):
            head = eye[i] / eye[i].norm()
            shade = 0.35 + 0.45 * (n @ head).clamp_min(0) + 0.3 * (n @ key).clamp_min(0)
            lit = (colors * shade[:, None]).clamp(0, 1).contiguous()
            rgba = render(v, f, lit, mvp[i:i + 1], resolution)[0]
            img = rgba[..., :3] + (1.0 - rgba[..., 3:4].clamp(0, 1))  # premultiplied over white
            out.append(img.flip(0).clamp(0, 1).permute(2, 0, 1))
    return torch.stack(out).float().cpu()

