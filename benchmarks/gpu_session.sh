#!/bin/bash
# One GPU session's measurements (run on the lent machine after .gpu setup; see docs/benchmarks.md).
#   bash benchmarks/gpu_session.sh A|A2|Q0|Q2|Q3|F|G|P|T|B|C   -> logs under $OUT
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD FACTORY_ASSET_CACHE=/tmp/assets PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee -a "$OUT/card.txt"
git log -1 --format=%H 2>/dev/null | tee -a "$OUT/card.txt"
# gpu_diag.py cases, each under a time limit (s): diag LIMIT "robot case samples" ...
diag() {
  local limit=$1; shift
  for c in "$@"; do
    timeout "$limit" python benchmarks/gpu_diag.py $c 2>&1 | grep "^|" || echo "| $c | failed |"
  done | tee -a "$OUT/diag.txt"
}

# issue 5's run: the paper network on the 100k sawyer store, resumable (T, BG and H add --max-minutes)
TRAIN="python -m factory train /tmp/sawyer.zarr --out /tmp/run-sawyer --device ${DEVICE:-cuda} --resume --save-every 10 --no-progress"

# the CUDA cases of the test suite (they skip without a GPU)
cuda_tests() {
  python -m pytest -q -p no:cacheprovider -rs -k cuda tests/ 2>&1 | tail -8 | tee "$OUT/pytest_cuda.txt"
}

# the 100k sawyer build (issue 4), its wall time, info and verification: build_sawyer_100k BUILD_S VERIFY_S (0: none)
build_sawyer_100k() {
  rm -rf /tmp/sawyer.zarr
  local t0 t1
  t0=$(date +%s.%N)
  timeout "$1" python -m factory build --robot sawyer --samples 100000 --device cuda --out /tmp/sawyer.zarr \
      --no-progress > "$OUT/build_sawyer_full.txt" 2>&1
  t1=$(date +%s.%N)
  tail -3 "$OUT/build_sawyer_full.txt" | tee "$OUT/build_sawyer.txt"
  echo "wall seconds (process start to exit): $(python -c "print(round($t1 - $t0, 1))")" | tee -a "$OUT/build_sawyer.txt"
  python -m factory info /tmp/sawyer.zarr 2>&1 | tail -12 | tee -a "$OUT/build_sawyer.txt"
  [ "$2" -gt 0 ] || return 0  # VERIFY_S 0: no verification
  timeout "$2" python -m factory verify /tmp/sawyer.zarr --recompute 16 --device cpu 2>&1 | tail -2 \
      | tee -a "$OUT/build_sawyer.txt"
}

case "${1:-A}" in
A)  # A: CUDA tests, CUDA == CPU hashes, kernel bench; A2: the 100k build
  cuda_tests
  bash benchmarks/gpu_diag.sh 2>&1 | grep "^|" | tee "$OUT/diag.txt"
  python -m factory bench --robot sawyer --robot kuka80 --robot ur5 --device cuda:0 --device cpu --naive 0 \
      2>&1 | grep -v release_now | tail -8 | tee "$OUT/bench.txt"
  ;;
A2)
  build_sawyer_100k 600 600
  # issue 8 on one GPU: torchrun world size 1 writes the same samples as the plain build
  python -m torch.distributed.run --nproc-per-node 1 -m factory build --robot sawyer --samples 20000 --device cuda \
      --out /tmp/sawyer_tr.zarr --no-progress 2>&1 | grep -E "progress|generation" | tee "$OUT/torchrun1.txt"
  python -c "
from factory.store import open_dataset; import numpy as np
a, b = open_dataset('/tmp/sawyer.zarr'), open_dataset('/tmp/sawyer_tr.zarr')
print('torchrun world 1 == plain build, first 20000 samples:', np.array_equal(a.occupancy[:20000], b.occupancy[:]) and np.array_equal(a.c0[:20000], b.c0[:]))
" 2>&1 | tail -1 | tee -a "$OUT/torchrun1.txt"
  ;;
Q2) # all that fits a short device window: hashes and samples/s, the 100k build, then CUDA tests
  bash benchmarks/gpu_session.sh Q0
  build_sawyer_100k 600 600
  cuda_tests
  ;;
Q3) # the least that tells: CUDA == CPU hashes, samples/s, the 100k build (about 3 minutes)
  diag 60 "sawyer base 256" "kuka80 base 8" "sawyer sparse 4096" "kuka80 sparse 512"
  build_sawyer_100k 100 30
  ;;
F)  # after the float64-FK fix: CUDA == CPU hashes on the case that differed, the CUDA tests
    # (not run since the tree kernels' later steps), the 100k build
  diag 150 "kuka80 sparse 512" "sawyer sparse 4096"
  cuda_tests
  build_sawyer_100k 100 30
  ;;
T)  # issue 5: the paper network on the 100k sawyer store (Q3 builds it) to early stop, resumable
    # across calls: MINUTES is the run's cumulative budget (8, then 16, 24, ... one call each);
    # TLIMIT (s, default 580) bounds this call, e.g. "F; MINUTES=4 TLIMIT=300 T" in one call
  [ -d /tmp/sawyer.zarr ] || { echo "no /tmp/sawyer.zarr: run Q3 first"; exit 1; }
  timeout "${TLIMIT:-580}" $TRAIN --max-minutes "${MINUTES:-8}" >> "$OUT/train.log" 2>&1
  echo "train rc $?"; grep -v release_now "$OUT/train.log" | tail -4
  tail -2 /tmp/run-sawyer/log.csv 2>/dev/null
  cp /tmp/run-sawyer/*.csv /tmp/run-sawyer/*.png /tmp/run-sawyer/summary.json "$OUT/" 2>/dev/null
  ;;
G)  # one call that leaves the GPU busy: CUDA == CPU hashes, the 100k build (timed alone), the
    # training bench, then the paper network to early stop (issue 5) and both studies (issue 7)
    # in the background, then the CUDA tests; P polls them on the same machine (lease: 30 min)
  bash benchmarks/gpu_session.sh G1
  bash benchmarks/gpu_session.sh G2
  ;;
G1) # G's first half (a call that returns sooner: machines are sometimes taken back mid-call)
  diag 150 "kuka80 sparse 512"
  build_sawyer_100k 100 60
  ;;
G2) # G's second half, after G1 on the same machine
  python -m training.bench /tmp/sawyer.zarr --device cuda --workers 8 2>&1 | grep "|" | tee "$OUT/train_bench.txt"
  bash benchmarks/gpu_session.sh BG
  diag 150 "sawyer sparse 4096"
  cuda_tests
  WAIT=${WAIT:-60} bash benchmarks/gpu_session.sh P
  ;;
BG) # G2's background work (DEVICE=cpu SAMPLES=... rehearses it on a CPU machine)
  mkdir -p /tmp/bg/out
  setsid nohup $TRAIN --max-minutes "${MINUTES:-22}" > /tmp/bg/train.log 2>&1 < /dev/null &
  for s in robots resolution; do
    OUT=/tmp/bg/out LIMIT=1500 setsid nohup bash benchmarks/gpu_studies.sh $s > /tmp/bg/$s.txt 2>&1 < /dev/null &
  done
  ;;
H)  # issue 5 alone: the 100k store, then in the background the paper network to early stop
    # (MINUTES), the training bench, the CUDA tests and, with STUDIES=1, both studies (SAMPLES,
    # SMIN); PT polls.
    # First the build on a fresh kernel cache (its compile time is part of the figure) and one
    # CUDA == CPU hash (block size and no-adjoint module options since the last GPU check)
  # (CHECKS=0 skips the verification and the hash: a second machine after a first was taken back)
  if [ "${CHECKS:-1}" = 1 ]; then build_sawyer_100k 100 60; diag 120 "kuka80 sparse 512"; else build_sawyer_100k 100 0; fi
  mkdir -p /tmp/bg/out
  setsid nohup bash -c "$TRAIN --max-minutes ${MINUTES:-9} > /tmp/bg/train.log 2>&1;
    python -m training.bench /tmp/sawyer.zarr --device cuda --workers 8 2>&1 | grep '|' > /tmp/bg/out/train_bench.log;
    python -m pytest -q -p no:cacheprovider -rs -k cuda tests/ 2>&1 | tail -8 > /tmp/bg/out/pytest_cuda.log;
    [ ${STUDIES:-0} = 1 ] && for s in robots resolution; do
      OUT=/tmp/bg/out SAMPLES=${SAMPLES:-5000} MINUTES=${SMIN:-0.25} LIMIT=1500 bash benchmarks/gpu_studies.sh \$s \
        > /tmp/bg/\$s.txt 2>&1 &
    done; wait" > /tmp/bg/chain.txt 2>&1 < /dev/null &
  sleep 20; tail -3 /tmp/bg/train.log
  ;;
S)  # both studies in one call, scaled to what the lease leaves (SAMPLES, SMIN, LIMIT s), packed
    # into $OUT/studies.tgz every 20 s (a call stopped at its limit still returns $OUT)
  python -m factory build --robot ur5 --samples 8 --device cuda --out /tmp/warm.zarr --no-progress > /dev/null 2>&1
  for st in robots resolution; do
    OUT=/tmp/bg/out SAMPLES=${SAMPLES:-4000} MINUTES=${SMIN:-0.15} LIMIT=${LIMIT:-300} \
        bash benchmarks/gpu_studies.sh $st > /tmp/bg_$st.txt 2>&1 &
  done
  pack() {
    mkdir -p /tmp/pout
    for st in robots resolution; do OUT=/tmp/pout bash benchmarks/gpu_studies.sh copy $st; done
    cp /tmp/bg/out/*.log /tmp/pout/ 2>/dev/null
    tar czf "$OUT/.s.tgz" -C /tmp/pout . && mv "$OUT/.s.tgz" "$OUT/studies.tgz"
  }
  while [ -n "$(jobs -r)" ]; do sleep 20; pack; grep -h -c "" /tmp/bg/out/*.log 2>/dev/null | tr '\n' ' '; echo; done
  if [ -f /tmp/study-robots/report.md ] && [ -f /tmp/study-resolution/report.md ]; then
    OUT=/tmp/pout bash benchmarks/gpu_studies.sh combined
  fi
  pack; cat /tmp/bg_robots.txt /tmp/bg_resolution.txt | tail -12
  ;;
PT) # P, packed: a call returns at most 8 files, so everything P copies goes into one tarball
  mkdir -p /tmp/pout; OUT=/tmp/pout bash benchmarks/gpu_session.sh P
  cp /tmp/pout/log.csv /tmp/pout/summary.json "$OUT/" 2>/dev/null
  tar czf "$OUT/p.tgz" -C /tmp/pout .; ls -la "$OUT"
  ;;
P)  # the background work of G: waits up to WAIT s (returns when all finished), prints, copies
  end=$((SECONDS + ${WAIT:-400}))
  while [ $SECONDS -lt $end ] && pgrep -f -- "-m factory (train|study)" > /dev/null; do sleep 5; done
  pgrep -fa -- "-m factory (train|study)" | cut -c1-120
  echo "--- train"; grep -v release_now /tmp/bg/train.log | tail -3; tail -2 /tmp/run-sawyer/log.csv 2>/dev/null
  for s in robots resolution; do  # the studies, where BG (or H with STUDIES=1) started them
    [ -f /tmp/bg/$s.txt ] || continue
    echo "--- $s"; tail -3 /tmp/bg/$s.txt; grep -v release_now /tmp/bg/out/study_$s.log 2>/dev/null | tail -2
  done
  cp /tmp/run-sawyer/*.csv /tmp/run-sawyer/*.png /tmp/run-sawyer/summary.json "$OUT/" 2>/dev/null
  if [ -f /tmp/study-robots/report.md ] && [ -f /tmp/study-resolution/report.md ] && [ ! -d /tmp/study-combined ]; then
    OUT=/tmp/bg/out bash benchmarks/gpu_studies.sh combined
  fi
  for s in robots resolution; do  # the reports so far (a running study writes its report at the end)
    bash benchmarks/gpu_studies.sh copy $s
  done
  cp /tmp/bg/out/*.log "$OUT/" 2>/dev/null; cp -r /tmp/bg/out/combined "$OUT/" 2>/dev/null; true
  ;;
Q0)
  diag 120 "sawyer base 256" "sawyer center 256" "ur5 base 64" "kuka80 base 8" "sawyer sparse 4096" \
       "kuka80 sparse 512"
  python -m factory bench --robot sawyer --robot kuka80 --robot ur5 --device cuda:0 --naive 0 2>&1 | grep "^|" \
      | tee "$OUT/bench.txt"
  ;;
B)
  python -m factory.bench --space-usage --device cuda --samples 100000 2>&1 | grep "|" | tee "$OUT/space_usage.txt"
  python -m factory.bench --dt-study --device cuda --samples 128 2>&1 | grep "|" | tee "$OUT/dt_study.txt"
  ;;
C)  # training on the sawyer store of A (same warm machine), same budget per model:
    #   C paper; C conv; C conv-conservative   (one call each: a call may run 10 min)
  M=${MINUTES:-5}
  [ "${2:-paper}" = paper ] && python -m training.bench /tmp/sawyer.zarr --device cuda --workers 8 2>&1 | grep "|" | tee "$OUT/train_bench.txt"
  python -m training.compare /tmp/sawyer.zarr --minutes $M --out /tmp/compare-sawyer --device cuda \
      --variant ${2:-paper} --no-progress 2>&1 | grep "|" | tee "$OUT/compare.txt"
  python -c "import shutil, os; shutil.copytree('/tmp/compare-sawyer', os.environ['OUT'] + '/compare-sawyer', ignore=shutil.ignore_patterns('*.pt', 'tb'), dirs_exist_ok=True)"
  ;;
esac
