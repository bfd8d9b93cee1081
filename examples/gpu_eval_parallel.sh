#!/usr/bin/env bash
# The benchmark on one GPU with one `tow3d eval` process per method, side by side. An edit iteration is bound by
# kernel-launch overhead on an H100 (docs/PERFORMANCE.md), so several processes share the card well. Staged as
# examples/gpu_eval.sh (../shared/gpu/prepare-warp.sh parts in .gpu/N plus the wheels in .gpu/wheels). Each
# method runs or resumes into /tmp/eval/${NAME}_<method> for at most $EVAL_SECONDS (a later call on the same warm
# machine, or one that carries reports/${NAME}_<method>, picks up where it stopped); all folders are packed into
# $OUT/eval_$NAME.tgz.partNN. Merge them with `tow3d eval --merge-from DIR ... --out reports/NAME --report-only`.
#   NAME=v2 METHODS=drag3d,structure-only,semantic-only,tow3d EVAL_SECONDS=540 bash examples/gpu_eval_parallel.sh
set -uo pipefail
name=${NAME:-v2}
source "$(dirname "$0")/gpu_setup.sh"
IFS=, read -r -a methods <<< "${METHODS:-drag3d,structure-only,semantic-only,tow3d}"
pids=()
for m in "${methods[@]}"; do
  work=/tmp/eval/${name}_$m
  mkdir -p "$work"
  if [ -f "reports/${name}_$m/results.json" ] && [ ! -f "$work/results.json" ]; then
    cp -r "reports/${name}_$m/." "$work/"  # a fresh machine: resume from the carried folder
  fi
  echo "$(date -u +%FT%TZ) start $m ${EVAL_ARGS:-}" >> "$work/calls.txt"
  timeout --signal=INT "${EVAL_SECONDS:-500}" python3 -m tow3d_warp.cli eval --suite default --methods "$m" \
    --split all --max-iters "${MAX_ITERS:-200}" --device cuda:0 --out "$work" --no-progress ${EVAL_ARGS:-} \
    > "$out/eval_log_$m.txt" 2>&1 &
  pids+=($!)
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"
  echo "$(date -u +%FT%TZ) exit $?" >> "/tmp/eval/${name}_${methods[$i]}/calls.txt"
done
for m in "${methods[@]}"; do
  echo "== $m"; grep -v Warning "$out/eval_log_$m.txt" | tail -n 6
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(len(d['entries']), 'entries')" \
    "/tmp/eval/${name}_$m/results.json" 2>/dev/null
done
tar -C /tmp/eval -czf "/tmp/eval_$name.tgz" $(for m in "${methods[@]}"; do echo "${name}_$m"; done)
split -b 15M -d "/tmp/eval_$name.tgz" "$out/eval_$name.tgz.part"
ls -la "$out"
