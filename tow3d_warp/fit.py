"""Latent fitting (GAN inversion) of a trained model onto a target shape, with the training objective.

    from tow3d_warp.models import load_default
    from tow3d_warp.data import make_shape
    from tow3d_warp.fit import fit_latent

    model = load_default("chair")
    res = fit_latent(model, make_shape("chair", 1000), steps=300)      # FitResult
    mesh = res.mesh(model)                                              # GeneratedMesh of the fitted latent
    ws_geo, ws_tex = res.ws_geo, res.ws_tex                             # (1, num_ws_geo, w_dim), (1, num_ws_tex, w_dim)

The generator stays frozen; only a latent is optimised, with Adam, against SDF samples of the target drawn once into
a pool (:func:`prepare_target`; the same sampling as a training pool, :func:`tow3d_warp.train.build_pool`) and
redrawn from it every step: the truncated-SDF L1 of training (:func:`tow3d_warp.train.truncated_sdf_l1`, the model's
``sdf_band``, near-surface and uniform points in the model's training ratio) times the model's ``w_sdf``, plus the
colour L1 against ``rgb * 2 - 1`` at the near-surface points times ``w_rgb`` when the target has colours. (Training's
eikonal, deformation and code-prior terms regularise the generator or the codes; with the generator frozen they are
not part of the fit.) The learning rate follows a cosine from ``lr`` to ``lr / 10``.

What is optimised (``mode``), starting from the mean latent:

* ``"w+"`` (default): every row of ``ws_geo`` and ``ws_tex`` on its own, from ``w_avg`` (the mean mapped w of the
  training codes, the truncation centre) in every row.
* ``"w"``: one w per mapping, shared by all rows (the generator's native latent space), from ``w_avg``.
* ``"z"``: the codes ``z_geo``, ``z_tex`` through the mapping networks, from the mean of the training codes.

``"w+"`` is the default: on held-out chairs (3 procedural, 3 real; 300 steps) it reached a mean Chamfer-L1 of
18.3e-3 against 26.3e-3 for ``"w"``, 34.4e-3 for ``"z"`` and 45.6e-3 for the mean latent itself (docs/MODELS.md,
"How quality is measured", has the table). Its learning rate 0.02 was the better of 0.02 and 0.05 there.

Targets: a procedural shape (:class:`tow3d_warp.data.procedural.ProceduralShape`), a sweethome
:class:`tow3d_warp.data.sweethome.MeshShape`, a ``trimesh.Trimesh`` (wrapped into a MeshShape, vertex colours used
when it has them; it must lie in the model's world box [-0.5, 0.5]^3, or pass ``normalize=True`` to centre it and
scale its largest extent to 0.9 as the sweethome loader does), :class:`tow3d_warp.data.SDFSamples`, any object with
the training shapes' ``sample(n_surface, n_uniform, generator=, surface_std=)``, or a prepared :class:`FitTarget`
(reuse one for several fits of one shape: the pool is built once).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from .data import SDFSamples
from .train import TrainSettings, build_pool, truncated_sdf_l1

__all__ = ["DEFAULT_LR", "FIT_MODES", "FitResult", "FitTarget", "fit_latent", "prepare_target", "target_sdf_loss"]

FIT_MODES = ("w+", "w", "z")
#: Adam learning rate per mode: the best of those tried on held-out chairs (w+: 0.01, 0.02, 0.05; w: 0.05; z: 0.05,
#: 0.1; see docs/MODELS.md)
DEFAULT_LR = {"w+": 0.02, "w": 0.05, "z": 0.1}
#: the box the generators' worlds span
WORLD_HALF = 0.5
NORMALIZED_HALF_EXTENT = 0.45


# --------------------------------------------------------------------------------------------------------------
# targets


@dataclass(frozen=True)
class FitTarget:
    """SDF samples of a target shape, ready for fitting.

    Attributes:
        name: the shape's name.
        points: (N, 3) float32 world points; sdf: (N,) (> 0 inside); rgb: (N, 3) in [0, 1].
        near, far: int64 indices of the points with |sdf| below / at least ``near_band``.
        has_color: whether ``rgb`` holds the target's colours (else the colour term is off).
        shape: the wrapped shape object (a ProceduralShape / MeshShape / ...; None for SDFSamples).
    """

    name: str
    points: torch.Tensor
    sdf: torch.Tensor
    rgb: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    has_color: bool
    shape: object = None

    @property
    def device(self) -> torch.device:
        return self.points.device

    def to(self, device) -> FitTarget:
        d = torch.device(device)
        return dataclasses.replace(self, points=self.points.to(d), sdf=self.sdf.to(d), rgb=self.rgb.to(d),
                                   near=self.near.to(d), far=self.far.to(d))


def _trimesh_shape(mesh, normalize: bool, name: str | None):
    """A trimesh.Trimesh as a sweethome MeshShape (same SDF sign rule and sampling), with its vertex colours."""
    from .data.sweethome import MeshShape

    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1:] != (3,) or len(verts) == 0:
        raise ValueError(f"the trimesh target has no vertices (vertices shape {verts.shape})")
    if faces.ndim != 2 or faces.shape[1:] != (3,) or len(faces) == 0:
        raise ValueError(f"the trimesh target has no faces (faces shape {faces.shape})")
    if not np.isfinite(verts).all():
        raise ValueError("the trimesh target has NaN or Inf vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"the trimesh target's face indices must lie in [0, {len(verts)}), "
                         f"got {faces.min()}..{faces.max()}")
    lo, hi = verts.min(0), verts.max(0)
    if normalize:
        extent = float((hi - lo).max())
        if not extent > 0:
            raise ValueError("the trimesh target's bounding box has zero extent: cannot normalise it")
        verts = (verts - (lo + hi) / 2) * (2 * NORMALIZED_HALF_EXTENT / extent)
    elif lo.min() < -WORLD_HALF or hi.max() > WORLD_HALF:
        raise ValueError(f"the trimesh target spans {lo.round(3).tolist()} .. {hi.round(3).tolist()}, outside the "
                         f"generator's world box [-{WORLD_HALF}, {WORLD_HALF}]^3; pass normalize=True to centre it and "
                         f"scale its largest extent to {2 * NORMALIZED_HALF_EXTENT}")
    colors, has_color = None, False
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    try:
        if kind == "texture":
            visual = visual.to_color()
            kind = "vertex"
        if kind in ("vertex", "face"):
            c = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
            if c.shape == (len(verts), 3):
                colors, has_color = c, True
    except Exception:  # noqa: BLE001 - an unusable visual: geometry only
        colors, has_color = None, False
    if colors is None:
        colors = np.full((len(verts), 3), 0.5)

    class _ArrayMeshShape(MeshShape):
        """MeshShape over in-memory arrays (no catalog entry)."""

        def __init__(self, v, f, c, label):
            self.sign = "solid"
            self.entry = None
            self.name = label
            self.label = label
            self.category = None
            self.credit = ""
            self.split = None
            self._cache_dir = None
            self._arrays = (v.astype(np.float32), f.astype(np.int32), np.clip(c, 0, 1).astype(np.float32))
            self._tri = None
            self._sdf = {}

        def __repr__(self) -> str:
            return f"TrimeshShape({self.name!r}, {len(self._arrays[1])} faces)"

        def mesh(self):
            import trimesh

            v, f, c = self._arrays
            rgba = np.concatenate([np.round(c * 255), np.full((len(c), 1), 255)], 1).astype(np.uint8)
            return trimesh.Trimesh(v.astype(np.float64), f.astype(np.int64), vertex_colors=rgba, process=False)

    return _ArrayMeshShape(verts, faces, colors, name or "trimesh"), has_color


def _settings_of(model) -> TrainSettings:
    """The model's training settings (its metadata), else TrainSettings' defaults."""
    raw = getattr(model, "metadata", {}).get("settings") if isinstance(getattr(model, "metadata", None), dict) else None
    if isinstance(raw, dict):
        known = {f.name for f in dataclasses.fields(TrainSettings)}
        try:
            return TrainSettings(**{k: v for k, v in raw.items() if k in known})
        except (TypeError, ValueError):
            pass
    return TrainSettings()


def _check_int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    return int(value)


def prepare_target(target, *, n_pool: int = 32768, seed: int = 0, settings: TrainSettings | None = None,
                   normalize: bool = False, name: str | None = None, device=None) -> FitTarget:
    """Sample a target once into a pool of SDF samples (see the module docstring for the accepted targets).

    Args:
        target: the shape (a FitTarget is returned as it is, moved to ``device``).
        n_pool: pool size; split like a training pool (``pool_surface : pool_uniform``, 3 : 1 by default): near-
            surface points (jittered surface points, or for analytic shapes uniform in the band |sdf| <
            2.5 ``surface_std``) and uniform points in [-0.5, 0.5]^3. Ignored for SDFSamples (used as they are).
        seed: seeds the pool (a given seed gives the same pool).
        settings: the training settings whose ``surface_std``, ``near_band`` and pool ratio to use (default:
            TrainSettings' defaults; :func:`fit_latent` passes the model's).
        normalize: for a trimesh target, centre it and scale its largest extent to 0.9 first.
        name: name of the target (default: the shape's ``name``).
        device: where the pool lives (default: the CPU).

    Raises:
        TypeError: a target of another kind. ValueError: an empty or non-finite mesh or sample set, a mesh outside
        the world box (without ``normalize``), no point near the surface.
    """
    device = torch.device("cpu") if device is None else torch.device(device)
    if isinstance(target, FitTarget):
        return target.to(device)
    n_pool = _check_int("n_pool", n_pool, 16)
    seed = _check_int("seed", seed, 0)
    settings = TrainSettings() if settings is None else settings
    if not isinstance(settings, TrainSettings):
        raise TypeError(f"settings must be a TrainSettings, got {type(settings).__name__}")
    has_color, shape = True, target

    if isinstance(target, SDFSamples):
        n = len(target)
        if n == 0:
            raise ValueError("the SDFSamples target is empty")
        pts, sdf, rgb = target.points.detach().float().cpu(), target.sdf.detach().float().cpu(), \
            target.rgb.detach().float().cpu()
        if not (torch.isfinite(pts).all() and torch.isfinite(sdf).all() and torch.isfinite(rgb).all()):
            raise ValueError("the SDFSamples target contains NaN or Inf values")
        label, shape = name or "samples", None
    else:
        try:
            import trimesh
        except ImportError:  # pragma: no cover - trimesh is a dependency
            trimesh = None
        if trimesh is not None and isinstance(target, trimesh.Trimesh):
            shape, has_color = _trimesh_shape(target, normalize, name)
        elif trimesh is not None and isinstance(target, trimesh.Scene):
            raise TypeError("target is a trimesh.Scene: pass one mesh (e.g. scene.to_geometry() or "
                            "trimesh.util.concatenate(scene.dump()))")
        elif not (callable(getattr(target, "sample", None))
                  or all(callable(getattr(target, a, None)) for a in ("sdf", "sdf_and_color", "bounds"))):
            raise TypeError(f"target must be a ProceduralShape, a sweethome MeshShape, a trimesh.Trimesh, SDFSamples "
                            f"or a FitTarget, got {type(target).__name__}")
        label = name or str(getattr(shape, "name", "target"))
        total = settings.pool_surface + settings.pool_uniform
        n_surface = max(1, round(n_pool * settings.pool_surface / total))
        pool_settings = dataclasses.replace(settings, pool_surface=n_surface, pool_uniform=max(1, n_pool - n_surface),
                                            seed=seed)
        pool = build_pool(shape, pool_settings, 0, None)
        pts, sdf, rgb = pool.points, pool.sdf, pool.rgb
    near = torch.nonzero(sdf.abs() < settings.near_band).reshape(-1)
    far = torch.nonzero(sdf.abs() >= settings.near_band).reshape(-1)
    if near.numel() == 0:
        raise ValueError(f"target {label!r}: no sample within {settings.near_band} of the surface (is the shape "
                         f"inside the world box [-0.5, 0.5]^3, and is sdf positive inside?)")
    if far.numel() == 0:
        far = near
    return FitTarget(label, pts.contiguous(), sdf.contiguous(), rgb.clamp(0, 1).contiguous(), near, far,
                     bool(has_color), shape).to(device)


# --------------------------------------------------------------------------------------------------------------
# fitting


@dataclass(frozen=True)
class FitResult:
    """A fitted latent.

    Attributes:
        ws_geo: (1, num_ws_geo, w_dim) detached, on the fit's device.
        ws_tex: (1, num_ws_tex, w_dim) detached.
        losses: total loss per step (``w_sdf * sdf + w_rgb * rgb``), ``steps`` floats.
        sdf_losses, rgb_losses: the two terms per step (rgb 0.0 when the target has no colours).
        mode: 'w+', 'w' or 'z'.
        z_geo, z_tex: (1, z_dim) the fitted codes in mode 'z' (None otherwise).
        wall_time_s: time of the optimisation (pool building excluded).
        target: the FitTarget that was fitted (its pool can be reused).
    """

    ws_geo: torch.Tensor
    ws_tex: torch.Tensor
    losses: tuple
    sdf_losses: tuple = ()
    rgb_losses: tuple = ()
    mode: str = "w+"
    z_geo: torch.Tensor | None = None
    z_tex: torch.Tensor | None = None
    wall_time_s: float = 0.0
    target: FitTarget | None = dataclasses.field(default=None, repr=False)

    def mesh(self, model):
        """The extracted mesh of the fitted latent (no gradients): GeneratedMesh(verts, faces, rgb in ~[-1, 1])."""
        gen = _generator_of(model)
        with torch.no_grad():
            return gen.mesh(self.ws_geo.to(_device_of(gen)), self.ws_tex.to(_device_of(gen)))


def _generator_of(model):
    from .generator import GET3DGenerator

    gen = getattr(model, "generator", model)
    if not isinstance(gen, GET3DGenerator):
        raise TypeError(f"model must be a TrainedModel (tow3d_warp.models.load_default / load_model) or a "
                        f"GET3DGenerator, got {type(model).__name__}")
    return gen


def _device_of(gen) -> torch.device:
    return gen.mapping.fc0.weight.device


def _draw(idx: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    return idx[torch.randint(0, idx.numel(), (n,), generator=gen).to(idx.device)]


def target_sdf_loss(model, ws_geo: torch.Tensor, target, *, settings: TrainSettings | None = None,
                    chunk: int = 16384) -> float:
    """Mean truncated-SDF L1 (training's, the model's ``sdf_band``) of ``ws_geo`` over ALL points of a target's
    pool (a FitTarget, or anything :func:`prepare_target` takes, sampled with seed 0): a deterministic measure of
    the geometry fit, unweighted (the fit's loss multiplies it by ``w_sdf``)."""
    gen = _generator_of(model)
    settings = _settings_of(model) if settings is None else settings
    dev = _device_of(gen)
    tgt = prepare_target(target, settings=settings, device=dev)
    if not isinstance(ws_geo, torch.Tensor) or ws_geo.dim() != 3 or ws_geo.shape[0] != 1:
        raise ValueError(f"ws_geo must be a (1, num_ws_geo, w_dim) tensor, got "
                         f"{tuple(ws_geo.shape) if isinstance(ws_geo, torch.Tensor) else type(ws_geo).__name__}")
    total = 0.0
    with torch.no_grad():
        ws = ws_geo.to(dev)
        planes = gen.synthesize(ws, None).geo
        for p, s in zip(tgt.points.split(chunk), tgt.sdf.split(chunk)):
            pred = gen.sdf(ws, p[None], planes)[0, :, 0]
            total += float(truncated_sdf_l1(pred, s, settings.sdf_band).sum())
    return total / tgt.points.shape[0]


def fit_latent(model, target, *, steps: int = 300, lr: float | None = None, seed: int = 0, n_points: int = 4096,
               mode: str = "w+", color: bool | None = None, init=None, n_pool: int = 32768, normalize: bool = False,
               device=None, progress: bool = False) -> FitResult:
    """Invert a trained generator onto a target shape: optimise a latent against the target's SDF (and colour)
    samples with the training objective (module docstring).

    Args:
        model: a :class:`tow3d_warp.models.TrainedModel` (its generator stays frozen; the objective's band and
            weights come from its training settings).
        target: see the module docstring (procedural shape, MeshShape, trimesh.Trimesh, SDFSamples, FitTarget).
        steps: Adam steps (0 returns the initial latent).
        lr: learning rate (default :data:`DEFAULT_LR` of the mode), cosine-annealed to lr / 10.
        seed: seeds the pool and the per-step point draws (the fit is deterministic for a seed on one device).
        n_points: SDF points per step, split near-surface : uniform in the training ratio (3 : 1); the colour term
            uses the near-surface ones.
        mode: 'w+' (default), 'w' or 'z' (module docstring).
        color: fit the colour term (default: when the target has colours). Without it ``ws_tex`` stays at its
            initial value (the mean texture).
        init: starting latent instead of the mean one: ``(ws_geo, ws_tex)`` for 'w+' / 'w' (for 'w' every row must
            be equal, as the mapping produces them), ``(z_geo, z_tex)`` (1, z_dim) each for 'z'.
        n_pool, normalize: passed to :func:`prepare_target` (unless target is a FitTarget).
        device: where to fit (default: the model's device). On another device a copy of the generator is used.
        progress: show a tqdm progress bar on stderr.

    Returns:
        :class:`FitResult`.

    Raises:
        TypeError: a model or target of the wrong kind. ValueError: bad arguments (with the reason).
    """
    gen = _generator_of(model)
    steps = _check_int("steps", steps, 0)
    seed = _check_int("seed", seed, 0)
    n_points = _check_int("n_points", n_points, 2)
    if mode not in FIT_MODES:
        raise ValueError(f"mode must be one of {', '.join(repr(m) for m in FIT_MODES)}, got {mode!r}")
    if lr is None:
        lr = DEFAULT_LR[mode]
    if isinstance(lr, bool) or not isinstance(lr, numbers.Real) or not math.isfinite(float(lr)) or lr <= 0:
        raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
    if color is not None and not isinstance(color, bool):
        raise ValueError(f"color must be True, False or None, got {color!r}")
    dev = _device_of(gen) if device is None else torch.device(device)
    if dev != _device_of(gen):
        gen = copy.deepcopy(gen).to(dev)
    settings = _settings_of(model)
    tgt = prepare_target(target, n_pool=n_pool, seed=seed, settings=settings, normalize=normalize, device=dev)
    use_color = tgt.has_color if color is None else color
    if use_color and not tgt.has_color:
        raise ValueError(f"color=True but the target {tgt.name!r} has no colours")

    cfg = gen.config
    dtype = gen.mapping.fc0.weight.dtype
    n_near = max(1, min(n_points - 1, round(n_points * settings.n_near / (settings.n_near + settings.n_far))))
    n_far = n_points - n_near

    # ---- the variables
    def _check_init(pair, shapes, what):
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
            raise ValueError(f"init must be a pair {what}, got {type(pair).__name__}")
        out = []
        for t, want, nm in zip(pair, shapes, ("geo", "tex")):
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != want:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"init {nm} must have shape {want} for mode {mode!r}, got {got}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"init {nm} contains NaN or Inf values")
            out.append(t.detach().to(dev, dtype).clone())
        return out

    w_avg_geo = gen.mapping_geo.w_avg.detach().to(dtype)
    w_avg_tex = gen.mapping.w_avg.detach().to(dtype)
    if mode == "z":
        if init is None:
            codes_geo, codes_tex = getattr(model, "codes_geo", None), getattr(model, "codes_tex", None)
            if isinstance(codes_geo, torch.Tensor) and codes_geo.numel():
                v_geo = codes_geo.mean(0, keepdim=True).to(dev, dtype)
                v_tex = codes_tex.mean(0, keepdim=True).to(dev, dtype)
            else:
                v_geo = torch.zeros(1, cfg.z_dim, device=dev, dtype=dtype)
                v_tex = torch.zeros(1, cfg.z_dim, device=dev, dtype=dtype)
        else:
            v_geo, v_tex = _check_init(init, ((1, cfg.z_dim), (1, cfg.z_dim)), "(z_geo, z_tex)")
    else:
        if init is None:
            base_geo = w_avg_geo.reshape(1, 1, -1).expand(1, cfg.num_ws_geo, -1)
            base_tex = w_avg_tex.reshape(1, 1, -1).expand(1, cfg.num_ws_tex, -1)
        else:
            base_geo, base_tex = _check_init(init, ((1, cfg.num_ws_geo, cfg.w_dim), (1, cfg.num_ws_tex, cfg.w_dim)),
                                             "(ws_geo, ws_tex)")
        if mode == "w":
            if init is not None and not all(bool(torch.allclose(b, b[:, :1].expand_as(b))) for b in (base_geo, base_tex)):
                raise ValueError("mode 'w' needs an init whose ws rows are all equal (one w per mapping); "
                                 "use mode 'w+' to start from per-row ws")
            v_geo, v_tex = base_geo[:, :1].clone(), base_tex[:, :1].clone()
        else:
            v_geo, v_tex = base_geo.clone(), base_tex.clone()
    v_geo.requires_grad_(True)
    v_tex.requires_grad_(use_color)

    def latents():
        if mode == "z":
            return gen.map_geo(v_geo), gen.map_tex(v_tex)
        if mode == "w":
            return v_geo.expand(1, cfg.num_ws_geo, -1), v_tex.expand(1, cfg.num_ws_tex, -1)
        return v_geo, v_tex

    params = [v_geo] + ([v_tex] if use_color else [])
    opt = torch.optim.Adam(params, lr=float(lr), betas=(0.9, 0.99))
    g = torch.Generator().manual_seed(seed + 1)
    losses, sdf_losses, rgb_losses = [], [], []
    bar = None
    if progress and steps:
        try:
            from tqdm import tqdm

            bar = tqdm(total=steps, desc=f"fit {tgt.name}"[:40], unit="it", file=sys.stderr, dynamic_ncols=True,
                       mininterval=1.0, leave=False)
        except ImportError:
            bar = None
    t0 = time.perf_counter()
    try:
        for step in range(steps):
            f = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(1, steps)))
            for grp in opt.param_groups:
                grp["lr"] = float(lr) * f
            i_near, i_far = _draw(tgt.near, n_near, g), _draw(tgt.far, n_far, g)
            idx = torch.cat([i_near, i_far])
            pts, target_sdf = tgt.points[idx][None], tgt.sdf[idx]
            ws_geo, ws_tex = latents()
            planes = gen.synthesize(ws_geo, ws_tex if use_color else None)
            pred = gen.sdf(ws_geo, pts, planes.geo)[0, :, 0]
            l_sdf = truncated_sdf_l1(pred, target_sdf, settings.sdf_band).mean()
            loss = settings.w_sdf * l_sdf
            l_rgb = torch.zeros((), device=dev)
            if use_color:
                rgb = gen.rgb(ws_tex, pts[:, :n_near], planes.tex)[0]
                l_rgb = (rgb - (tgt.rgb[i_near] * 2 - 1)).abs().mean()
                loss = loss + settings.w_rgb * l_rgb
            if not bool(torch.isfinite(loss)):
                raise FloatingPointError(f"non-finite fit loss at step {step} (sdf {float(l_sdf):.3g}, "
                                         f"rgb {float(l_rgb):.3g}); try a smaller lr than {lr}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            sdf_losses.append(float(l_sdf.detach()))
            rgb_losses.append(float(l_rgb.detach()))
            if bar is not None:
                bar.update(1)
                if step % 10 == 0:
                    bar.set_postfix({"sdf": f"{sdf_losses[-1]:.4f}", "rgb": f"{rgb_losses[-1]:.3f}"}, refresh=False)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    with torch.no_grad():
        ws_geo, ws_tex = latents()
        ws_geo = ws_geo.detach().contiguous().clone()
        ws_tex = ws_tex.detach().contiguous().clone()
    return FitResult(ws_geo, ws_tex, tuple(losses), tuple(sdf_losses), tuple(rgb_losses), mode,
                     v_geo.detach().clone() if mode == "z" else None,
                     v_tex.detach().clone() if mode == "z" else None, wall, tgt)
