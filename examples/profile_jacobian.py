"""Time of the far-field metric's Jacobian (``EditSession.far_jacobian``) by batch size, against one generator
pass per column (batch 1) measured in the same run, and how far each batched J is from batch 1's.

    python examples/profile_jacobian.py --device cuda:0 [--category chair] [--batches 1,8,32,64] [--tf32]
        [--json out.json]

The drag is profile_edit.py's (the top vertex, 0.05 up); the metric's far field and rows are ToW3D's defaults with
``far_metric`` 0.1. Each batch size is timed ``--repeats`` times after one untimed J (allocation, compile).
Each J is also checked against autograd: J^T u for three random u against the vector-Jacobian products of the same
far-field SDF (TF32 off there too), as tests/test_edit.py does; the column prints the largest relative error.
``--tf32`` adds, on CUDA, J with TF32 convolutions left on (what far_jacobian switches off) for the first batch
size, to show why. ``--memory-fraction F`` caps this process's CUDA memory at F of the card's
(``torch.cuda.set_per_process_memory_fraction``), so that a large batch runs out of memory and far_jacobian's
fallback (the batch halved) is exercised; the peak-memory column shows each batch size's need.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch


def vjp_pairs(s, cfg, edit, n: int = 3) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(u, J^T u by autograd) for n random u: the far-field SDF restated from the hold's lattice and ramp."""
    lattice, s0, r = s._hold_setup(s._drag, cfg)
    w = r.sqrt()[:, None].expand(s0.shape).reshape(-1)
    start, stop = s._rows(cfg)
    ws = s._ws_geo
    param = ws[:, start:stop].clone().requires_grad_(True)
    with edit._ieee_float32():
        far = s.generator.sdf(torch.cat([ws[:, :start], param, ws[:, stop:]], 1), lattice).reshape(-1) * w
        gen = torch.Generator().manual_seed(1)
        out = []
        for _ in range(n):
            u = torch.randn(far.shape[0], generator=gen).to(far.device)
            (g,) = torch.autograd.grad(far, param, u, retain_graph=True)
            out.append((u.double().cpu(), g.reshape(-1).double().cpu()))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--category", default="chair", choices=("chair", "table", "car"))
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--batches", default="1,8,32,64", help="comma-separated batch sizes; the first is the reference")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--tf32", action="store_true", help="also J with TF32 left on (CUDA), for the first batch size")
    p.add_argument("--memory-fraction", type=float, default=None,
                   help="CUDA: cap this process's memory at this fraction of the card's (0 < F <= 1), to see the "
                        "out-of-memory fallback")
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    if args.memory_fraction is not None and not 0 < args.memory_fraction <= 1:
        p.error(f"--memory-fraction must lie in (0, 1], got {args.memory_fraction}")
    try:
        batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        p.error(f"--batches must be comma-separated integers, got {args.batches!r}")
    if not batches or min(batches) < 1 or len(set(batches)) < len(batches) or args.repeats < 1:
        p.error("--batches needs distinct positive sizes and --repeats a positive count")
    import contextlib

    import tow3d_warp.edit as edit
    from tow3d_warp.models import load_default

    def session(dev):
        s = edit.EditSession(load_default(args.category, dev), seed=args.seed)
        v = s.mesh.verts
        h = v[v[:, 1].argmax()]
        s.set_drag(h[None], (h + torch.tensor([0.0, 0.05, 0.0], device=h.device))[None])
        return s

    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    if args.memory_fraction is not None:
        if not cuda:
            p.error("--memory-fraction needs a CUDA --device")
        torch.cuda.set_per_process_memory_fraction(args.memory_fraction, dev)
    s = session(dev)
    cfg = edit.config_for_method("tow3d", far_metric=0.1)
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    vjps = vjp_pairs(s, cfg, edit)
    runs = [(str(b), b) for b in batches]
    if args.tf32 and cuda:
        runs.append((f"{batches[0]} tf32", batches[0]))
    res, ref = {}, None
    for name, b in runs:
        keep = edit._ieee_float32
        if name.endswith("tf32"):  # the engine's switch replaced by nothing: TF32 as torch leaves it
            torch.backends.cudnn.allow_tf32 = True
            edit._ieee_float32 = contextlib.nullcontext
        try:
            if cuda:
                sync()
                torch.cuda.reset_peak_memory_stats(dev)
            J = s.far_jacobian(cfg, batch=b)
            sync()
            peak = torch.cuda.max_memory_allocated(dev) / 2**20 if cuda else None
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                J = s.far_jacobian(cfg, batch=b)
            sync()
        finally:
            edit._ieee_float32 = keep
        dt = (time.perf_counter() - t0) / args.repeats
        J = J.double().cpu()
        if ref is None:
            ref = (dt, J)
        res[name] = {"batch": b, "seconds": dt, "ratio_to_first": dt / ref[0],
                     "relative_difference": float((J - ref[1]).norm() / ref[1].norm().clamp_min(1e-30)),
                     "peak_memory_mib": peak}
        res[name]["vjp_error"] = max(float((J.T @ u - g).norm() / g.norm()) for u, g in vjps)
    card = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or platform.machine()
    import warp as wp

    cap = f", memory capped at {args.memory_fraction} of the card" if args.memory_fraction is not None else ""
    print(f"# far_jacobian {tuple(ref[1].shape)}, {args.category} seed {args.seed}, device {dev} ({card}), "
          f"torch {torch.__version__}, warp {wp.config.version}, mean of {args.repeats}{cap}")
    print(f"{'batch':>8} {'seconds':>9} {'vs ' + str(batches[0]):>8} {'|J-J1|/|J1|':>12}"
          + f" {'vs autograd':>12} {'peak MiB':>9}")
    for name, r in res.items():
        mem = f"{r['peak_memory_mib']:>9.0f}" if r["peak_memory_mib"] is not None else f"{'-':>9}"
        print(f"{name:>8} {r['seconds']:>9.3f} {r['ratio_to_first']:>8.3f} {r['relative_difference']:>12.2e}"
              + f" {r['vjp_error']:>12.2e} {mem}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": str(dev), "card": card, "torch": torch.__version__, "warp": wp.config.version,
                       "shape": list(ref[1].shape), "memory_fraction": args.memory_fraction,
                       "command": " ".join(sys.argv), "batches": res}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
