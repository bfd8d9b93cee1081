"""Training the default generators: an auto-decoder over GET3D's generator (no discriminator).

Each training shape i owns a learnable geometry code and texture code (z_dim each). A step draws a batch of
shapes, perturbs their codes with Gaussian noise (``code_noise``), maps them through the generator's own mapping
networks, synthesises the tri-planes and fits, at points drawn from a per-shape sample pool:

* a truncated-SDF L1 at near-surface and uniform points (full gradient everywhere: beyond the band the loss only
  asks for the right side of +-band, see :func:`truncated_sdf_l1`);
* a colour L1 at near-surface points against ``rgb * 2 - 1`` (GET3D's colour range);
* a finite-difference eikonal term ``| |grad sdf| - 1 |`` at near-surface points (forward differences along the
  three axes: first order only, the Warp tri-plane op is differentiated once);
* ``tanh(deformation_raw)^2`` so DMTet's vertex offsets stay near zero (no mesh supervision here);
* a Gaussian prior ``mean(code^2)`` on the codes.

The noise and the prior make neighbourhoods of the codes decode to shapes (a VAE-like auto-decoder), so that
``z ~ N(0, I)`` at sampling time lands among them; truncation towards ``w_avg`` (the mean mapped w of the codes)
pulls samples further in. See docs/MODELS.md for the measured choices.

Two departures from GET3D's initialisation make the conv generator trainable in minutes on a CPU
(:func:`init_for_training`, :func:`_position_maps`): the to-plane layers start small (so the first SDF/colour
values have the targets' magnitude), and the synthesis layers' constant noise maps of the coarse blocks
(<= 8^2) become learnable positional maps while all other noise is switched off. The state-dict keys and the
generator's code are GET3D's; a trained model runs on the unchanged ``GET3DGenerator``.

Files in the output folder: ``checkpoint.pt`` (everything needed to resume; written atomically every
``checkpoint_every`` steps), ``log.jsonl`` (one line of losses per ``log_every`` steps), ``pool/`` (cached sample
pools) and the final model file (:mod:`tow3d_warp.models` format, default ``model.pt``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import nn

from .generator import GeneratorConfig, GET3DGenerator
from .models import CATEGORIES, _atomic_save, default_config, save_model

__all__ = [
    "TrainSettings",
    "TrainResult",
    "ShapePool",
    "TrainError",
    "training_shapes",
    "build_pool",
    "truncated_sdf_l1",
    "train",
    "init_for_training",
    "CHECKPOINT_NAME",
    "LOG_NAME",
]

CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"
CHECKPOINT_VERSION = 1


class TrainError(RuntimeError):
    """Training cannot start or resume (no shapes, a checkpoint of another run, ...)."""


@dataclass(frozen=True)
class TrainSettings:
    """Settings of one training run (everything but the data, the architecture and the device).

    Attributes:
        category: name stored in the model file ('chair', 'table', 'car' for the defaults).
        steps: optimisation steps (the run may stop earlier at ``max_minutes``).
        max_minutes: wall-clock budget in minutes (None: none), counted from the start of the first session
            (sample-pool building included) over all resumed sessions; the learning-rate schedule follows
            ``max(step / steps, elapsed / budget)``, so a time-boxed run still anneals.
        batch: shapes per step.
        n_near, n_far: SDF points per shape and step, drawn from the near-surface / far part of its pool.
        n_eikonal: near-surface points per shape and step for the eikonal term (each costs 3 more SDF queries).
        n_color: near-surface points per shape and step for the colour term.
        pool_surface, pool_uniform: pool size per shape: near-surface points (``shape.sample``'s, jittered by
            ``surface_std``; for analytic shapes uniform in the band |sdf| < 2.5 surface_std, see
            :func:`_band_samples`) and uniform points in the box.
        near_band: |sdf| below which a pool point counts as near-surface (colour and eikonal are fitted there).
        sdf_band: truncation of the SDF loss.
        fd_step: finite-difference step of the eikonal term (world units).
        lr, lr_codes: Adam learning rates of the generator and of the codes (SparseAdam).
        code_init_std: initial std of the codes.
        code_noise: std of the Gaussian noise added to the codes in every step.
        w_sdf, w_rgb, w_eikonal, w_deformation, w_prior: loss weights.
        warmup: steps of linear learning-rate warm-up; the rate then follows a cosine to ``lr_final_ratio``.
        truncation_psi: default psi written into the model file for sampling new seeds.
        seed: seeds the initialisation and the batch/point draws.
        checkpoint_every, log_every: in steps.
    """

    category: str = "chair"
    steps: int = 2000
    max_minutes: float | None = None
    batch: int = 4
    n_near: int = 3072
    n_far: int = 1024
    n_eikonal: int = 512
    n_color: int = 2048
    pool_surface: int = 24576
    pool_uniform: int = 8192
    surface_std: float = 0.01
    near_band: float = 0.03
    sdf_band: float = 0.05
    fd_step: float = 0.005
    lr: float = 1e-2
    lr_codes: float = 3e-2
    code_init_std: float = 1.0
    code_noise: float = 0.3
    w_sdf: float = 10.0
    w_rgb: float = 1.0
    w_eikonal: float = 0.2
    w_deformation: float = 0.1
    w_prior: float = 1e-3
    warmup: int = 50
    position_maps: bool = True
    position_map_lr: float = 2.0
    position_map_max_res: int = 8
    init_geo_scale: float = 0.05
    init_tex_scale: float = 0.3
    lr_final_ratio: float = 0.1
    truncation_psi: float = 0.7
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "n_near", "n_far", "n_eikonal", "n_color", "pool_surface", "pool_uniform",
                     "checkpoint_every", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainSettings.{name} must be an int >= 1, got {v!r}")
        if self.n_eikonal > self.n_near:
            raise ValueError(f"TrainSettings.n_eikonal ({self.n_eikonal}) must be <= n_near ({self.n_near})")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"TrainSettings.max_minutes must be > 0 or None, got {self.max_minutes}")
        if not 0 < self.truncation_psi <= 1.5:
            raise ValueError(f"TrainSettings.truncation_psi must lie in (0, 1.5], got {self.truncation_psi}")


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` did: the model file, steps done (in total, over resumes), wall time of all sessions
    (s), the mean of each loss term over the last ``log_every * 5`` steps, and the output folder."""

    model_path: Path
    steps: int
    wall_time_s: float
    losses: dict
    out_dir: Path


# --------------------------------------------------------------------------------------------------------------
# data


def training_shapes(category: str, n_procedural: int = 64, *, sweethome: bool = True, seed0: int = 0,
                    log: Callable[[str], None] = print) -> list:
    """The training shapes of a category: ``n_procedural`` seeded procedural shapes (seeds seed0...) plus the
    sweethome train-split meshes of the category when the catalog is installed (a note is printed otherwise)."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    from .data.procedural import make_shape

    shapes = [make_shape(category, seed0 + i) for i in range(n_procedural)]
    if sweethome:
        try:
            from .data import sweethome as sh

            entries = [e for e in sh.catalog() if e.category == category and sh.split(e) == "train"]
            shapes += [sh.MeshShape(e) for e in entries]
            log(f"tow3d train: {len(entries)} sweethome {category} meshes (train split) + {n_procedural} procedural")
        except (FileNotFoundError, ImportError) as exc:
            log(f"tow3d train: note: sweethome meshes unavailable ({exc}); training on procedural shapes only")
    if not shapes:
        raise TrainError(f"no training shapes for {category!r}")
    return shapes


@dataclass
class ShapePool:
    """Precomputed samples of one shape, on the training device: points (N, 3), sdf (N,), rgb (N, 3) in [0, 1],
    and the indices of its near-surface and far points."""

    name: str
    points: torch.Tensor
    sdf: torch.Tensor
    rgb: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor

    def to(self, device) -> "ShapePool":
        return ShapePool(self.name, self.points.to(device), self.sdf.to(device), self.rgb.to(device),
                         self.near.to(device), self.far.to(device))


def _shape_key(shape, settings: TrainSettings, index: int) -> str:
    params = getattr(shape, "params", None)
    if dataclasses.is_dataclass(params):
        params = dataclasses.asdict(params)
    blob = json.dumps([str(getattr(shape, "name", index)), repr(params), settings.pool_surface,
                       settings.pool_uniform, settings.surface_std, settings.seed], sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:60]


def build_pool(shape, settings: TrainSettings, index: int, cache_dir: Path | None = None) -> ShapePool:
    """Sample a shape once (``pool_surface`` near-surface + ``pool_uniform`` uniform points), cached as a .pt file
    under ``cache_dir`` (keyed by the shape's name and parameters and the pool settings)."""
    name = str(getattr(shape, "name", f"shape{index}"))
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{_safe(name)}-{_shape_key(shape, settings, index)}.pt"
        if path.is_file():
            try:
                d = torch.load(path, map_location="cpu", weights_only=True)
                return _pool_from(name, d["points"], d["sdf"], d["rgb"], settings)
            except Exception:  # noqa: BLE001 - a broken cache entry is recomputed
                pass
    g = torch.Generator().manual_seed(settings.seed * 1_000_003 + index)
    if callable(getattr(shape, "sdf_and_color", None)) and callable(getattr(shape, "bounds", None)) \
            and callable(getattr(shape, "sdf", None)):
        points, sdf, rgb = _band_samples(shape, settings.pool_surface, settings.pool_uniform, g,
                                         2.5 * settings.surface_std)
    else:
        s = shape.sample(settings.pool_surface, settings.pool_uniform, generator=g, surface_std=settings.surface_std)
        points, sdf, rgb = s.points, s.sdf, s.rgb
    points, sdf, rgb = (t.detach().to("cpu", torch.float32).contiguous() for t in (points, sdf, rgb))
    if path is not None:
        _atomic_save({"points": points, "sdf": sdf, "rgb": rgb}, path)
    return _pool_from(name, points, sdf, rgb, settings)


def _band_samples(shape, n_near: int, n_uniform: int, gen: torch.Generator, band: float):
    """Near-surface points by rejection (uniform in the shape's box, kept where |sdf| < band) plus uniform points
    in [-0.5, 0.5]^3, with sdf and colour; for analytic shapes (``sdf``, ``sdf_and_color``, ``bounds``) this needs
    one SDF evaluation per candidate, ~10x cheaper than projecting points onto the surface."""
    b = torch.as_tensor(shape.bounds(), dtype=torch.float32).reshape(2, 3)
    lo, hi = (b[0] - band).clamp(-0.5, 0.5), (b[1] + band).clamp(-0.5, 0.5)
    got, have, rate = [], 0, 0.1
    for _ in range(100):
        if have >= n_near:
            break
        m = int(min(2_000_000, max(16384, 1.3 * (n_near - have) / rate)))
        cand = lo + (hi - lo) * torch.rand((m, 3), generator=gen)
        with torch.no_grad():
            keep = cand[shape.sdf(cand).reshape(-1).abs() < band]
        rate = max(keep.shape[0] / m, 1e-3)
        got.append(keep)
        have += keep.shape[0]
    if have < n_near:
        raise TrainError(f"shape {getattr(shape, 'name', '?')!r}: found only {have} of {n_near} near-surface points")
    points = torch.cat([torch.cat(got)[:n_near], torch.rand((n_uniform, 3), generator=gen) - 0.5])
    with torch.no_grad():
        sdf, rgb = shape.sdf_and_color(points)
    return points, sdf.reshape(-1), rgb.reshape(-1, 3)


def _pool_from(name, points, sdf, rgb, settings: TrainSettings) -> ShapePool:
    near = torch.nonzero(sdf.abs() < settings.near_band).reshape(-1)
    far = torch.nonzero(sdf.abs() >= settings.near_band).reshape(-1)
    if near.numel() == 0:
        raise TrainError(f"shape {name!r}: no pool point within {settings.near_band} of the surface")
    if far.numel() == 0:
        far = near
    return ShapePool(name, points, sdf, rgb.clamp(0, 1), near, far)


# --------------------------------------------------------------------------------------------------------------
# losses


def truncated_sdf_l1(pred: torch.Tensor, target: torch.Tensor, band: float) -> torch.Tensor:
    """Elementwise truncated-SDF L1 that keeps a gradient everywhere: ``|pred - target|`` where |target| < band;
    beyond the band only the side counts (``relu(band - pred)`` for target >= band, ``relu(pred + band)`` for
    target <= -band). Equal to ``|clamp(pred) - clamp(target)|`` wherever pred lies inside the band."""
    inside = target.abs() < band
    pos = torch.relu(band - pred)
    neg = torch.relu(pred + band)
    return torch.where(inside, (pred - target).abs(), torch.where(target > 0, pos, neg))


def _lr_factor(progress: float, step: int, settings: TrainSettings) -> float:
    warm = min(1.0, (step + 1) / max(1, settings.warmup))
    p = min(max(progress, 0.0), 1.0)
    cos = settings.lr_final_ratio + (1 - settings.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * p))
    return warm * cos


def _draw(pools: Sequence[ShapePool], idx: list[int], n: int, which: str, gen: torch.Generator, device):
    """(B, n, 3) points, (B, n) sdf, (B, n, 3) rgb drawn with replacement from each pool's near/far indices."""
    pts, sdf, rgb = [], [], []
    for i in idx:
        p = pools[i]
        sel = getattr(p, which)
        j = sel[torch.randint(0, sel.numel(), (n,), generator=gen).to(sel.device)]
        pts.append(p.points[j])
        sdf.append(p.sdf[j])
        rgb.append(p.rgb[j])
    return torch.stack(pts).to(device), torch.stack(sdf).to(device), torch.stack(rgb).to(device)


LOSS_NAMES = ("loss", "sdf", "rgb", "eikonal", "deformation", "prior")


def _step_losses(G: GET3DGenerator, z_geo, z_tex, batch, settings: TrainSettings) -> dict:
    (p_near, s_near, c_near), (p_far, s_far, _), (p_col, _, c_col) = batch
    ws_geo = G.map_geo(z_geo)
    ws_tex = G.map_tex(z_tex)
    planes = G.synthesize(ws_geo, ws_tex)
    ne, h = settings.n_eikonal, settings.fd_step
    base = p_near[:, :ne]
    eye = torch.eye(3, dtype=base.dtype, device=base.device) * h
    shifted = [base + eye[k] for k in range(3)]
    pts = torch.cat([p_near, p_far, *shifted], dim=1)
    geo = G.sdf_deformation(ws_geo, pts, planes.geo)
    sdf = geo.sdf[..., 0]
    n_sdf = p_near.shape[1] + p_far.shape[1]
    target = torch.cat([s_near, s_far], dim=1)
    l_sdf = truncated_sdf_l1(sdf[:, :n_sdf], target, settings.sdf_band).mean()
    s0 = sdf[:, :ne]
    grads = torch.stack([(sdf[:, n_sdf + k * ne:n_sdf + (k + 1) * ne] - s0) / h for k in range(3)], dim=-1)
    l_eik = (grads.norm(dim=-1) - 1.0).abs().mean()
    l_def = torch.tanh(geo.deformation_raw[:, :n_sdf]).square().mean()
    rgb = G.rgb(ws_tex, p_col, planes.tex)
    l_rgb = (rgb - (c_col * 2 - 1)).abs().mean()
    return {"sdf": l_sdf, "rgb": l_rgb, "eikonal": l_eik, "deformation": l_def}


def init_for_training(G: GET3DGenerator, settings: "TrainSettings") -> None:
    """Rescale a fresh generator so its first outputs have the targets' magnitudes.

    The SDF/texture MLP heads are demodulated and bias-free, so their outputs scale linearly with the tri-plane
    features; GET3D's init gives SDF std ~2 and rgb std ~2.7 at random points, which takes hundreds of Adam
    steps to shrink. Scaling the ``togeo``/``totex`` weights by ``init_geo_scale``/``init_tex_scale`` starts
    them at std ~0.1 / ~0.8, and the SDF head's bias starts at ``-sdf_band`` (empty space, which most of the
    box is).
    """
    with torch.no_grad():
        for name, mod in G.synthesis.generator.tri_plane_synthesis.named_modules():
            if name.endswith("togeo"):
                mod.weight.mul_(settings.init_geo_scale)
            elif name.endswith("totex"):
                mod.weight.mul_(settings.init_tex_scale)
        G.synthesis.generator.mlp_synthesis_sdf.layers[1].bias.fill_(-settings.sdf_band)


def _position_maps(G: GET3DGenerator, learn: bool, max_res: int = 1 << 30) -> list:
    """StyleGAN's per-layer noise (``noise_const`` (res, res) times a learnable ``noise_strength``, GET3D's 'const'
    noise mode) adds a fixed random pattern to every synthesis layer; in an auto-decoder it only adds
    shape-independent texture. With ``learn`` the patterns become learnable positional maps (zero-initialised,
    strength fixed to 1) in the layers of resolution <= ``max_res``: the conv stack otherwise has no way to place
    detail (a 4x4 constant is its only spatial input) and learns thin parts very slowly. One map feeds all three
    planes (they are channels of one image), so high-resolution maps leak detail from one plane into the others
    (axis-aligned slabs); ``max_res`` keeps them coarse. Other strengths are fixed to 0.
    Either way the state-dict keys stay GET3D's. Returns the maps to optimise."""
    maps = []
    for mod in G.modules():
        if hasattr(mod, "noise_const") and hasattr(mod, "noise_strength"):
            use = learn and mod.noise_const.shape[-1] <= max_res
            with torch.no_grad():
                mod.noise_strength.fill_(1.0 if use else 0.0)
            mod.noise_strength.requires_grad_(False)
            if use:
                t = torch.zeros_like(mod.noise_const)
                del mod._buffers["noise_const"]
                mod.noise_const = nn.Parameter(t)
                maps.append(mod.noise_const)
    return maps


def _hardware(device: torch.device) -> str:
    from .hardware import device_description

    return device_description(device)



def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past ``step`` (written after the checkpoint a resume starts from)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    from .export import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text("".join(k + "\n" for k in keep))


class _Progress:
    """tqdm when installed, else a line every ``log_every`` steps."""

    def __init__(self, total: int, initial: int, enabled: bool, desc: str):
        self.bar = None
        self.enabled = enabled
        self.t0, self.n0 = time.perf_counter(), initial
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True,
                                file=sys.stderr, mininterval=1.0)
            except ImportError:
                print(f"{desc}: tqdm not installed, printing progress lines", file=sys.stderr)

    def update(self, step: int, total: int, postfix: dict | None) -> None:
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)
        elif self.enabled and postfix:
            rate = (step - self.n0) / max(time.perf_counter() - self.t0, 1e-9)
            print(f"step {step}/{total} {rate:.2f} it/s " + " ".join(f"{k} {v}" for k, v in postfix.items()),
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------------------------------------------
# the loop


def _codes_w(G: GET3DGenerator, codes: torch.Tensor, z_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        wg = torch.cat([G.mapping_geo.map_w(c[:, :z_dim]) for c in codes.split(256)])
        wt = torch.cat([G.mapping.map_w(c[:, z_dim:]) for c in codes.split(256)])
    return wg, wt


def train(settings: TrainSettings, out_dir, *, shapes: Sequence | None = None, config: GeneratorConfig | None = None,
          device=None, resume: bool = False, export_path=None, progress: bool = True, n_procedural: int = 64,
          sweethome: bool = True, log: Callable[[str], None] | None = None) -> TrainResult:
    """Train (or resume) an auto-decoder generator and write the model file.

    Args:
        settings: see :class:`TrainSettings`.
        out_dir: folder for checkpoint.pt, log.jsonl, pool/ and (by default) model.pt.
        shapes: training shapes, each with ``.name`` and ``.sample(n_surface, n_uniform, generator=, surface_std=)
            -> SDFSamples``; default :func:`training_shapes` of ``settings.category``.
        config: generator architecture (default :func:`tow3d_warp.models.default_config`); on resume the
            checkpoint's config is used and must equal this one when given.
        device: torch device (default: the CPU).
        resume: continue from ``out_dir/checkpoint.pt`` (its step count, optimiser state, log and settings; only
            ``steps``, ``max_minutes``, ``checkpoint_every``, ``log_every`` and ``truncation_psi`` are taken from
            ``settings``).
        export_path: model file to write at the end (default ``out_dir/model.pt``).
        progress: show a progress bar (tqdm) on stderr.
        n_procedural, sweethome: passed to :func:`training_shapes` when ``shapes`` is None.
        log: where notes go (default: print to stderr).
    """
    t_start = time.perf_counter()
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    device = torch.device("cpu") if device is None else torch.device(device)
    out_dir = Path(os.fspath(out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = out_dir / CHECKPOINT_NAME, out_dir / LOG_NAME
    export_path = out_dir / "model.pt" if export_path is None else Path(os.fspath(export_path))

    ckpt = None
    if resume:
        if not ckpt_path.is_file():
            raise TrainError(f"{ckpt_path}: no checkpoint to resume from")
        try:
            ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise TrainError(f"{ckpt_path}: corrupt or truncated checkpoint") from exc
        if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
            raise TrainError(f"{ckpt_path}: not a tow3d training checkpoint of version {CHECKPOINT_VERSION}")
        ck_cfg = GeneratorConfig(**ckpt["config"])
        if config is not None and config != ck_cfg:
            raise TrainError(f"{ckpt_path}: the checkpoint's generator config differs from the requested one")
        config = ck_cfg
        # a resumed run keeps its own settings; only its length and bookkeeping may change
        ck_settings = TrainSettings(**ckpt["settings"])
        run_fields = ("steps", "max_minutes", "checkpoint_every", "log_every", "truncation_psi")
        ignored = [f.name for f in dataclasses.fields(TrainSettings)
                   if f.name not in run_fields and getattr(settings, f.name) != getattr(ck_settings, f.name)]
        if ignored:
            log(f"tow3d train: note: resuming with the checkpoint's {', '.join(ignored)} (changes ignored)")
        settings = dataclasses.replace(ck_settings, **{f: getattr(settings, f) for f in run_fields})

    config = default_config() if config is None else config
    if shapes is None:
        shapes = training_shapes(settings.category, n_procedural, sweethome=sweethome, log=log)
    shapes = list(shapes)
    names = [str(getattr(s, "name", f"shape{i}")) for i, s in enumerate(shapes)]
    if ckpt is not None and list(ckpt["shape_names"]) != names:
        raise TrainError(f"{ckpt_path}: the checkpoint was trained on other shapes "
                         f"({len(ckpt['shape_names'])} vs {len(names)} now)")

    # ---- pools (cached on disk)
    t_pool = time.perf_counter()
    pools = []
    for i, s in enumerate(shapes):
        pools.append(build_pool(s, settings, i, out_dir / "pool").to(device))
        if progress and (i + 1) % 10 == 0 and time.perf_counter() - t_pool > 5:
            log(f"tow3d train: sample pools {i + 1}/{len(shapes)} ({time.perf_counter() - t_pool:.0f} s)")
    log(f"tow3d train: {len(pools)} shapes, sample pools ready in {time.perf_counter() - t_pool:.1f} s")

    # ---- model, codes, optimisers
    torch.manual_seed(settings.seed)
    G = GET3DGenerator(config)
    init_for_training(G, settings)
    G = G.to(device).train()
    maps = _position_maps(G, settings.position_maps, settings.position_map_max_res)
    params = [p for n, p in G.named_parameters() if not n.endswith("noise_strength") and not n.endswith("noise_const")]
    k, zd = len(shapes), config.z_dim
    codes = nn.Embedding(k, 2 * zd, sparse=True).to(device)
    with torch.no_grad():
        codes.weight.normal_(0.0, settings.code_init_std)
    groups = [{"params": params, "lr": settings.lr, "base_lr": settings.lr}]
    if maps:
        groups.append({"params": maps, "lr": settings.lr * settings.position_map_lr,
                       "base_lr": settings.lr * settings.position_map_lr})
    opt = torch.optim.Adam(groups, betas=(0.9, 0.99))
    opt_codes = torch.optim.SparseAdam(codes.parameters(), lr=settings.lr_codes, betas=(0.9, 0.99))
    gen = torch.Generator().manual_seed(settings.seed + 1)
    step, wall_before = 0, 0.0
    if ckpt is not None:
        G.load_state_dict(ckpt["generator"])
        codes.load_state_dict(ckpt["codes"])
        opt.load_state_dict(ckpt["opt"])
        opt_codes.load_state_dict(ckpt["opt_codes"])
        gen.set_state(ckpt["rng"])
        step, wall_before = int(ckpt["step"]), float(ckpt["wall_time_s"])
        _truncate_log(log_path, step)
        log(f"tow3d train: resumed from {ckpt_path} at step {step}")
    elif log_path.exists():
        log_path.unlink()

    order: list[int] = []

    def next_batch() -> list[int]:
        nonlocal order
        out = []
        while len(out) < min(settings.batch, k):
            if not order:
                order = torch.randperm(k, generator=gen).tolist()
            j = order.pop()
            if j not in out:
                out.append(j)
        return out

    def save_checkpoint(at_step: int) -> None:
        _atomic_save({
            "version": CHECKPOINT_VERSION, "step": at_step, "config": dataclasses.asdict(config),
            "settings": dataclasses.asdict(settings), "shape_names": names,
            "generator": G.state_dict(), "codes": codes.state_dict(), "opt": opt.state_dict(),
            "opt_codes": opt_codes.state_dict(), "rng": gen.get_state(),
            "wall_time_s": wall_before + time.perf_counter() - t_start,
        }, ckpt_path)

    budget = None if settings.max_minutes is None else settings.max_minutes * 60.0
    bar = _Progress(settings.steps, step, progress, f"train {settings.category}")
    recent: list[dict] = []
    window = settings.log_every * 5
    acc: dict[str, float] = {}
    t_loop = time.perf_counter()
    try:
        with open(log_path, "a") as logf:
            while step < settings.steps:
                elapsed = wall_before + time.perf_counter() - t_start
                if budget is not None and elapsed >= budget:
                    log(f"tow3d train: time budget of {settings.max_minutes} min reached at step {step}")
                    break
                prog = step / settings.steps if budget is None else max(step / settings.steps, elapsed / budget)
                f = _lr_factor(prog, step, settings)
                for grp in opt.param_groups:
                    grp["lr"] = grp["base_lr"] * f
                for grp in opt_codes.param_groups:
                    grp["lr"] = settings.lr_codes * f

                idx = next_batch()
                batch = (_draw(pools, idx, settings.n_near, "near", gen, device),
                         _draw(pools, idx, settings.n_far, "far", gen, device),
                         _draw(pools, idx, settings.n_color, "near", gen, device))
                idx_t = torch.tensor(idx, device=device)
                mu = codes(idx_t)
                noise = torch.randn(mu.shape, generator=gen).to(device) * settings.code_noise
                z = mu + noise
                terms = _step_losses(G, z[:, :zd].contiguous(), z[:, zd:].contiguous(), batch, settings)
                terms["prior"] = mu.square().mean()
                loss = (settings.w_sdf * terms["sdf"] + settings.w_rgb * terms["rgb"]
                        + settings.w_eikonal * terms["eikonal"] + settings.w_deformation * terms["deformation"]
                        + settings.w_prior * terms["prior"])
                if not bool(torch.isfinite(loss)):
                    raise TrainError(f"non-finite loss at step {step}: "
                                     + ", ".join(f"{n} {float(v):.3g}" for n, v in terms.items()))
                opt.zero_grad(set_to_none=True)
                opt_codes.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                opt_codes.step()
                step += 1

                vals = {"loss": float(loss.detach()), **{n: float(v.detach()) for n, v in terms.items()}}
                recent.append(vals)
                del recent[:-window]
                for n, v in vals.items():
                    acc[n] = acc.get(n, 0.0) + v
                postfix = None
                if step % settings.log_every == 0 or step == settings.steps:
                    cnt = settings.log_every if step % settings.log_every == 0 else step % settings.log_every
                    row = {"step": step, "time_s": round(wall_before + time.perf_counter() - t_start, 2),
                           "lr": settings.lr * f, **{n: acc[n] / cnt for n in acc}}
                    logf.write(json.dumps(row) + "\n")
                    logf.flush()
                    acc = {}
                    postfix = {"loss": f"{row['loss']:.4f}", "sdf": f"{row['sdf']:.4f}", "rgb": f"{row['rgb']:.3f}"}
                bar.update(step, settings.steps, postfix)
                if step % settings.checkpoint_every == 0:
                    save_checkpoint(step)
    finally:
        bar.close()
    rate = (step - (int(ckpt["step"]) if ckpt is not None else 0)) / max(time.perf_counter() - t_loop, 1e-9)
    save_checkpoint(step)

    # ---- the model file: w_avg = mean mapped w of the codes
    G.eval()
    wg, wt = _codes_w(G, codes.weight.detach(), zd)
    with torch.no_grad():
        G.mapping_geo.w_avg.copy_(wg.mean(0))
        G.mapping.w_avg.copy_(wt.mean(0))
    losses = {n: sum(r[n] for r in recent) / len(recent) for n in LOSS_NAMES} if recent else {}
    wall = wall_before + time.perf_counter() - t_start
    credits = [str(getattr(s, "credit", "")) for s in shapes]
    metadata = {
        "steps": step,
        "wall_time_s": round(wall, 1),
        "it_per_s_last_session": round(rate, 3),
        "hardware": _hardware(device),
        "device": str(device),
        "torch": str(torch.__version__),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "data": [{"name": n, **({"credit": c} if c else {})} for n, c in zip(names, credits)],
        "losses": {n: round(v, 6) for n, v in losses.items()},
        "settings": dataclasses.asdict(settings),
    }
    save_model(export_path, G, category=settings.category, codes_geo=codes.weight[:, :zd],
               codes_tex=codes.weight[:, zd:], shape_names=names, truncation_psi=settings.truncation_psi,
               metadata=metadata)
    log(f"tow3d train: {step} steps in {wall / 60:.1f} min; model written to {export_path}")
    return TrainResult(export_path, step, wall, losses, out_dir)
