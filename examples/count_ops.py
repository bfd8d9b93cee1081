"""Count, per phase of an edit iteration, the torch (aten) ops, the Warp kernel launches and the host reads.

On a GPU an edit iteration of the default models is bound by launch overhead and host synchronisations, not by
arithmetic (docs/PERFORMANCE.md), so these counts predict where its time goes; they need no GPU. Run on the CPU:
an aten op or a Warp launch costs roughly 5-20 us of host time on a CUDA device, and each host read (``.item()``,
``bool(tensor)``, ``nonzero``, ``unique``) drains the GPU's queue. What CUDA graphs replay on a GPU
(``EditConfig.cuda_graphs``) still counts here, since the CPU runs every step eagerly.

    python examples/count_ops.py [--method tow3d|drag3d] [--category chair] [--seed 3] [--iters 4]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

HOST_READS = ("aten._local_scalar_dense", "aten.nonzero", "aten._unique2", "aten.unique_dim", "aten.equal",
              "aten.masked_select", "aten.unique_consecutive")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--method", default="tow3d", choices=["tow3d", "drag3d", "structure-only", "semantic-only"])
    p.add_argument("--category", default="chair")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--iters", type=int, default=4, help="iterations counted (after 2 uncounted ones)")
    p.add_argument("--top", type=int, default=6, help="most frequent ops listed per phase")
    args = p.parse_args(argv)

    import warp as wp

    from tow3d_warp import edit as E
    from tow3d_warp.models import load_default

    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    current = ["other"]

    @contextlib.contextmanager
    def phase(self, name):
        prev, current[0] = current[0], name
        try:
            yield
        finally:
            current[0] = prev

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, a=(), kw=None):
            c = counts[current[0]]
            name = str(func)
            c["aten"] += 1
            c[name] += 1
            if name.startswith(HOST_READS):
                c["host reads"] += 1
            return func(*a, **(kw or {}))

    launch = wp.launch

    def counted_launch(*a, **kw):
        counts[current[0]]["warp"] += 1
        return launch(*a, **kw)

    E.EditSession._phase = phase  # the engine's phase markers, here to attribute counts instead of timing
    wp.launch = counted_launch  # the kernels modules call wp.launch through the warp module: this catches them
    model = load_default(args.category)
    s = E.EditSession(model, seed=args.seed)
    v = s.mesh.verts
    h = v[v[:, 1].argmax()]
    s.set_drag(h[None], (h + torch.tensor([0.0, 0.2, 0.0]).clamp(max=0.49 - h[1]))[None])  # as profile_edit.py
    mode = None
    # stop_distance 0: the drag never finishes, so the hold's retry is off (it would add a second attempt)
    cfg = E.config_for_method(args.method, max_iters=args.iters + 2, stop_distance=0.0, hold_retry=False)
    for k, _ in enumerate(s.run(cfg)):
        if k == 2:
            mode = Count()
            mode.__enter__()
    mode.__exit__(None, None, None)
    n = args.iters
    print(f"# {args.method}, {args.category} seed {args.seed}: per iteration, mean of {n} (torch {torch.__version__}, "
          f"warp {wp.__version__}, CPU)")
    print(f"{'phase':10s} {'aten':>6s} {'warp':>5s} {'reads':>6s}  most frequent ops")
    total = collections.Counter()
    for ph in sorted(counts, key=lambda k: -counts[k]["aten"]):
        c = counts[ph]
        total.update({k: c[k] for k in ("aten", "warp", "host reads")})
        top = ", ".join(f"{k.replace('aten.', '').replace('.default', '')} {v / n:.0f}" for k, v in c.most_common()
                        if k not in ("aten", "warp", "host reads"))
        print(f"{ph:10s} {c['aten'] / n:6.0f} {c['warp'] / n:5.0f} {c['host reads'] / n:6.1f}  "
              f"{', '.join(top.split(', ')[:args.top])}")
    print(f"{'total':10s} {total['aten'] / n:6.0f} {total['warp'] / n:5.0f} {total['host reads'] / n:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
