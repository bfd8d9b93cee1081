"""Measurements behind the engine's open choices (docs/METHOD.md): runs EditConfig variants on a few drags of a
default model and prints, per variant, how far the handles got and how much the rest of the shape changed.

    python examples/method_study.py --category chair --seeds 11 2 --iters 60 --json usd_out/method_study.json \
        --variant drag3d --variant tow3d --variant "tow3d rows=0:" --variant "tow3d shove_lr=0.001"

A variant is a method name followed by EditConfig overrides (rows=START:STOP, numbers otherwise). Per run:
final largest handle distance, iterations, wall time, Chamfer-L1 and Hausdorff between the edited and the original
surface (10k samples each), PSNR of 6 renders before/after (mean over views), and the EfficientNet-Lite0 cosine
distance of those renders (mean 1 - cos; the semantic loss's own measure).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch


def parse_variant(text: str):
    from tow3d_warp.edit import config_for_method

    parts = text.split()
    kw = {}
    for item in parts[1:]:
        k, _, v = item.partition("=")
        if k == "rows":
            a, _, b = v.partition(":")
            kw[k] = (int(a), int(b) if b else None)
        else:
            kw[k] = int(v) if v.lstrip("-").isdigit() else float(v)
    return parts[0], kw, config_for_method


def drags(model, seed: int):
    """Two drags per shape: the top of the chair back (or the highest point) up and back, and the lowest point
    outwards (a leg foot / wheel), both by 0.05."""
    m = model.mesh(seed)
    v = m.verts
    top = v[v[:, 1].argmax()]
    low = v[(v[:, 1] - 0.2 * (v[:, 0].abs() + v[:, 2].abs())).argmin()]
    out = torch.sign(low[[0, 2]]) * 0.035
    return [("top", top, top + torch.tensor([0.0, 0.04, -0.03])),
            ("foot", low, low + torch.tensor([float(out[0]), 0.0, float(out[1])]))]


def views(mesh, res=128):
    from tow3d_warp.export import render_preview

    imgs = []
    for az in range(0, 360, 60):
        imgs.append(render_preview(mesh.verts, mesh.faces, ((mesh.rgb + 1) / 2).clamp(0, 1), res, azimuth_deg=az))
    return torch.stack(imgs).permute(0, 3, 1, 2)


def psnr(a, b):
    mse = ((a - b) ** 2).mean(dim=(1, 2, 3)).clamp_min(1e-12)
    return float((10 * torch.log10(1.0 / mse)).mean())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--category", default="chair")
    p.add_argument("--seeds", type=int, nargs="+", default=[11])
    p.add_argument("--iters", type=int, default=60)
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    p.add_argument("--only", default=None, help="top or foot")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from tow3d_warp.edit import EditSession
    from tow3d_warp.encoders import load_encoder
    from tow3d_warp.metrics import chamfer_l1, hausdorff, sample_surface
    from tow3d_warp.models import load_default

    model = load_default(args.category)
    enc = load_encoder("efficientnet-lite0")
    variants = args.variant or ["drag3d", "tow3d"]
    rows = []
    for seed in args.seeds:
        m0 = model.mesh(seed)
        p0, _ = sample_surface(m0.verts, m0.faces, 10000, seed=0)
        v0 = views(m0)
        with torch.no_grad():
            e0 = enc(v0)
        for name, h, t in drags(model, seed):
            if args.only and name != args.only:
                continue
            for var in variants:
                method, kw, make = parse_variant(var)
                cfg = make(method, max_iters=args.iters, **kw)
                s = EditSession(model, seed=seed)
                s.set_drag(h[None], t[None])
                t0 = time.perf_counter()
                last = None
                for st in s.run(cfg):
                    last = st
                wall = time.perf_counter() - t0
                m1 = last.mesh
                p1, _ = sample_surface(m1.verts, m1.faces, 10000, seed=0)
                v1 = views(m1)
                with torch.no_grad():
                    e1 = enc(v1)
                row = {"seed": seed, "drag": name, "variant": var, "distance": last.max_distance,
                       "iterations": last.iteration, "reached": last.stop_reason == "reached", "wall_s": wall,
                       "chamfer": chamfer_l1(p0, p1), "hausdorff": hausdorff(p0, p1), "psnr": psnr(v0, v1),
                       "effnet_cos": float((1 - torch.nn.functional.cosine_similarity(e0, e1)).mean())}
                rows.append(row)
                print(f"seed {seed:3d} {name:5s} {var:32s} dist {row['distance']:.4f} it {row['iterations']:3d} "
                      f"{wall:6.1f}s  CD {row['chamfer']:.4f} HD {row['hausdorff']:.4f} PSNR {row['psnr']:.2f} "
                      f"effnet {row['effnet_cos']:.4f}", flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump({"category": args.category, "iters": args.iters, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
