"""Kernel-level profiler: each Warp op, forward and forward+backward, against its pure-torch reference.

Every case is prepared first, warmed up (JIT compile, caches), then timed ``repeat`` times with device
synchronisation; the table reports the median and the spread (min-max) in milliseconds, the reference/Warp ratio
(> 1 means Warp is faster) and, where it applies, effective bandwidth (bytes that must move / time).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import torch

PRESETS = {
    # name: (triplane (R, C, N) list, raster (tris, res) list, arap N list, dmtet res list)
    "full": (
        [(128, 32, 10_000), (128, 32, 100_000), (128, 32, 1_000_000), (256, 32, 10_000), (256, 32, 100_000),
         (256, 32, 1_000_000)],
        [(10_000, 256), (10_000, 512), (100_000, 256), (100_000, 512)],
        [500, 2000],
        [64, 90],
    ),
    "quick": ([(128, 32, 10_000), (256, 32, 100_000)], [(10_000, 256)], [500, 2000], [64]),
    "smoke": ([(16, 8, 500)], [(500, 32)], [64], [8]),
}


@dataclass
class Timing:
    median_ms: float
    min_ms: float
    max_ms: float

    def __str__(self) -> str:
        return f"{self.median_ms:9.2f} ({self.min_ms:.2f}-{self.max_ms:.2f})"


@dataclass
class Row:
    op: str
    case: str
    warp_fwd: Timing
    warp_fwdbwd: Timing
    ref_fwd: Timing | None
    ref_fwdbwd: Timing | None
    bytes_fwd: float | None = None  # bytes that must move in the forward pass (the floor)
    bytes_fwdbwd: float | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)

    def ratio(self, which: str) -> float | None:
        ref = getattr(self, f"ref_{which}")
        warp = getattr(self, f"warp_{which}")
        return None if ref is None else ref.median_ms / warp.median_ms

    def gbps(self, which: str) -> float | None:
        b = getattr(self, f"bytes_{which}")
        return None if b is None else b / (getattr(self, f"warp_{which}").median_ms * 1e-3) / 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_fn(fn: Callable[[], object], device: torch.device, warmup: int, repeat: int) -> Timing:
    for _ in range(warmup):
        fn()
    _sync(device)
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        samples.append((time.perf_counter() - t0) * 1e3)
    return Timing(statistics.median(samples), min(samples), max(samples))


def _fwd_bwd(forward: Callable[[], torch.Tensor], leaves: list[torch.Tensor]):
    """(forward closure, forward+backward closure). The forward runs with autograd recording, as it does inside an
    optimisation loop, for the Warp op and the reference alike."""

    def fwd():
        return forward()

    def fwdbwd():
        for x in leaves:
            x.grad = None
        out = forward()
        out.backward(torch.ones_like(out) if out.dim() else None)

    return fwd, fwdbwd


# ----------------------------------------------------------------------------------------------------------------
# cases


def _triplane_rows(device, cases, warmup, repeat, progress):
    from .ops.triplane import sample_triplane, sample_triplane_torch

    rows = []
    for r, c, n in cases:
        progress(f"triplane R={r} C={c} N={n}")
        g = torch.Generator(device="cpu").manual_seed(0)
        planes = torch.randn(3, r, r, c, generator=g).to(device).requires_grad_(True)
        points = (torch.rand(n, 3, generator=g) * 2 - 1).to(device)
        w_f, w_fb = _fwd_bwd(lambda: sample_triplane(planes, points), [planes])
        r_f, r_fb = _fwd_bwd(lambda: sample_triplane_torch(planes, points), [planes])
        plane_bytes = 3 * r * r * c * 4
        io = n * 3 * 4 + n * c * 4  # points in, features out
        rows.append(Row(
            "triplane", f"R={r} C={c} N={n:.0e}",
            time_fn(w_f, device, warmup, repeat), time_fn(w_fb, device, warmup, repeat),
            time_fn(r_f, device, warmup, repeat), time_fn(r_fb, device, warmup, repeat),
            bytes_fwd=io + plane_bytes,
            # backward: read points and grad_out again, write the plane gradient (zeroed, then accumulated)
            bytes_fwdbwd=io + plane_bytes + io + 2 * plane_bytes,
            note="ref: grid_sample on channel-first planes (permute included)",
        ))
    return rows


def bumpy_sphere(n_faces: int, dtype=torch.float32, device=None):
    """A closed, non-convex test mesh with about ``n_faces`` triangles (a UV sphere with radial bumps)."""
    import trimesh

    k = max(4, int(round(math.sqrt(n_faces / 4))))  # a UV sphere of count (k, k) has about 4 k^2 faces
    mesh = trimesh.creation.uv_sphere(radius=0.35, count=[k, k])
    v = torch.tensor(mesh.vertices, dtype=torch.float64)
    bump = 1 + 0.15 * torch.sin(5 * v[:, 0] / 0.35) * torch.cos(4 * v[:, 1] / 0.35)
    v = v * bump[:, None]
    colors = (v - v.min(0).values) / (v.max(0).values - v.min(0).values)
    return (v.to(dtype=dtype, device=device), torch.tensor(mesh.faces, device=device),
            colors.to(dtype=dtype, device=device))


def _raster_rows(device, cases, warmup, repeat, progress):
    from .ops.camera import orbit_cameras
    from .ops.raster import (antialias, antialias_torch, edge_adjacency, interpolate, interpolate_torch, rasterize,
                             rasterize_torch, visibility_raycast)

    rows = []
    for n_faces, res in cases:
        progress(f"raster {n_faces} tris, 6 x {res}^2")
        verts, faces, colors = bumpy_sphere(n_faces, device=device)
        verts.requires_grad_(True)
        colors.requires_grad_(True)
        mvp, _ = orbit_cameras(6, radius=1.2, elevation_deg=20.0, device=device)
        topo = edge_adjacency(faces)

        def warp_pipeline():
            frags = rasterize(verts, faces, mvp, res)
            rgb = interpolate(colors, faces, frags)
            rgba = torch.cat([rgb, frags.mask.to(rgb.dtype)[..., None]], -1)
            return antialias(rgba, frags, verts, faces, mvp, topo)

        face_id = rasterize(verts.detach(), faces, mvp, res).face_id

        def ref_pipeline():
            frags = rasterize_torch(verts, faces, mvp, res, face_id=face_id)
            rgb = interpolate_torch(colors, faces, frags)
            rgba = torch.cat([rgb, frags.mask.to(rgb.dtype)[..., None]], -1)
            return antialias_torch(rgba, frags, verts, faces, mvp, topo)

        w_f, w_fb = _fwd_bwd(warp_pipeline, [verts, colors])
        r_f, r_fb = _fwd_bwd(ref_pipeline, [verts, colors])
        vd = verts.detach()
        # visibility alone: the z-buffer that rasterize uses vs the wp.Mesh ray caster it was chosen over
        zbuf = time_fn(lambda: rasterize(vd, faces, mvp, res), device, warmup, repeat)
        rays = time_fn(lambda: visibility_raycast(vd, faces, mvp, res), device, warmup, repeat)
        pixels = 6 * res * res
        # floor: face ids + barycentrics + depth + RGBA written once per pixel; mesh read once per view
        fwd_bytes = pixels * (4 + 12 + 4 + 16 + 16) + 6 * (verts.numel() * 4 + faces.numel() * 4)
        rows.append(Row(
            "raster", f"{faces.shape[0]} tris 6x{res}^2",
            time_fn(w_f, device, warmup, repeat), time_fn(w_fb, device, warmup, repeat),
            time_fn(r_f, device, warmup, repeat), time_fn(r_fb, device, warmup, repeat),
            bytes_fwd=fwd_bytes, bytes_fwdbwd=3 * fwd_bytes,
            note="rasterize+interpolate+antialias; ref takes Warp's face ids (no visibility)",
            extra={"zbuffer_rasterize_ms": asdict(zbuf), "raycast_visibility_ms": asdict(rays)},
        ))
    return rows


def _arap_rows(device, cases, warmup, repeat, progress):
    from .ops.arap import arap_energy, arap_energy_torch, knn

    rows = []
    for n in cases:
        progress(f"arap N={n} k=5")
        g = torch.Generator(device="cpu").manual_seed(0)
        rest = torch.rand(n, 3, generator=g).to(device)
        deformed = (rest + 0.05 * torch.randn(n, 3, generator=g).to(device)).requires_grad_(True)
        nbrs = knn(rest, 5)
        w_f, w_fb = _fwd_bwd(lambda: arap_energy(rest, deformed, nbrs), [deformed])
        r_f, r_fb = _fwd_bwd(lambda: arap_energy_torch(rest, deformed, nbrs), [deformed])
        rows.append(Row(
            "arap", f"N={n} k=5",
            time_fn(w_f, device, warmup, repeat), time_fn(w_fb, device, warmup, repeat),
            time_fn(r_f, device, warmup, repeat), time_fn(r_fb, device, warmup, repeat),
            bytes_fwd=n * (3 * 4 * 2 + 5 * 4), note="rotations (local step) + energy; ref: torch.linalg.svd",
        ))
    return rows


def _dmtet_rows(device, cases, warmup, repeat, progress):
    from .ops.dmtet import marching_tets, marching_tets_torch, tet_grid

    rows = []
    for res in cases:
        progress(f"dmtet grid {res}")
        verts, tets = tet_grid(res, device=device)
        sdf = (0.3 - verts.norm(dim=1) + 0.02 * torch.sin(20 * verts[:, 0])).requires_grad_(True)
        defo = torch.zeros_like(verts).requires_grad_(True)

        def warp_mesh():
            v, _ = marching_tets(verts, tets, sdf, defo)
            return v.square().sum()

        def ref_mesh():
            v, _ = marching_tets_torch(verts, tets, sdf, defo)
            return v.square().sum()

        w_f, w_fb = _fwd_bwd(warp_mesh, [sdf, defo])
        r_f, r_fb = _fwd_bwd(ref_mesh, [sdf, defo])
        rows.append(Row(
            "dmtet", f"grid {res}: {tets.shape[0]} tets",
            time_fn(w_f, device, warmup, repeat), time_fn(w_fb, device, warmup, repeat),
            time_fn(r_f, device, warmup, repeat), time_fn(r_fb, device, warmup, repeat),
            bytes_fwd=tets.numel() * tets.element_size() + verts.numel() * 4 * 2 + sdf.numel() * 4,
            note="marching tets incl. compaction",
        ))
    return rows


OPS = {"triplane": _triplane_rows, "raster": _raster_rows, "arap": _arap_rows, "dmtet": _dmtet_rows}


# ----------------------------------------------------------------------------------------------------------------


def _cpu_name() -> str:
    from .hardware import cpu_model

    return cpu_model()



def environment(device: torch.device) -> dict:
    import warp as wp

    info = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "device": str(device),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "warp": wp.__version__,
        "torch_threads": torch.get_num_threads(),
        "command": " ".join(sys.argv),
        "platform": platform.platform(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def format_table(rows: list[Row]) -> str:
    head = (f"{'op':9} {'case':28} {'warp fwd ms':>22} {'ref fwd ms':>22} {'ratio':>6} {'warp f+b ms':>22} "
            f"{'ref f+b ms':>22} {'ratio':>6} {'GB/s f':>7} {'GB/s f+b':>8}")
    lines = [head, "-" * len(head)]

    def fmt(x, spec):
        return format(x, spec) if x is not None else "-".rjust(len(format(1.0, spec)))

    for r in rows:
        lines.append(
            f"{r.op:9} {r.case:28} {str(r.warp_fwd):>22} {str(r.ref_fwd) if r.ref_fwd else '-':>22} "
            f"{fmt(r.ratio('fwd'), '6.2f')} {str(r.warp_fwdbwd):>22} {str(r.ref_fwdbwd) if r.ref_fwdbwd else '-':>22} "
            f"{fmt(r.ratio('fwdbwd'), '6.2f')} {fmt(r.gbps('fwd'), '7.2f')} {fmt(r.gbps('fwdbwd'), '8.2f')}"
        )
    lines.append("ratio = torch reference median / Warp median (> 1: Warp faster). Spread is min-max.")
    for r in rows:
        if "raycast_visibility_ms" in r.extra:
            z, c = r.extra["zbuffer_rasterize_ms"]["median_ms"], r.extra["raycast_visibility_ms"]["median_ms"]
            lines.append(f"visibility {r.case}: z-buffer rasterize (no grad) {z:.2f} ms, wp.Mesh ray cast incl. BVH "
                         f"build {c:.2f} ms ({c / z:.2f}x)")
    notes = {r.op: r.note for r in rows if r.note}
    lines += [f"  {op}: {note}" for op, note in notes.items()]
    return "\n".join(lines)


def run_profile(device, preset: str = "full", ops=None, warmup: int = 2, repeat: int = 7,
                progress: Callable[[str], None] | None = None) -> tuple[list[Row], dict]:
    """Run the sweep on ``device``; returns the rows and the environment record."""
    from . import _warp

    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device} requested but torch sees no CUDA device")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    ops = list(OPS) if ops is None else list(ops)
    unknown = [o for o in ops if o not in OPS]
    if unknown:
        raise ValueError(f"unknown op(s) {', '.join(unknown)}; choose from {', '.join(OPS)}")
    _warp.init()
    progress = progress or (lambda msg: None)
    tri, ras, arap, dmt = PRESETS[preset]
    sizes = {"triplane": tri, "raster": ras, "arap": arap, "dmtet": dmt}
    rows: list[Row] = []
    for op in ops:
        rows += OPS[op](device, sizes[op], warmup, repeat, progress)
    return rows, environment(device)


def to_json(rows: list[Row], env: dict) -> dict:
    out = []
    for r in rows:
        d = asdict(r)
        d["ratio_fwd"], d["ratio_fwdbwd"] = r.ratio("fwd"), r.ratio("fwdbwd")
        d["gbps_fwd"], d["gbps_fwdbwd"] = r.gbps("fwd"), r.gbps("fwdbwd")
        out.append(d)
    return {"environment": env, "rows": out}


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="tow3d profile", description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda:N (default: cpu)")
    p.add_argument("--preset", default="full", choices=list(PRESETS), help="size sweep (default: full)")
    p.add_argument("--quick", action="store_const", const="quick", dest="preset", help="same as --preset quick")
    p.add_argument("--ops", default=",".join(OPS), help=f"comma-separated subset of {','.join(OPS)}")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs before timing (default: 2)")
    p.add_argument("--repeat", type=int, default=7, help="timed runs per measurement (default: 7)")
    p.add_argument("--json", default=None, help="write the results as JSON to this path")
    args = p.parse_args(argv)
    if args.repeat < 1 or args.warmup < 0:
        p.error("--repeat must be >= 1 and --warmup >= 0")
    try:
        rows, env = run_profile(args.device, args.preset, [o for o in args.ops.split(",") if o], args.warmup,
                                args.repeat, progress=lambda m: print(f"  timing {m} ...", file=sys.stderr, flush=True))
    except (ValueError, RuntimeError) as e:
        print(f"tow3d profile: error: {e}", file=sys.stderr)
        return 2
    print(f"# {env['date']}  device={env['device']} {env.get('gpu', env['cpu'])}  torch {env['torch']} "
          f"warp {env['warp']}  torch threads {env['torch_threads']}")
    print(format_table(rows))
    if args.json:
        from pathlib import Path

        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(to_json(rows, env), indent=1))
        tmp.replace(path)
        print(f"wrote {path}")
    return 0
