"""Where an edit's render error lies: near the drag, or far from it (docs/METHOD.md, seventeenth session).

For each drag task of an evaluation folder and each method, the edited and the original shape are rendered from the
evaluation views (the folder's own renders, so the PSNR is the report's), and each pixel's squared error is assigned
the 3D distance from the surface point it shows (on either render) to the nearest drag path (handle -> target).
Printed per split and method: the share of the squared error within 0.05 / 0.1 / 0.2 of a path, the share far from
it (>= 0.1) on surface that moved (the two renders' points more than 0.01 apart, or one render empty there), and the
PSNR an edit would have if every pixel beyond 0.1 / 0.2 were unchanged.

    python examples/error_locality.py reports/v11cpu --methods drag3d,tow3d --json usd_out/locality.json
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
from pathlib import Path

import torch

RADII = (0.05, 0.1, 0.2)


def _positions(mesh, mvp, resolution: int):
    """(views, H, W, 3) surface points seen by each pixel (rows top-down, as the stored renders) and the coverage."""
    from tow3d_warp.ops import render

    v = mesh.verts.detach().float().contiguous()
    f = mesh.faces.to(torch.int32).contiguous()
    if v.shape[0] == 0 or f.shape[0] == 0:
        n = mvp.shape[0]
        return torch.zeros(n, resolution, resolution, 3), torch.zeros(n, resolution, resolution, dtype=torch.bool)
    rgba = render(v, f, (v + 1.0).contiguous(), mvp, resolution, antialiased=False)  # colours kept positive
    return (rgba[..., :3] - 1.0).flip(1), (rgba[..., 3] > 0.5).flip(1)


def _path_distance(p: torch.Tensor, handles, targets) -> torch.Tensor:
    """(..., ) distance of the points p (..., 3) to the nearest drag path."""
    from tow3d_warp.edit import path_distance

    starts, ends = torch.tensor(handles, dtype=p.dtype), torch.tensor(targets, dtype=p.dtype)
    return path_distance(p.reshape(-1, 3), starts, ends).reshape(p.shape[:-1])


def _psnr_views(se: torch.Tensor) -> float:
    return sum(-10 * math.log10(max(float(se[i].mean()), 1e-12)) for i in range(se.shape[0])) / se.shape[0]


def locality(folder: Path, methods, tasks=None) -> list[dict]:
    from tow3d_warp.edit import EditSession
    from tow3d_warp.evaluation.metrics_image import eval_cameras
    from tow3d_warp.evaluation.suite import load_suite
    from tow3d_warp.models import load_default

    header = json.loads((folder / "results.json").read_text())
    settings = header.get("settings") or {}
    n_views, res = int(settings.get("n_views", 6)), int(settings.get("render_resolution", 128))
    suite = load_suite(header.get("suite", {}).get("name", "default") if isinstance(header.get("suite"), dict)
                       else "default")
    mvp, _ = eval_cameras(n_views)
    models, rows = {}, []
    for t in suite.tasks:
        if t.kind == "ground-truth" or (tasks and not any(fnmatch.fnmatchcase(t.id, p) for p in tasks)):
            continue
        have = [m for m in methods if (folder / "latents" / f"{t.id}__{m}.pt").is_file()]
        if not have:
            continue
        if t.category not in models:
            models[t.category] = load_default(t.category)
        model = models[t.category]
        first = EditSession(model, seed=int(t.task["seed"]), truncation_psi=t.task.get("psi"))
        pos0, cov0 = _positions(first.mesh, mvp, res)
        img0 = torch.load(folder / "renders" / f"{t.id}__original.pt").float() / 255
        d0 = _path_distance(pos0, t.handles, t.targets)
        for m in have:
            lat = torch.load(folder / "latents" / f"{t.id}__{m}.pt", weights_only=True)
            with torch.no_grad():
                mesh = model.generator.mesh(lat["ws_geo"], lat["ws_tex"])
            pos1, cov1 = _positions(mesh, mvp, res)
            d1 = _path_distance(pos1, t.handles, t.targets)
            far = torch.full_like(d0, math.inf)
            dist = torch.minimum(torch.where(cov0, d0, far), torch.where(cov1, d1, far))
            img1 = torch.load(folder / "renders" / f"{t.id}__{m}.pt").float() / 255
            se = ((img1 - img0) ** 2).mean(1)
            total = float(se.sum().clamp_min(1e-12))
            same = cov0 & cov1 & ((pos0 - pos1).norm(dim=-1) < 0.01)
            row = {"task": t.id, "method": m, "split": t.split, "psnr": _psnr_views(se),
                   "far_moved": float(se[(dist >= 0.1) & ~same].sum()) / total}
            for r in RADII:
                row[f"near_{r}"] = float(se[dist < r].sum()) / total
                row[f"psnr_if_far_unchanged_{r}"] = _psnr_views(torch.where(dist < r, se, torch.zeros_like(se)))
            rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path, help="an evaluation folder (tow3d eval --out) with results.json")
    p.add_argument("--methods", default="drag3d,tow3d", help="comma-separated methods (default drag3d,tow3d)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids or patterns (default: every drag task)")
    p.add_argument("--json", type=Path, default=None, help="write the per-task rows here")
    a = p.parse_args(argv)
    if not (a.folder / "results.json").is_file():
        print(f"error: {a.folder / 'results.json'} not found", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    rows = locality(a.folder, a.methods.split(","), a.tasks.split(",") if a.tasks else None)
    if not rows:
        print("error: no drag task of those methods has a latent in that folder", file=sys.stderr)
        return 2
    keys = [f"near_{r}" for r in RADII] + ["far_moved", "psnr"] + [f"psnr_if_far_unchanged_{r}" for r in RADII[1:]]
    print("| split | method | drags | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 3) + "|")
    for split in ("tune", "heldout"):
        for m in a.methods.split(","):
            sel = [r for r in rows if r["split"] == split and r["method"] == m]
            if sel:
                vals = [sum(r[k] for r in sel) / len(sel) for k in keys]
                print(f"| {split} | {m} | {len(sel)} | " + " | ".join(f"{v:.3f}" if v < 1.5 else f"{v:.2f}"
                                                                   for v in vals) + " |")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
