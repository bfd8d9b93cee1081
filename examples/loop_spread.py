"""How far repeated runs of the same short ToW3D edit drift apart: each iteration's losses and handles over
``--runs`` runs with the loop's CUDA graphs off and ``--runs`` with them on, printed side by side, with the spread
(max - min) within each group and between the groups' means. tests/test_edit.py's whole-loop graphs test compares
one graphed run with one eager run; this measures what tolerance that comparison needs.

    python examples/loop_spread.py --device cuda:0 [--runs 2] [--iters 4] [--no-tf32] [--set KEY=VALUE]
        [--json out.json]

``--no-tf32`` turns TF32 off in cuDNN's convolutions for every run (torch leaves it on), to see how much of the
spread is TF32's. ``--set`` overrides EditConfig fields as ``tow3d edit --set`` does, e.g. ``--set far_metric=0.1``
for the metric's optimiser (ScalarAdam), which steps along the gradient instead of lr sign(g).

The edit is the test's: the chair of seed 3, its top vertex dragged 0.05 up, ``hold_retry`` off.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

KEYS = ("motion", "structure", "semantic", "hold", "total")


def one(model, graphs: bool, iters: int, overrides: dict) -> list[dict]:
    from tow3d_warp.edit import EditSession, config_for_method

    s = EditSession(model, seed=3)
    v = s.mesh.verts
    h = v[v[:, 1].argmax()]
    s.set_drag(h[None], (h + torch.tensor([0.0, 0.05, 0.0], device=h.device))[None])
    cfg = config_for_method("tow3d", **{"max_iters": iters, "cuda_graphs": graphs, "hold_retry": False, **overrides})
    return [{"iteration": st.iteration, "losses": {k: float(st.losses.get(k, float("nan"))) for k in KEYS},
             "handles": st.handles.detach().cpu().reshape(-1).tolist()} for st in s.run(cfg, meshes=False)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--iters", type=int, default=4)
    p.add_argument("--no-tf32", action="store_true", help="full float32 convolutions in every run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="EditConfig override for every run (not max_iters, cuda_graphs), e.g. --set far_metric=0.1")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from tow3d_warp.edit import EditError, parse_overrides

    try:
        overrides = parse_overrides(args.set, exclude=("keep", "structure", "semantic", "max_iters", "cuda_graphs"))
    except EditError as e:
        p.error(str(e))
    if args.no_tf32:
        torch.backends.cudnn.allow_tf32 = False
    if args.runs < 1 or args.iters < 1:
        p.error("--runs and --iters must be positive")
    from tow3d_warp.models import load_default

    model = load_default("chair", torch.device(args.device))
    groups = {g: [one(model, g, args.iters, overrides) for _ in range(args.runs)] for g in (False, True)}
    print(f"# {args.runs} eager and {args.runs} graphed runs of a {args.iters}-iteration ToW3D edit, TF32 "
          f"{'off' if args.no_tf32 else 'as torch leaves it'}, overrides {overrides or 'none'}, on {args.device}"
          + (f" ({torch.cuda.get_device_name(args.device)})" if torch.device(args.device).type == "cuda" else ""))
    n = min(len(r) for g in groups.values() for r in g)  # a run that reached its targets stopped early
    for i in range(n):
        print(f"iteration {i}")
        for k in KEYS:
            e = [r[i]["losses"][k] for r in groups[False]]
            g = [r[i]["losses"][k] for r in groups[True]]
            between = abs(sum(g) / len(g) - sum(e) / len(e))
            print(f"  {k:<10} eager {' '.join(f'{x:.5f}' for x in e)}  graphed {' '.join(f'{x:.5f}' for x in g)}  "
                  f"spread eager {max(e) - min(e):.5f} graphed {max(g) - min(g):.5f} between {between:.5f}")
        hs = [torch.tensor(r[i]["handles"]) for gr in groups.values() for r in gr]
        print(f"  handles    largest difference from the first eager run "
              f"{max(float((x - hs[0]).abs().max()) for x in hs):.5f}")
    if args.json:
        with open(args.json, "w") as f:
            over = {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
            json.dump({"device": args.device, "overrides": over, "command": " ".join(sys.argv),
                       "eager": groups[False], "graphed": groups[True]}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
