"""Kernel-level profiler: each Warp op (tri-plane sampling, rasterizer, ARAP, DMTet) forward and forward+backward
against its pure-torch reference, over a sweep of sizes. Also reachable as `tow3d profile`.

    python examples/profile_kernels.py --device cpu --json usd_out/profile_cpu.json
    python examples/profile_kernels.py --device cuda:0 --preset full
"""

import sys

from tow3d_warp.profile import main

if __name__ == "__main__":
    sys.exit(main())
