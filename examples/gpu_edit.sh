#!/usr/bin/env bash
# Last step of a GPU edit-profiling run on a machine staged with ../shared/gpu/prepare-warp.sh (plus the
# EfficientNet-Lite0 wheels in .gpu/wheels; see docs/PERFORMANCE.md): assembles Warp into /tmp/site, then times
# one edit iteration per phase (examples/profile_edit.py) for Drag3D and ToW3D; everything goes under $OUT.
set -uo pipefail
out=${OUT:-gpu_out}
mkdir -p "$out"
last=$(ls -d .gpu/[0-9]* | sort -V | tail -n 1)
bash "$last/install-warp.sh" || exit 1
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > "$out/gpu.csv" 2>&1
python3 -c "import torch, warp; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'warp', warp.__version__)" \
  | tee "$out/versions.txt"
for cat in ${CATEGORIES:-chair car}; do
  python3 examples/profile_edit.py --device cuda:0 --category "$cat" --iters "${ITERS:-20}" --warmup 5 \
    --json "$out/profile_edit_${cat}_cuda.json" 2>&1 | grep -v Warning | tee "$out/profile_edit_${cat}_cuda.txt"
done
