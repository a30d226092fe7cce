#!/bin/bash
# One GPU session's measurements (run on the lent machine after .gpu setup; see docs/benchmarks.md).
#   bash benchmarks/gpu_session.sh A|B   -> logs under $OUT
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD FACTORY_ASSET_CACHE=/tmp/assets PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee -a "$OUT/card.txt"
git log -1 --format=%H 2>/dev/null | tee -a "$OUT/card.txt"
case "${1:-A}" in
A)
  python -m pytest -q -p no:cacheprovider tests/test_kernels.py 2>&1 | tail -8 | tee "$OUT/pytest_cuda.txt"
  python -m factory bench --robot sawyer --robot kuka80 --robot ur5 --device cuda:0 --device cpu --naive 0 \
      2>&1 | tee "$OUT/bench.txt"
  rm -rf /tmp/sawyer.zarr
  /usr/bin/time -v python -m factory build --robot sawyer --samples 100000 --device cuda --out /tmp/sawyer.zarr --no-progress \
      2>&1 | grep -E "sawyer|progress|generation|space|split|Elapsed|Maximum resident|factory" | tee "$OUT/build_sawyer.txt"
  python -m factory verify /tmp/sawyer.zarr --recompute 16 --device cpu 2>&1 | tail -2 | tee -a "$OUT/build_sawyer.txt"
  ;;
B)
  python -m factory.bench --dt-study --device cuda --samples 128 2>&1 | grep "|" | tee "$OUT/dt_study.txt"
  for r in kuka10 kuka15 kuka20 kuka25 kuka30 baxter sawyer ur3 ur5 ur10 mico planar pr cl; do
    python -m factory build --robot $r --samples 10000 --device cuda --out /tmp/su_$r.zarr --no-progress 2>&1 \
      | grep -E "space usage|generation" | sed "s/^/$r /" | tee -a "$OUT/space_usage.txt"
  done
  python -m factory build --robot kuka80 --samples 2000 --shard-size 500 --device cuda --out /tmp/su_kuka80.zarr --no-progress 2>&1 \
      | grep -E "space usage|generation" | sed "s/^/kuka80 /" | tee -a "$OUT/space_usage.txt"
  ;;
esac
