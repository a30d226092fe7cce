#!/bin/bash
# samples/s of `factory build --workers 2` for every preset on this (CPU) machine.
#   bash benchmarks/cpu_presets.sh [SAMPLES]
set -uo pipefail
n=${1:-40}
echo "| robot | samples | wall s | samples/s (2 workers, end to end) | space usage % (these samples) |"
echo "|---|---:|---:|---:|---:|"
for r in kuka10 kuka15 kuka20 kuka25 kuka30 kuka80 baxter sawyer ur3 ur5 ur10 mico planar pr cl; do
  m=$n; [ "$r" = kuka80 ] && m=$((n / 5))
  out=$(mktemp -d)/$r.zarr
  t0=$(date +%s.%N)
  factory build --robot $r --samples $m --shard-size $((m / 4)) --chunk-size 1 --device cpu --workers 2 --out $out --no-progress > $out.info 2>/dev/null
  t1=$(date +%s.%N)
  usage=$(grep -o "space usage: [0-9.]*" $out.info | awk '{print $3}')
  awk -v r=$r -v m=$m -v a=$t0 -v b=$t1 -v u=$usage 'BEGIN{printf "| %s | %d | %.1f | %.2f | %s |\n", r, m, b-a, m/(b-a), u}'
  rm -rf $(dirname $out)
done
