#!/usr/bin/env bash
# One device call: build the CUDA extension, time the kernels against the
# baselines, run the whole test suite on CUDA tensors (every backend), stream
# the full-size model; logs and CSVs under $OUT (default benchmarks/out).
#   bash benchmarks/gpu_suite.sh                 everything (bench profile tests stream)
#   STEPS="bench tests" bash benchmarks/gpu_suite.sh
#   SWEEP=1 also times alternative launch settings; STREAM_FRAMES / STREAM_SECONDS size the stream.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 REGVGGT_CUDA_ARCH=${REGVGGT_CUDA_ARCH:-9.0}
OUT=${OUT:-benchmarks/out}; mkdir -p "$OUT"
STEPS=${STEPS:-"bench profile tests stream"}
t0=$(date +%s)
step() { echo "== $1 ($(( $(date +%s) - t0 )) s)"; }
has() { [[ " $STEPS " == *" $1 "* ]]; }

step build
python -m pip install -q --no-build-isolation --no-deps --no-index -e . >"$OUT/build.log" 2>&1 \
  || { tail -40 "$OUT/build.log"; exit 1; }
python -m regvggt.info | tee "$OUT/info.txt"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv,noheader | tee -a "$OUT/info.txt"

if has bench; then
  step "kernel benchmarks"
  sweep_attn=$([ "${SWEEP:-0}" = 1 ] && echo --sweep)
  sweep_reg=$([ "${SWEEP:-0}" = 1 ] || echo --no-sweep)
  python benchmarks/bench_attention.py $sweep_attn --csv "$OUT/attention.csv" 2>&1 | tee "$OUT/bench_attention.txt"
  python benchmarks/bench_regulate.py $sweep_reg --csv "$OUT/regulate.csv" 2>&1 | tee "$OUT/bench_regulate.txt"
fi

if has profile; then
  step "launch profile"
  python benchmarks/profile_launch.py 2>&1 | tee "$OUT/profile.txt" | head -20
fi

if has tests; then
  step tests
  timeout "${TEST_SECONDS:-300}" python -m pytest -q -p no:cacheprovider -n "${TEST_WORKERS:-12}" --maxfail=30 tests \
    >"$OUT/pytest.log" 2>&1
  grep -E "passed|failed|error" "$OUT/pytest.log" | tail -40
fi

if has stream && [ -f benchmarks/bench_stream.py ]; then
  step "streaming benchmark"
  python benchmarks/bench_stream.py --frames "${STREAM_FRAMES:-1000}" --max-seconds "${STREAM_SECONDS:-full=60}" \
    --csv "$OUT/stream.csv" 2>&1 | tee "$OUT/bench_stream.txt" | tail -30
fi
step done
