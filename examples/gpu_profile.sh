#!/usr/bin/env bash
# Last step of a GPU profiling run, on a machine staged with ../shared/gpu/prepare-warp.sh (see docs/PERFORMANCE.md):
# assembles Warp into /tmp/site, runs the device-generic tests on cuda:0 and the kernel profiler, and writes
# everything under $OUT (or ./gpu_out).
set -uo pipefail
source "$(dirname "$0")/gpu_setup.sh"
# the device-generic tests, on cuda:0 only (the CPU ran in CI)
python3 -m pytest -q -p no:cacheprovider tests/test_triplane.py tests/test_raster.py tests/test_arap.py \
  tests/test_dmtet.py -k "cuda" 2>&1 | tail -n 40 | tee "$out/pytest_cuda.txt"
python3 -m tow3d_warp.cli profile --device cuda:0 --preset "${PRESET:-full}" --json "$out/profile_cuda.json" \
  2>&1 | tee "$out/profile_cuda.txt"
