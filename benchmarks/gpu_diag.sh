#!/bin/bash
# CUDA occupancy diagnostics: per-case samples/s and a hash of the packed result, to compare
# with the same cases on the CPU (benchmarks/gpu_diag.py).   bash benchmarks/gpu_diag.sh
export PYTHONPATH=/tmp/site:$PWD FACTORY_ASSET_CACHE=/tmp/assets PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader; git log -1 --format=%H
echo "| robot | case | samples | steps | links | faces | closed | samples/s | on | sha1 |"
# CPU (2-core machine, commit 40816b0) gave sha1 5bcbd218bd78, 136904ad81e2, 838efc3c3b6f, a98a015797dd
# (ur5 was 0bd4da09fb81 before the inside-sign fix)
# base = the default layout (sparse); compact = the two-pass layout, to be timed against it
for c in "sawyer base 256" "sawyer center 256" "ur5 base 64" "kuka80 base 8" "sawyer sparse 4096" "sawyer compact 4096" \
         "kuka80 sparse 512" "kuka80 compact 512" "sawyer bd64 4096" "sawyer bd128 4096"; do
  timeout 120 python benchmarks/gpu_diag.py $c > "$OUT/diag_${c// /_}.txt" 2>&1
  grep "^|" "$OUT/diag_${c// /_}.txt" || echo "| $c | failed: $(grep -v release_now "$OUT/diag_${c// /_}.txt" | tail -1) |"
done
# where the time goes: Warp's CUDA activity timings of one 4096-sample sawyer batch
timeout 120 python benchmarks/gpu_diag.py sawyer profile 4096 2>&1 | grep -v release_now | tail -25 > "$OUT/profile_sawyer.txt"
