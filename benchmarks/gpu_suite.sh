#!/usr/bin/env bash
# One device call: build the CUDA extension, run the whole suite on CUDA tensors
# (every backend), run the kernel and streaming benchmarks, print a short table.
#   bash benchmarks/gpu_suite.sh [quick]      results under $OUT (default benchmarks/out)
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 REGVGGT_CUDA_ARCH=${REGVGGT_CUDA_ARCH:-9.0}
OUT=${OUT:-benchmarks/out}; mkdir -p "$OUT"
STREAM_FRAMES=${STREAM_FRAMES:-1000}
t0=$(date +%s)
step() { echo "== $1 ($(( $(date +%s) - t0 )) s)"; }

step build
python -m pip install -q --no-build-isolation --no-deps --no-index -e . >"$OUT/build.log" 2>&1 \
  || { tail -40 "$OUT/build.log"; exit 1; }
python -m regvggt.info | tee "$OUT/info.txt"

step tests
python -m pytest -q -x -p no:cacheprovider tests ${PYTEST_ARGS:-} 2>&1 | tee "$OUT/pytest.log" | tail -25

step "kernel benchmarks"
python benchmarks/bench_attention.py --csv "$OUT/attention.csv" 2>&1 | tee "$OUT/bench_attention.txt"
python benchmarks/bench_regulate.py --csv "$OUT/regulate.csv" 2>&1 | tee "$OUT/bench_regulate.txt"

if [ "${1:-}" != "quick" ] && [ -f benchmarks/bench_stream.py ]; then
  step "streaming benchmark ($STREAM_FRAMES frames)"
  python benchmarks/bench_stream.py --frames "$STREAM_FRAMES" --csv "$OUT/stream.csv" 2>&1 | tee "$OUT/bench_stream.txt" | tail -30
fi
step done
