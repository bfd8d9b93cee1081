"""How much of an edit's Hausdorff distance the drag itself asks for, and where the rest lies (docs/METHOD.md,
twenty-seventh session).

An edit that brings its handles to their targets has a surface that passes through the targets, so its Hausdorff
distance to the original surface is at least each target's distance to the original surface, less the distance
the edited surface leaves between it and the target: the *floor* of that task, for any method. For each drag task
of an evaluation folder this prints, per split and method, the mean floor (exact point-to-mesh distances with
trimesh), the mean Hausdorff distance (the report's), its ratio to the floor and to Drag3D's, and where the
Hausdorff distance is attained on meshes regenerated from the saved latents (surface samples of both meshes, the
farthest one from the other surface): its distance to the nearest drag path (handle -> target), so "near" (< 0.2)
and "far" share of the excess over the floor.

    python examples/hausdorff_floor.py reports/v27 --methods drag3d,tow3d --json usd_out/hd_floor.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

NEAR = 0.2  # a Hausdorff point within this of a drag path counts as "near the drag"


def _hausdorff_point(edited, original, n: int, seed: int):
    """(Hausdorff distance on n surface samples of each mesh, the sample that attains it)."""
    from scipy.spatial import cKDTree

    from tow3d_warp.metrics import sample_surface

    pa = sample_surface(edited.verts.double(), edited.faces, n, seed=seed + 1)[0].numpy()
    pb = sample_surface(original.verts.double(), original.faces, n, seed=seed)[0].numpy()
    dab, dba = cKDTree(pb).query(pa)[0], cKDTree(pa).query(pb)[0]
    if dab.max() >= dba.max():
        return float(dab.max()), pa[int(dab.argmax())]
    return float(dba.max()), pb[int(dba.argmax())]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="an evaluation folder (results.json, latents/)")
    ap.add_argument("--methods", default="drag3d,tow3d", help="comma-separated methods (default drag3d,tow3d)")
    ap.add_argument("--samples", type=int, default=10000, help="surface samples per mesh for the Hausdorff point")
    ap.add_argument("--json", type=Path, help="also write the per-task numbers here")
    args = ap.parse_args(argv)
    res = args.folder / "results.json"
    if not res.is_file():
        print(f"hausdorff_floor: {res}: no such file", file=sys.stderr)
        return 2
    import trimesh

    from tow3d_warp.edit import path_distance
    from tow3d_warp.evaluation.suite import load_suite
    from tow3d_warp.models import load_default

    torch.set_num_threads(1)
    entries = json.loads(res.read_text())["entries"]
    methods = [m for m in args.methods.split(",") if m]
    suite = {t.id: t.task for t in load_suite().tasks}
    models, rows = {}, {}
    for key, e in sorted(entries.items()):
        task, method = key.split("/")
        if method not in methods or e.get("kind") != "drag" or e.get("status") != "ok" or task not in suite:
            continue
        t = suite[task]
        cat = t["category"]
        if cat not in models:
            models[cat] = load_default(cat)
        gen = models[cat].generator
        if task not in rows:
            with torch.no_grad():
                orig = models[cat].mesh(t["seed"])
            tm = trimesh.Trimesh(orig.verts.double().numpy(), orig.faces.numpy(), process=False)
            d = trimesh.proximity.closest_point(tm, np.asarray(t["targets"], float))[1]
            rows[task] = {"split": e["split"], "target_to_original": [float(x) for x in d], "orig": orig}
        r = rows[task]
        gap = e.get("target_surface_distances") or [0.0] * len(r["target_to_original"])
        floor = max(0.0, max(a - b for a, b in zip(r["target_to_original"], gap)))
        lat = torch.load(args.folder / "latents" / f"{task}__{method}.pt", weights_only=True)
        with torch.no_grad():
            edited = gen.mesh(lat["ws_geo"], lat["ws_tex"])
        hd, point = _hausdorff_point(edited, r["orig"], args.samples, seed=0)
        where = float(path_distance(torch.from_numpy(point[None]), torch.tensor(t["handles"], dtype=torch.float64),
                                    torch.tensor(t["targets"], dtype=torch.float64))[0])
        r[method] = {"floor": floor, "hausdorff": e["mesh"]["hausdorff"], "hausdorff_here": hd,
                     "hausdorff_point_path_distance": where}
        print(f"{task:10s} {method:14s} floor {100 * floor:6.2f}  HD {100 * e['mesh']['hausdorff']:6.2f}  "
              f"(here {100 * hd:6.2f}, {where:.3f} from the drag path)", flush=True)
    for split in ("tune", "heldout"):
        ts = [t for t, r in rows.items() if r["split"] == split and all(m in r for m in methods)]
        if not ts:
            continue
        print(f"\n{split} ({len(ts)} drags)")
        base = statistics.mean(rows[t][methods[0]]["hausdorff"] for t in ts)
        for m in methods:
            fl = statistics.mean(rows[t][m]["floor"] for t in ts)
            hd = statistics.mean(rows[t][m]["hausdorff"] for t in ts)
            far = [t for t in ts if rows[t][m]["hausdorff_point_path_distance"] >= NEAR]
            excess = sum(rows[t][m]["hausdorff"] - rows[t][m]["floor"] for t in ts)
            excess_far = sum(rows[t][m]["hausdorff"] - rows[t][m]["floor"] for t in far)
            print(f"  {m:14s} floor {100 * fl:5.2f}  HD {100 * hd:5.2f}  HD/floor {hd / fl:4.2f}  "
                  f"HD/{methods[0]} {hd / base:4.2f}  floor/{methods[0]} {fl / base:4.2f}  HD point >= {NEAR} "
                  f"from the drag in {len(far)} ({100 * excess_far / excess:3.0f} % of the excess over the floor)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({t: {k: v for k, v in r.items() if k != "orig"} for t, r in rows.items()},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
