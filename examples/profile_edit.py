"""Time per phase of one edit iteration, Drag3D baseline vs ToW3D, on a shipped default model.

    python examples/profile_edit.py --device cpu [--category chair] [--iters 5] [--json out.json]

Phases: planes (tri-plane synthesis), mesh (grid SDF + marching tets + vertex colours), tracking (handle point
tracking), motion (motion-supervision and keep-region forward), structure (ARAP structure tracking and L_geo
forward), render (the semantic views, Warp rasterizer), encoder (image encoder forward), backward, optimiser.
Each phase is synchronised on CUDA; "other" is the rest of the iteration (bookkeeping, state copies); "total"
is the iteration with those synchronisations, "unsynced" the same number of further iterations without them (on a
GPU the time a user sees: launches overlap the GPU's work).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch

PHASES = ("planes", "mesh", "tracking", "motion", "structure", "render", "encoder", "backward", "optimiser")


def profile(method: str, model, iters: int, warmup: int, seed: int, **overrides) -> dict:
    from tow3d_warp.edit import EditSession, config_for_method

    session = EditSession(model, seed=seed)
    v = session.mesh.verts
    h = v[v[:, 1].argmax()]
    t = h + torch.tensor([0.0, 0.2, 0.0], device=h.device).clamp(max=0.49 - h[1])  # far: never reached
    session.set_drag(h[None], t[None])
    cfg = config_for_method(method, max_iters=warmup + 2 * iters, stop_distance=0.0, **overrides)
    run = session.run(cfg)
    next(run)  # iteration 0 (references, compile)
    for _ in range(warmup):
        next(run)
    session.timings = {}
    sync = torch.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    sync()
    t0 = time.perf_counter()
    n = 0
    for _ in range(iters):
        next(run)
        n += 1
    sync()
    total = (time.perf_counter() - t0) / n
    per = {k: session.timings.get(k, 0.0) / n for k in PHASES}
    per["other"] = max(0.0, total - sum(per.values()))
    per["total"] = total
    # the same number of iterations again without the per-phase synchronisation (the time a user sees)
    session.timings = None
    sync()
    t0 = time.perf_counter()
    for _ in range(iters):
        next(run)
    sync()
    per["unsynced"] = (time.perf_counter() - t0) / iters
    return per


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--category", default="chair", choices=("chair", "table", "car"))
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None, help="also write the numbers here")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="EditConfig override for both methods, e.g. --set view_resolution=96 --set cuda_graphs=0")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from tow3d_warp.models import load_default

    from tow3d_warp.edit import EditError, parse_overrides

    try:
        overrides = parse_overrides(args.set)
    except EditError as exc:
        p.error(str(exc))
    dev = torch.device(args.device)
    model = load_default(args.category, dev)
    res = {m: profile(m, model, args.iters, args.warmup, args.seed, **overrides) for m in ("drag3d", "tow3d")}
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or platform.machine()
    import warp as wp

    print(f"# edit iteration phases, {args.category} seed {args.seed}, device {dev} ({card}), "
          f"torch {torch.__version__}, warp {wp.config.version}, {torch.get_num_threads()} torch threads, "
          f"{args.iters} iterations after {args.warmup} warm-up")
    print(f"{'phase':<10} {'drag3d ms':>10} {'tow3d ms':>10}")
    for k in PHASES + ("other", "total", "unsynced"):
        print(f"{k:<10} {res['drag3d'][k] * 1e3:>10.1f} {res['tow3d'][k] * 1e3:>10.1f}")
    print(f"tow3d / drag3d per iteration: {res['tow3d']['total'] / res['drag3d']['total']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": str(dev), "card": card, "torch": torch.__version__, "warp": wp.config.version,
                       "category": args.category, "seed": args.seed, "iters": args.iters,
                       "command": " ".join(sys.argv), "phases_s": res}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
