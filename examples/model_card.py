"""Measure the numbers of a model card (docs/MODELS.md) for one shipped default model.

    python examples/model_card.py --category chair                       # writes docs/model_card_chair.json
    python examples/model_card.py --category table --fit-steps 300 --n-train 12 --out /tmp/table.json

What it measures (all on the CPU, ``--threads`` torch threads, 1 by default):

* reconstruction quality: Chamfer-L1 and normal consistency (:mod:`tow3d_warp.metrics`, ``--points`` area-weighted
  surface samples on each side; reconstruction -> target is "accuracy", target -> reconstruction "completeness") of

  - ``train``: ``--n-train`` training shapes (half procedural, half real, evenly spread over the training list),
    reconstructed twice: from their trained auto-decoder codes (``model.training_ws(i)``, no fitting) and by latent
    fitting from the mean latent (:func:`tow3d_warp.fit.fit_latent`, ``--fit-steps`` steps, ``--mode``);
  - ``heldout_real``: every held-out sweethome mesh of the category (``sweethome.HELDOUT_IDS``), latent-fitted;
  - ``heldout_procedural``: procedural seeds ``--heldout-seed0 ...`` (training uses seeds 0..63), latent-fitted;
  - for the held-out sets also the mean latent's own mesh (``w_avg``: what the fit starts from);

  the target surface is the procedural shape's closed mesh (``shape.mesh(resolution=128)``, snapped onto the exact
  zero set) or the real model's own triangles (every face, interior parts included);
* the sampling floor: the Chamfer-L1 between two independent ``--points`` samplings of the same target surface (the
  value a perfect reconstruction would get at this sample count);
* for real targets, the "grid oracle": the target's own solid SDF (the training target) extracted by marching tets
  on the generator's tet grid, compared like a reconstruction: the best a model with this grid and sign rule can do;
* sampling: over ``--seeds`` random seeds (0..N-1) at the model's default truncation psi and at psi 1.0 (and 0.7 when
  the default is 1.0): the share of watertight meshes (every edge shared by exactly two consistently oriented
  faces), the number of connected components (mean, median, share with one), empty meshes;
* timing of each part.

The JSON is rewritten after each part (``"complete": false`` until the end).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tow3d_warp.data import make_shape
from tow3d_warp.data import sweethome as sh
from tow3d_warp.fit import DEFAULT_LR, fit_latent, prepare_target, target_sdf_loss
from tow3d_warp.metrics import connected_components, sample_surface, surface_metrics, watertight
from tow3d_warp.models import CATEGORIES, load_default, load_model


def _progress(total: int, desc: str):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="job", file=sys.stderr, dynamic_ncols=True, mininterval=2.0)
    except ImportError:  # pragma: no cover
        class _Bar:
            def __init__(self):
                self.n = 0

            def update(self, k=1):
                self.n += k
                print(f"{desc}: {self.n}/{total}", file=sys.stderr, flush=True)

            def set_postfix_str(self, s):
                pass

            def close(self):
                pass

        return _Bar()


def _summary(values) -> dict:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return {"n": 0}
    return {"n": len(vals), "mean": statistics.fmean(vals), "median": statistics.median(vals),
            "std": statistics.pstdev(vals) if len(vals) > 1 else 0.0, "min": min(vals), "max": max(vals)}


def _round(obj, nd: int = 6):
    if isinstance(obj, float):
        return round(obj, nd)
    if isinstance(obj, dict):
        return {k: _round(v, nd) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round(v, nd) for v in obj]
    return obj


class Surface:
    """Surface samples (points, normals) of a target, plus a second independent sampling for the floor."""

    def __init__(self, verts, faces, n: int):
        self.area = float(_area(verts, faces))
        self.points, self.normals = sample_surface(verts, faces, n, seed=1)
        self._verts, self._faces, self._n = verts, faces, n

    def floor(self) -> float:
        p, nrm = sample_surface(self._verts, self._faces, self._n, seed=2)
        return surface_metrics(p, nrm, self.points, self.normals)["chamfer_l1"]


def _area(verts, faces) -> float:
    v = torch.as_tensor(verts, dtype=torch.float64)
    f = torch.as_tensor(faces, dtype=torch.int64)
    t = v[f]
    return float(torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).norm(dim=1).sum() / 2)


def target_surface(shape, n: int) -> Surface:
    if hasattr(shape, "params"):  # procedural: closed mesh of the analytic SDF, snapped to the zero set
        tm = shape.mesh(resolution=128)
        return Surface(torch.tensor(tm.vertices), torch.tensor(tm.faces), n)
    v, f, _ = shape.arrays()
    return Surface(torch.tensor(v, dtype=torch.float64), torch.tensor(f, dtype=torch.int64), n)


def compare(mesh, target: Surface, n: int) -> dict:
    """Metrics of a reconstructed mesh (GeneratedMesh or (verts, faces)) against a target surface."""
    verts, faces = (mesh.verts, mesh.faces) if hasattr(mesh, "verts") else mesh
    if faces.shape[0] == 0:
        return {"chamfer_l1": None, "normal_consistency": None, "empty": True}
    p, nrm = sample_surface(verts, faces, n, seed=0)
    m = surface_metrics(p, nrm, target.points, target.normals)
    return {**m, "watertight": watertight(verts, faces), "components": connected_components(verts, faces),
            "empty": False}


def grid_oracle(model, shape, target: Surface, n: int) -> dict:
    """The target's training SDF extracted on the generator's tet grid, measured like a reconstruction."""
    from tow3d_warp.ops import marching_tets

    gen = model.generator
    gen.ensure_tet_grid()
    with torch.no_grad():
        sdf, _ = shape.sdf_and_color(gen.tet_verts)
        mv, mf = marching_tets(gen.tet_verts, gen.tet_indices, sdf.reshape(-1))
    return compare((mv, mf), target, n)


def sampling_stats(model, psi: float, n_seeds: int, bar) -> dict:
    closed, comps, empty, t0 = 0, [], 0, time.perf_counter()
    for seed in range(n_seeds):
        mesh = model.mesh(seed, truncation_psi=psi)
        if mesh.faces.shape[0] == 0:
            empty += 1
        else:
            closed += int(watertight(mesh.verts, mesh.faces))
            comps.append(connected_components(mesh.verts, mesh.faces))
        bar.update(1)
    return {"psi": psi, "seeds": n_seeds, "watertight_share": closed / n_seeds, "empty": empty,
            "components_mean": statistics.fmean(comps) if comps else None,
            "components_median": statistics.median(comps) if comps else None,
            "single_component_share": sum(c == 1 for c in comps) / n_seeds,
            "components_max": max(comps) if comps else None,
            "seconds_per_mesh": (time.perf_counter() - t0) / n_seeds}


def _rel(path) -> str:
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except (ValueError, TypeError):
        return str(path)


def _cpu_name() -> str:
    from tow3d_warp.hardware import cpu_name

    return cpu_name()



def _pick(indices: list[int], k: int) -> list[int]:
    if k <= 0 or not indices:
        return []
    if k >= len(indices):
        return list(indices)
    return [indices[round(i * (len(indices) - 1) / (k - 1))] for i in range(k)] if k > 1 else [indices[0]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--category", required=True, choices=CATEGORIES)
    ap.add_argument("--model", default=None, help="a model file instead of the shipped default")
    ap.add_argument("--fit-steps", type=int, default=300, help="latent-fit steps per shape (default 300)")
    ap.add_argument("--mode", default="w+", choices=("w+", "w", "z"), help="latent-fit mode (default w+)")
    ap.add_argument("--lr", type=float, default=None, help="latent-fit learning rate (default: the mode's)")
    ap.add_argument("--n-train", type=int, default=8, help="training shapes to reconstruct (half real; default 8)")
    ap.add_argument("--n-heldout-procedural", type=int, default=10, help="held-out procedural seeds (default 10)")
    ap.add_argument("--heldout-seed0", type=int, default=1000, help="first held-out procedural seed (default 1000)")
    ap.add_argument("--max-heldout-real", type=int, default=None, help="at most this many held-out real meshes")
    ap.add_argument("--points", type=int, default=20000, help="surface samples per side (default 20000)")
    ap.add_argument("--seeds", type=int, default=100, help="random seeds for the sampling statistics (default 100)")
    ap.add_argument("--no-oracle", action="store_true", help="skip the grid oracle of the real targets")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--out", default=None, help="JSON file (default docs/model_card_<category>.json)")
    args = ap.parse_args(argv)
    if args.fit_steps < 0 or args.n_train < 0 or args.points < 100 or args.seeds < 1:
        ap.error("--fit-steps and --n-train must be >= 0, --points >= 100, --seeds >= 1")
    torch.set_num_threads(args.threads)
    out = Path(args.out) if args.out else ROOT / "docs" / f"model_card_{args.category}.json"
    t_start = time.perf_counter()

    model = load_model(args.model) if args.model else load_default(args.category)
    cat, cfg, md = model.category, model.config, model.metadata
    names = list(model.shape_names)
    proc_idx = [i for i, nm in enumerate(names) if nm.startswith(f"{cat}-seed")]
    real_idx = [i for i, nm in enumerate(names) if i not in set(proc_idx)]
    entries = {e.id: e for e in sh.catalog(category=cat)} if sh.is_available() else {}
    heldout = sorted(e for e in sh.HELDOUT_IDS if e in entries)
    if args.max_heldout_real is not None:
        heldout = heldout[:args.max_heldout_real]
    leaked = sorted(set(heldout) & set(names))
    n_params = sum(p.numel() for p in model.generator.parameters())
    card = {
        "complete": False,
        "category": cat,
        "model": {
            "path": _rel(model.path), "params": n_params, "config": dataclasses.asdict(cfg),
            "num_ws_geo": cfg.num_ws_geo, "num_ws_tex": cfg.num_ws_tex, "block_resolutions": list(cfg.block_resolutions),
            "channels_per_res": {str(k): v for k, v in cfg.channels_per_res.items()},
            "truncation_psi": model.truncation_psi,
            "training": {k: md.get(k) for k in ("steps", "wall_time_s", "it_per_s_last_session", "hardware", "torch",
                                                "created", "losses", "settings")},
        },
        "data": {
            "procedural": len(proc_idx), "procedural_seeds": [int(names[i].split("seed")[1]) for i in proc_idx],
            "real_train": len(real_idx), "real_train_ids": [names[i] for i in real_idx],
            "heldout_real": [{"id": h, "name": entries[h].name, "credit": entries[h].credit} for h in heldout],
            "heldout_leaked_into_training": leaked,
        },
        "settings": {"fit_steps": args.fit_steps, "mode": args.mode, "lr": args.lr or DEFAULT_LR[args.mode],
                     "points": args.points, "seeds": args.seeds, "threads": args.threads,
                     "heldout_procedural_seeds": list(range(args.heldout_seed0,
                                                            args.heldout_seed0 + args.n_heldout_procedural)),
                     "hardware": _cpu_name(), "torch": torch.__version__},
        "reconstruction": {},
        "sampling": {},
        "timing": {},
    }

    def save():
        card["timing"]["total_s"] = time.perf_counter() - t_start
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(_round(card), indent=1) + "\n")
        tmp.replace(out)

    # ---- reconstruction jobs
    k_real = min(len(real_idx), args.n_train // 2)
    k_proc = min(len(proc_idx), args.n_train - k_real)
    train_ids = _pick(proc_idx, k_proc) + _pick(real_idx, k_real)
    jobs = []  # (group, name, shape factory, training index or None)
    for i in train_ids:
        nm = names[i]
        shape = (lambda nm=nm: make_shape(cat, int(nm.split("seed")[1]))) if i in proc_idx else \
            (lambda nm=nm: sh.MeshShape(entries[nm]))
        jobs.append(("train", nm, shape, i))
    for h in heldout:
        jobs.append(("heldout_real", h, lambda h=h: sh.MeshShape(entries[h]), None))
    for s in range(args.heldout_seed0, args.heldout_seed0 + args.n_heldout_procedural):
        jobs.append(("heldout_procedural", f"{cat}-seed{s}", lambda s=s: make_shape(cat, s), None))
    missing = [nm for g, nm, _, i in jobs if i is not None and i in real_idx and nm not in entries]
    if missing:
        raise SystemExit(f"the sweethome catalog lacks training meshes {missing}: install sweethome3d-furniture")

    with torch.no_grad():  # the mean latent (w_avg in every row): where every fit starts
        mean_mesh = model.generator.mesh(
            model.generator.mapping_geo.w_avg.expand(1, cfg.num_ws_geo, -1).contiguous(),
            model.generator.mapping.w_avg.expand(1, cfg.num_ws_tex, -1).contiguous())
    rows = {g: [] for g in ("train", "heldout_real", "heldout_procedural")}
    t_rec = time.perf_counter()
    fit_times = []
    bar = _progress(len(jobs), f"{cat} reconstructions")
    for group, nm, factory, tidx in jobs:
        shape = factory()
        t0 = time.perf_counter()
        surf = target_surface(shape, args.points)
        row = {"name": nm, "kind": "procedural" if hasattr(shape, "params") else "real",
               "target_area": surf.area, "floor_chamfer_l1": surf.floor()}
        tgt = prepare_target(shape, seed=0)
        if tidx is not None:
            ws = model.training_ws(tidx)
            with torch.no_grad():
                row["trained_code"] = compare(model.generator.mesh(*ws), surf, args.points)
            row["trained_code"]["sdf_loss"] = target_sdf_loss(model, ws[0], tgt)
        else:
            row["mean_latent"] = compare(mean_mesh, surf, args.points)
        tf = time.perf_counter()
        res = fit_latent(model, tgt, steps=args.fit_steps, mode=args.mode, lr=args.lr, seed=0)
        fit_times.append(time.perf_counter() - tf)
        row["fit"] = compare(res.mesh(model), surf, args.points)
        row["fit"]["sdf_loss"] = target_sdf_loss(model, res.ws_geo, tgt)
        row["fit"]["fit_s"] = fit_times[-1]
        if row["kind"] == "real" and not args.no_oracle:
            row["grid_oracle"] = grid_oracle(model, shape, surf, args.points)
        row["seconds"] = time.perf_counter() - t0
        rows[group].append(row)
        bar.update(1)
        bar.set_postfix_str(f"{nm[:24]} cd {row['fit']['chamfer_l1'] or float('nan'):.4f}")
        card["reconstruction"] = _reconstruction_summary(rows)
        save()
    bar.close()
    card["timing"]["reconstruction_s"] = time.perf_counter() - t_rec
    card["timing"]["fit_s_mean"] = statistics.fmean(fit_times) if fit_times else None

    # ---- sampling statistics
    psis = [model.truncation_psi] + [p for p in (1.0, 0.7) if abs(p - model.truncation_psi) > 1e-9]
    if abs(model.truncation_psi - 1.0) > 1e-9:
        psis = psis[:2]
    t_samp = time.perf_counter()
    bar = _progress(len(psis) * args.seeds, f"{cat} sampling")
    for psi in psis:
        card["sampling"][f"psi={psi:g}"] = {**sampling_stats(model, psi, args.seeds, bar),
                                            "default": abs(psi - model.truncation_psi) < 1e-9}
        save()
    bar.close()
    card["timing"]["sampling_s"] = time.perf_counter() - t_samp
    card["complete"] = True
    save()
    print(f"{out}: {cat} card in {(time.perf_counter() - t_start) / 60:.1f} min", file=sys.stderr)
    _print_table(card)
    return 0


def _reconstruction_summary(rows: dict) -> dict:
    out = {}
    for group, rs in rows.items():
        if not rs:
            continue
        s = {"shapes": rs}
        for key in ("fit", "trained_code", "mean_latent", "grid_oracle"):
            have = [r[key] for r in rs if key in r]
            if not have:
                continue
            s[key] = {m: _summary([h.get(m) for h in have]) for m in ("chamfer_l1", "normal_consistency",
                                                                       "accuracy", "completeness", "hausdorff")}
            s[key]["empty"] = sum(bool(h.get("empty")) for h in have)
            s[key]["watertight_share"] = statistics.fmean([bool(h.get("watertight")) for h in have])
        s["floor_chamfer_l1"] = _summary([r["floor_chamfer_l1"] for r in rs])
        for kind in ("procedural", "real"):
            sub = [r for r in rs if r["kind"] == kind]
            if sub and len(sub) < len(rs):
                s[f"fit_{kind}"] = {m: _summary([r["fit"].get(m) for r in sub])
                                    for m in ("chamfer_l1", "normal_consistency")}
                if all("trained_code" in r for r in sub):
                    s[f"trained_code_{kind}"] = {m: _summary([r["trained_code"].get(m) for r in sub])
                                                 for m in ("chamfer_l1", "normal_consistency")}
        out[group] = s
    return out


def _print_table(card: dict) -> None:
    print(f"\n{card['category']}: Chamfer-L1 (mean, x1e-3) / normal consistency (mean)")
    for group, s in card["reconstruction"].items():
        for key in ("trained_code", "fit", "mean_latent", "grid_oracle"):
            if key in s:
                cd, nc = s[key]["chamfer_l1"], s[key]["normal_consistency"]
                if cd.get("n"):
                    print(f"  {group:20s} {key:13s} n={cd['n']:3d}  CD {1e3 * cd['mean']:7.2f}  NC {nc['mean']:.3f}")
        print(f"  {group:20s} {'floor':13s}        CD {1e3 * s['floor_chamfer_l1']['mean']:7.2f}")
    for k, v in card["sampling"].items():
        print(f"  sampling {k}: watertight {v['watertight_share']:.2f}, components mean {v['components_mean']}, "
              f"single {v['single_component_share']:.2f}, empty {v['empty']}")


if __name__ == "__main__":
    raise SystemExit(main())
