#!/usr/bin/env bash
# Last step of a GPU profiling run, on a machine staged with ../shared/gpu/prepare-warp.sh (see docs/PERFORMANCE.md):
# assembles Warp into /tmp/site, runs the device-generic tests on cuda:0 and the kernel profiler, and writes
# everything under $OUT (or ./gpu_out).
set -uo pipefail
out=${OUT:-gpu_out}
mkdir -p "$out"
last=$(ls -d .gpu/[0-9]* | sort -V | tail -n 1)
bash "$last/install-warp.sh" || exit 1
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > "$out/gpu.csv" 2>&1
python3 -c "import torch, warp; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'warp', warp.__version__)" \
  | tee "$out/versions.txt"
# the device-generic tests, on cuda:0 only (the CPU ran in CI)
python3 -m pytest -q -p no:cacheprovider tests/test_triplane.py tests/test_raster.py tests/test_arap.py \
  tests/test_dmtet.py -k "cuda" 2>&1 | tail -n 40 | tee "$out/pytest_cuda.txt"
python3 -m tow3d_warp.cli profile --device cuda:0 --preset "${PRESET:-full}" --json "$out/profile_cuda.json" \
  2>&1 | tee "$out/profile_cuda.txt"
