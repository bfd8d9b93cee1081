#!/usr/bin/env bash
# Last step of a GPU edit-profiling run on a machine staged with ../shared/gpu/prepare-warp.sh (plus the
# EfficientNet-Lite0 wheels in .gpu/wheels; see docs/PERFORMANCE.md): assembles Warp into /tmp/site, then times
# one edit iteration per phase (examples/profile_edit.py) for Drag3D and ToW3D; everything goes under $OUT.
set -uo pipefail
source "$(dirname "$0")/gpu_setup.sh"
for cat in ${CATEGORIES:-chair car}; do
  python3 examples/profile_edit.py --device cuda:0 --category "$cat" --iters "${ITERS:-20}" --warmup 5 \
    --json "$out/profile_edit_${cat}_cuda.json" 2>&1 | grep -v Warning | tee "$out/profile_edit_${cat}_cuda.txt"
done
