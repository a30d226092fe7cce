#!/bin/bash
# CUDA occupancy diagnostics: per-case samples/s and a hash of the packed result, to compare
# with the same cases on the CPU (benchmarks/gpu_diag.py).   bash benchmarks/gpu_diag.sh
export PYTHONPATH=/tmp/site:$PWD FACTORY_ASSET_CACHE=/tmp/assets PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader; git log -1 --format=%H
echo "| robot | case | samples | steps | links | faces | closed | samples/s | on | sha1 |"
# the CPU hashes to compare with: docs/benchmarks.md (the same cases with DEVICE cpu)
# base = the default layout (sparse); dense = the one-thread-per-voxel reference layout
for c in "sawyer base 256" "sawyer center 256" "ur5 base 64" "kuka80 base 8" "sawyer sparse 4096" "sawyer dense 256" \
         "kuka80 sparse 512" "sawyer bd64 4096" "sawyer bd128 4096"; do
  timeout 120 python benchmarks/gpu_diag.py $c > "$OUT/diag_${c// /_}.txt" 2>&1
  grep "^|" "$OUT/diag_${c// /_}.txt" || echo "| $c | failed: $(grep -v release_now "$OUT/diag_${c// /_}.txt" | tail -1) |"
done
# where the time goes: Warp's CUDA activity timings of one 4096-sample sawyer batch
timeout 120 python benchmarks/gpu_diag.py sawyer profile 4096 2>&1 | grep -v release_now | tail -25 > "$OUT/profile_sawyer.txt"
