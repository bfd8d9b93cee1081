#!/usr/bin/env bash
# On a GPU machine staged as examples/gpu_setup.sh says: the CUDA-graph tests (tests/test_graphs.py and the CUDA
# tests of tests/test_edit.py), then the edit-iteration profile with the loop's graphs on (the default) and
# off (cuda_graphs=0, the eager baseline measured in the same call). Everything under $OUT. Limits (seconds):
# PYTEST_SECONDS, PROFILE_SECONDS per step; ITERS, WARMUP for the profile; PROFILE=0 runs the tests only.
set -uo pipefail
source "$(dirname "$0")/gpu_setup.sh"
commit=$(cat .git_commit 2>/dev/null || git rev-parse --short HEAD 2>/dev/null || echo unknown)
echo "engine commit $commit" | tee "$out/commit.txt"
timeout "${PYTEST_SECONDS:-240}" python3 -m pytest -q -p no:cacheprovider tests/test_graphs.py > "$out/pytest_graphs.txt" 2>&1
tail -n 15 "$out/pytest_graphs.txt"
timeout "${PYTEST_SECONDS:-240}" python3 -m pytest -q -p no:cacheprovider tests/test_edit.py -k "on_cuda" > "$out/pytest_edit_cuda.txt" 2>&1
tail -n 15 "$out/pytest_edit_cuda.txt"
[ "${PROFILE:-1}" = 0 ] && exit 0
for g in 1 0; do
  timeout "${PROFILE_SECONDS:-200}" python3 examples/profile_edit.py --device cuda:0 --category "${CATEGORY:-chair}" --iters "${ITERS:-15}" \
    --warmup "${WARMUP:-5}" --set cuda_graphs=$g --json "$out/edit_graphs$g.json" 2>&1 | grep -v Warning | tee "$out/edit_graphs$g.txt"
done
