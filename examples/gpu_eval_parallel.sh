#!/usr/bin/env bash
# The benchmark on one GPU with one `tow3d eval` process per method, side by side. An edit iteration is bound by
# kernel-launch overhead on an H100 (docs/PERFORMANCE.md), so several processes share the card well. Staged as
# examples/gpu_eval.sh (../shared/gpu/prepare-warp.sh parts in .gpu/N plus the wheels in .gpu/wheels). Each
# method runs or resumes into /tmp/eval/${NAME}_<method> for at most $EVAL_SECONDS (a later call on the same warm
# machine, or one that carries reports/${NAME}_<method>, picks up where it stopped); all folders are packed into
# $OUT/eval_$NAME.tgz.partNN, with each process's log as eval_log.txt in its folder (a run brings back at most 8
# files), and any folders of /tmp/eval named in EXTRA_FOLDERS (e.g. CUDA test logs). Merge them with
# `tow3d eval --merge-from DIR ... --out reports/NAME --report-only`.
#   NAME=v2 METHODS=drag3d,structure-only,semantic-only,tow3d EVAL_SECONDS=540 bash examples/gpu_eval_parallel.sh
# JOBS splits the work by task instead: ';'-separated METHOD@TASKS (TASKS as `tow3d eval --tasks`, fnmatch patterns),
# one process each, into /tmp/eval/${NAME}_<method>_<job number>, e.g.
#   NAME=v3 JOBS='structure-only@car-t*;semantic-only@car-t*;semantic-only@table-g*' bash examples/gpu_eval_parallel.sh
# A job may add its own eval arguments after a second '@' (after EVAL_ARGS), for an A/B in one call:
#   NAME=ab JOBS='tow3d@chair-*@--set search_radius=0.05;tow3d@chair-*' bash examples/gpu_eval_parallel.sh
set -uo pipefail
name=${NAME:-v2}
source "$(dirname "$0")/gpu_setup.sh"
methods=() folders=() tasks=() extra=()
if [ -n "${JOBS:-}" ]; then
  IFS=';' read -r -a jobs <<< "$JOBS"
  for i in "${!jobs[@]}"; do
    job=${jobs[$i]} rest=${jobs[$i]#*@}
    methods+=("${job%%@*}"); tasks+=("${rest%%@*}"); folders+=("${name}_${job%%@*}_$i")
    if [ "$rest" != "${rest#*@}" ]; then extra+=("${rest#*@}"); else extra+=(""); fi
  done
else
  IFS=, read -r -a methods <<< "${METHODS:-drag3d,structure-only,semantic-only,tow3d}"
  for m in "${methods[@]}"; do tasks+=(""); extra+=(""); folders+=("${name}_$m"); done
fi
pids=()
for i in "${!methods[@]}"; do
  m=${methods[$i]} f=${folders[$i]}
  work=/tmp/eval/$f
  mkdir -p "$work"
  if [ -f "reports/$f/results.json" ] && [ ! -f "$work/results.json" ]; then
    cp -r "reports/$f/." "$work/"  # a fresh machine: resume from the carried folder
  fi
  sel=()
  [ -n "${tasks[$i]}" ] && sel=(--tasks "${tasks[$i]}")
  echo "$(date -u +%FT%TZ) start $m ${sel[*]} ${EVAL_ARGS:-} ${extra[$i]}" >> "$work/calls.txt"
  # shellcheck disable=SC2086  # EVAL_ARGS and a job's own arguments are word lists
  timeout --signal=INT "${EVAL_SECONDS:-500}" python3 -m tow3d_warp.cli eval --suite default --methods "$m" \
    --split all --max-iters "${MAX_ITERS:-200}" --device cuda:0 --out "$work" --no-progress "${sel[@]}" ${EVAL_ARGS:-} \
    ${extra[$i]} > "$work/eval_log.txt" 2>&1 &
  pids+=($!)
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"
  echo "$(date -u +%FT%TZ) exit $?" >> "/tmp/eval/${folders[$i]}/calls.txt"
done
for f in "${folders[@]}"; do
  echo "== $f"; grep -v Warning "/tmp/eval/$f/eval_log.txt" | tail -n 6
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(len(d['entries']), 'entries')" \
    "/tmp/eval/$f/results.json" 2>/dev/null
done
# shellcheck disable=SC2086  # EXTRA_FOLDERS is a word list
tar -C /tmp/eval --exclude='*/latents' --exclude='*/report_figures' -czf "/tmp/eval_$name.tgz" "${folders[@]}" \
  ${EXTRA_FOLDERS:-}
split -b 15M -d "/tmp/eval_$name.tgz" "$out/eval_$name.tgz.part"
ls -la "$out"
