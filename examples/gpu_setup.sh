# Sourced by the examples/gpu_*.sh scripts on the GPU machine (staged with ../shared/gpu/prepare-warp.sh parts in
# .gpu/N, and optionally wheels in .gpu/wheels; see docs/PERFORMANCE.md): assembles Warp into /tmp/site, puts it
# and the repo on PYTHONPATH, and records the card and the versions under $out ($OUT or ./gpu_out).
out=${OUT:-gpu_out}
mkdir -p "$out"
last=$(ls -d .gpu/[0-9]* | sort -V | tail -n 1)
# once per machine: a second script started beside a first one (e.g. the tests beside an evaluation) reuses it
if [ ! -f /tmp/site/.tow3d_installed ]; then
  bash "$last/install-warp.sh" > "$out/install.txt" 2>&1 || { cat "$out/install.txt"; exit 1; }
  touch /tmp/site/.tow3d_installed
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > "$out/gpu.csv" 2>&1
python3 -c "import torch, warp; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'warp', warp.__version__)" \
  > "$out/versions.txt" 2>&1
cat "$out/gpu.csv" "$out/versions.txt"
