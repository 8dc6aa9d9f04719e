#!/usr/bin/env bash
# One device call: build the CUDA extension, then the steps in order (default
# "bench profile frame_profile precision tests stream"): kernel benchmarks
# against the baselines (bench = bench_attention + bench_regulate), the kernel launch profile, where a streamed frame's
# time goes (eager vs CUDA graphs), bf16 accuracy against float32, the whole
# test suite on CUDA tensors (every backend), the full-size streaming
# benchmark (+ its PNG plot); ncu_regulate (not in the default) reads kernel 2's
# hardware counters; ws_probe (not in the default) probes the warp-specialized kernel 1. Logs and CSVs go to
# benchmarks/out; when $OUT is set (the device tool returns at most 8 files)
# they are written to a scratch folder and packed into $OUT/suite.tar.gz.
#   bash benchmarks/gpu_suite.sh
#   STEPS="tests stream" bash benchmarks/gpu_suite.sh
#   SWEEP=1 also times alternative launch settings (SWEEP=regulate: kernel 2's only); ATTN_SHAPES="1041x2082 ..."
#   limits kernel 1's shapes, ATTN_BASELINES="cudnn-sdpa" its baselines; STREAM_FRAMES / STREAM_SECONDS / STREAM_POLICIES size the stream:
#   STEPS=stream STREAM_FRAMES=10000 STREAM_POLICIES=regvggt,full STREAM_SECONDS=full=0 bash benchmarks/gpu_suite.sh
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 REGVGGT_CUDA_ARCH=${REGVGGT_CUDA_ARCH:-9.0}
PACK=${OUT:-}
OUT=$([ -n "$PACK" ] && echo /tmp/regvggt_suite || echo benchmarks/out); mkdir -p "$OUT"
t0=$(date +%s)
step() { echo "== $1 ($(( $(date +%s) - t0 )) s)"; }

bench() { bench_attention; pack; bench_regulate; }  # packed in between: a call cut short keeps kernel 1's
bench_attention() {
  local sweep_attn
  sweep_attn=$([ "${SWEEP:-0}" = 1 ] && echo --sweep)
  python benchmarks/bench_attention.py $sweep_attn ${ATTN_SHAPES:+--shapes $ATTN_SHAPES} \
    ${ATTN_BASELINES:+--baselines $ATTN_BASELINES} --csv "$OUT/attention.csv" \
    2>&1 | tee "$OUT/bench_attention.txt"
}
bench_regulate() {
  local sweep_reg
  sweep_reg=$([ "${SWEEP:-0}" = 1 ] || [ "${SWEEP:-0}" = regulate ] || echo --no-sweep)
  python benchmarks/bench_regulate.py $sweep_reg --csv "$OUT/regulate.csv" 2>&1 | tee "$OUT/bench_regulate.txt"
}
profile() { python benchmarks/profile_launch.py 2>&1 | tee "$OUT/profile.txt"; }
frame_profile() { python benchmarks/profile_stream.py 2>&1 | tee "$OUT/profile_stream.txt" | grep -v "^USDT" | tail -14; }
ncu_regulate() {  # kernel 2's hardware counters: what bounds it (Nsight Compute, where the machine allows it)
  command -v ncu >/dev/null || { echo "ncu not found"; return; }
  timeout 150 ncu --clock-control none -k regex:_regulate_kernel -c 2 --section SpeedOfLight --section Occupancy \
    --section LaunchStats --section WarpStateStats --section MemoryWorkloadAnalysis \
    python benchmarks/bench_regulate.py --no-sweep --csv /tmp/ncu_regulate.csv 2>&1 | grep -v "^USDT" >"$OUT/ncu_regulate.txt"
  grep -E "Duration|Throughput|Achieved Occupancy|Registers Per|Stall|Warp Cycles Per Issued" "$OUT/ncu_regulate.txt" | head -40
}
ws_probe() {  # the warp-specialized kernel 1, stage by stage; each case in its own process under a timeout
  local d shape rc
  for d in device host; do  # host descriptors (opted in here only) hung on an H100: last
    for shape in ${WS_PROBE_SHAPES:-1,1024,64 1,1024,128 4,8192,128}; do
      REGVGGT_EXPERIMENTAL_WS=1 timeout "${WS_PROBE_SECONDS:-45}" python benchmarks/probe_ws.py --descriptors $d \
        --shape "$shape" 2>&1 | grep -v "^USDT" | tee -a "$OUT/probe_ws.txt"
      rc=${PIPESTATUS[0]}
      echo "  exit $rc$([ "$rc" = 124 ] && echo ': timed out')" | tee -a "$OUT/probe_ws.txt"
      [ "$rc" = 0 ] || break
    done
  done
}
precision() { python benchmarks/check_precision.py 2>&1 | tee "$OUT/precision.txt"; }
tests() {
  timeout "${TEST_SECONDS:-300}" python -m pytest -q -p no:cacheprovider -n "${TEST_WORKERS:-12}" --maxfail=30 tests \
    >"$OUT/pytest.log" 2>&1
  grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/pytest.log" | tail -40
}
quicktests() {  # the kernels and the graphed stream only (QUICK_TESTS: other test ids), for a short call
  timeout 300 python -m pytest -q -p no:cacheprovider -n "${TEST_WORKERS:-12}" ${QUICK_TESTS:-tests/test_kernel_attention.py \
    tests/test_kernel_attention_ws.py tests/test_kernel_regulate.py tests/test_launch.py tests/test_model_streaming.py \
    tests/test_api.py} >"$OUT/pytest_quick.log" 2>&1
  grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/pytest_quick.log" | tail -20
}
stream() {
  python benchmarks/bench_stream.py --frames "${STREAM_FRAMES:-1000}" \
    --policies "${STREAM_POLICIES:-regvggt,full,regvggt-eager}" \
    --max-seconds "${STREAM_SECONDS:-full=60,regvggt-eager=15}" \
    --report "${STREAM_REPORT:-100}" --csv "$OUT/stream.csv" 2>&1 | tee "$OUT/bench_stream.txt" | tail -30
  python benchmarks/plot_stream.py "$OUT/stream.csv" --png "$OUT/stream.png"
}

step build
python -m pip install -q --no-build-isolation --no-deps --no-index -e . >"$OUT/build.log" 2>&1 \
  || { tail -40 "$OUT/build.log"; exit 1; }
{ python -m regvggt.info; nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv,noheader; } \
  | tee "$OUT/info.txt"
pack() {  # after every step: a call cut short by its time limit still returns what ran
  if [ -n "$PACK" ]; then tar czf "$PACK/suite.tar.gz" -C "$OUT" .; fi
}
for s in ${STEPS:-bench profile frame_profile precision tests stream}; do
  step "$s"
  "$s"
  pack
done
step done
[ -n "$PACK" ] && echo "packed $(ls "$OUT" | wc -l) files into $PACK/suite.tar.gz"
