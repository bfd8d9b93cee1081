#!/usr/bin/env bash
# Last step of a GPU evaluation run on a machine staged like examples/gpu_edit.sh (../shared/gpu/prepare-warp.sh
# parts in .gpu/N plus the EfficientNet-Lite0 wheels in .gpu/wheels): assembles Warp into /tmp/site, then runs or
# resumes `tow3d eval` into /tmp/eval/$NAME for at most $EVAL_SECONDS (the runner saves after every finished edit,
# so a later call on the same warm machine, or with reports/$NAME carried, picks up where this one stopped), and
# packs the folder into $OUT/eval_$NAME.tgz.partNN (15 MB parts; `cat parts | tar -xz` unpacks it).
#   NAME=gpu_full METHODS=drag3d,tow3d EVAL_SECONDS=500 bash examples/gpu_eval.sh
set -uo pipefail
name=${NAME:-gpu_full}
work=/tmp/eval/$name
source "$(dirname "$0")/gpu_setup.sh"
mkdir -p "$work"
if [ -f "reports/$name/results.json" ] && [ ! -f "$work/results.json" ]; then
  cp -r "reports/$name/." "$work/"  # a fresh machine: resume from the carried folder
fi
if [ -n "${SMOKE:-}" ]; then  # a 3-iteration edit of one task first: a GPU-only failure costs seconds, not a call
  python3 -m tow3d_warp.cli eval --suite default --methods drag3d,tow3d --categories chair --limit 1 \
    --max-iters 3 --device cuda:0 --out /tmp/eval/smoke --no-progress --fd-samples 4 > "$out/smoke.txt" 2>&1 \
    || { tail -n 60 "$out/smoke.txt"; exit 1; }
fi
if [ -n "${PROFILE:-}" ]; then  # the edit iteration's phases first (examples/profile_edit.py), as gpu_edit.sh does
  python3 examples/profile_edit.py --device cuda:0 --category chair --iters 15 --warmup 5 \
    --json "$out/profile_edit_chair_cuda.json" > "$out/profile_edit_chair_cuda.txt" 2>&1
  grep -v Warning "$out/profile_edit_chair_cuda.txt" | tail -n 16
fi
echo "$(date -u +%FT%TZ) start ${METHODS:-drag3d,tow3d} ${EVAL_ARGS:-}" >> "$work/calls.txt"
timeout --signal=INT "${EVAL_SECONDS:-500}" python3 -m tow3d_warp.cli eval --suite default \
  --methods "${METHODS:-drag3d,tow3d}" --split all --max-iters "${MAX_ITERS:-200}" --device cuda:0 --out "$work" \
  --no-progress ${EVAL_ARGS:-} > "$out/eval_log.txt" 2>&1
rc=$?
echo "$(date -u +%FT%TZ) exit $rc" >> "$work/calls.txt"
tail -n 40 "$out/eval_log.txt"
python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(len(d['entries']), 'entries')" "$work/results.json"
tar -C /tmp/eval -czf "/tmp/eval_$name.tgz" "$name"
split -b 15M -d "/tmp/eval_$name.tgz" "$out/eval_$name.tgz.part"
ls -la "$out"
