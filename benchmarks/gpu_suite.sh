#!/usr/bin/env bash
# One GPU session: build the CUDA extension, run the steps in order, print a short table.
#
#   bash benchmarks/gpu_suite.sh                       # default steps
#   STEPS="tests stream" bash benchmarks/gpu_suite.sh  # a subset, in this order
#
# Steps (default "bench profile frame_profile precision tests stream"; STEPS=all: every step below but
# ncu_regulate, in this order, where a call has no time limit):
#   bench            bench_attention then bench_regulate
#   bench_attention  kernel 1 (attention with LSE, the regulated layer) against cuDNN / SDPA / FlexAttention
#   bench_regulate   kernel 2 (saliency + top-k + gather) against eager PyTorch and the C++ gather
#   profile          profile_launch: host wall per call, do_bench and CUDA-graph times of each launch
#   frame_profile    profile_stream: host vs GPU time per stage of a streamed frame, eager vs CUDA graphs
#   precision        check_precision: the bf16 fast path against float32
#   tests            the whole test suite on CUDA tensors; quicktests: the kernel and stream tests only
#   stream           bench_stream over the full-size model (+ plot_stream's PNG); STREAM_BATCH streams at once
#   pieces           the default frame beside the default less each fused piece (PIECES_FRAMES, default 40),
#                    then profile_kernels of the default
#   streams          bench_stream at each B of STREAM_BATCHES (default "1 4 8"): frames per second in total
#   start            bench_start: a fresh process's first frames, cold (empty caches) and warm
#   official         the official StreamVGGT's frame loop (bench_official.py; needs its source, see there)
#   kernels          profile_kernels for each argument set of KERNEL_PROFILES (default: the default frame, then
#                    "--bf16-heads"; sets separated by ";"): kernels by kind and a frame's timeline per CUDA stream
#   linear_rows      the few-rows kernel against cuBLAS at the camera trunk's shapes (bench_linear_rows.py)
#   decode           kernel 1's one-query launch (the camera trunk's attention) against SDPA (bench_decode.py)
#   ncu_regulate     kernel 2's Nsight Compute counters (not in the default)
#
# Knobs: BATCH_FRAMES, BATCH_POLICIES (default 60 frames of regvggt) size streams; START_POLICIES (default
# regvggt,regvggt-compile) picks start's settings, START_WORKERS="4 8" adds cold starts with that many
# precompile workers, START_PROBE=1 the starts with one of the cold start's cache folders each. SWEEP=1 times alternative launch settings of both kernels (SWEEP=regulate: kernel 2's only), of the one-query launch, and of linear_rows at SWEEP_ROWS rows (default 1; e.g. "1,8");
# PRECISION_VARIANTS="bf16-heads,compile" adds check_precision's variants; ATTN_SHAPES="1041x2082 ..." and ATTN_BASELINES="cudnn-sdpa ..." narrow bench_attention;
# STREAM_FRAMES, STREAM_POLICIES, STREAM_SECONDS, STREAM_REPORT size the stream, e.g. 10,000 frames:
#   STEPS=stream STREAM_FRAMES=10000 STREAM_POLICIES=regvggt,full STREAM_SECONDS=full=0 STREAM_REPORT=1000 \
#     bash benchmarks/gpu_suite.sh
# and the frame by default and with each option beside the official model, B streams, the start-up and kernel 1
# at long memory (one call each where a call is capped at 10 minutes):
#   STEPS="official stream" STREAM_FRAMES=1000 STREAM_SECONDS=60 \
#     STREAM_POLICIES=regvggt,regvggt-unfused,regvggt-bf16-heads,regvggt-compile,regvggt-compile-bf16-heads \
#     bash benchmarks/gpu_suite.sh
# and each fused piece of the default against the default less that piece, with the kernel tests, one call:
#   STEPS="quicktests pieces precision" bash benchmarks/gpu_suite.sh
#   STEPS="streams start" bash benchmarks/gpu_suite.sh
#   STEPS=bench_attention ATTN_SHAPES="1041x2082 1041x12072 1041x102072" bash benchmarks/gpu_suite.sh
#
# Logs and raw outputs never go into the tracked tree: they go to $SUITE_DIR (default benchmarks/out/suite,
# which .gitignore lists). When $OUT is set (a device tool that copies back a few files from it) they go to
# a scratch folder instead, packed into $OUT/suite.tar.gz after every step so that a call cut short keeps
# what ran, and the final table is also written to $OUT/summary.txt and $OUT/summary.csv.
# summary.csv has the columns of benchmarks/results/<card>.csv; copy its rows there by hand when they
# replace the current numbers, and record tried-and-dropped changes in benchmarks/RESULTS.md's notes.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 REGVGGT_CUDA_ARCH=${REGVGGT_CUDA_ARCH:-9.0}
PACK=${OUT:-}
LOG=${SUITE_DIR:-$([ -n "$PACK" ] && echo /tmp/regvggt_suite || echo benchmarks/out/suite)}
mkdir -p "$LOG"
t0=$(date +%s)
step() { echo "== $1 ($(( $(date +%s) - t0 )) s)"; }
quiet() { grep -v "^USDT"; }  # a probe line some hosts print per process

bench() { bench_attention; pack; bench_regulate; }  # packed in between: a call cut short keeps kernel 1's
bench_attention() {
  local sweep
  sweep=$([ "${SWEEP:-0}" = 1 ] && echo --sweep)
  python benchmarks/bench_attention.py $sweep ${ATTN_SHAPES:+--shapes $ATTN_SHAPES} \
    ${ATTN_BASELINES:+--baselines $ATTN_BASELINES} --csv "$LOG/attention.csv" 2>&1 | quiet | tee "$LOG/bench_attention.txt"
}
bench_regulate() {
  local sweep
  sweep=$([ "${SWEEP:-0}" = 1 ] || [ "${SWEEP:-0}" = regulate ] || echo --no-sweep)
  python benchmarks/bench_regulate.py $sweep --csv "$LOG/regulate.csv" 2>&1 | quiet | tee "$LOG/bench_regulate.txt"
}
profile() { python benchmarks/profile_launch.py 2>&1 | quiet | tee "$LOG/profile.txt"; }
frame_profile() { python benchmarks/profile_stream.py 2>&1 | quiet | tee "$LOG/profile_stream.txt" | tail -14; }
precision() { python benchmarks/check_precision.py ${PRECISION_VARIANTS:+--variants $PRECISION_VARIANTS} 2>&1 | quiet | tee "$LOG/precision.txt"; }
ncu_regulate() {  # what bounds kernel 2 (where the machine allows Nsight Compute)
  command -v ncu >/dev/null || { echo "ncu not found"; return; }
  timeout 150 ncu --clock-control none -k regex:_regulate_kernel -c 2 --section SpeedOfLight --section Occupancy \
    --section LaunchStats --section WarpStateStats --section MemoryWorkloadAnalysis \
    python benchmarks/bench_regulate.py --no-sweep --csv "$LOG/ncu_regulate.csv" 2>&1 | quiet >"$LOG/ncu_regulate.txt"
  grep -E "Duration|Throughput|Achieved Occupancy|Registers Per|Stall|Warp Cycles Per Issued" "$LOG/ncu_regulate.txt" | head -40
}
tests() {
  timeout "${TEST_SECONDS:-300}" python -m pytest -q -p no:cacheprovider -n "${TEST_WORKERS:-12}" --maxfail=30 tests \
    >"$LOG/pytest.log" 2>&1
  grep -E "^(FAILED|ERROR)|passed|failed" "$LOG/pytest.log" | tail -40
}
quicktests() {  # the kernels and the graphed stream only (QUICK_TESTS: other test ids), for a short call
  local ids=() f
  for f in ${QUICK_TESTS:-tests/test_kernel_attention.py tests/test_kernel_attention_ws.py tests/test_kernel_regulate.py \
      tests/test_kernel_block.py tests/test_kernel_linear_rows.py tests/test_graphs.py tests/test_launch.py \
      tests/test_model_streaming.py tests/test_api.py tests/test_host_copy.py tests/test_precompile.py}; do
    [ -e "${f%%::*}" ] && ids+=("$f")
  done
  timeout 300 python -m pytest -q -p no:cacheprovider -n "${TEST_WORKERS:-12}" "${ids[@]}" >"$LOG/pytest_quick.log" 2>&1
  grep -E "^(FAILED|ERROR)|passed|failed" "$LOG/pytest_quick.log" | tail -20
}
stream() {
  python benchmarks/bench_stream.py --frames "${STREAM_FRAMES:-1000}" \
    --policies "${STREAM_POLICIES:-regvggt,full,regvggt-eager}" \
    --max-seconds "${STREAM_SECONDS:-full=60,regvggt-eager=15}" \
    --report "${STREAM_REPORT:-100}" --batch "${STREAM_BATCH:-1}" --csv "$LOG/stream.csv" 2>&1 | quiet \
    | tee -a "$LOG/bench_stream.txt" | tail -30
  python benchmarks/plot_stream.py "$LOG/stream.csv" --png "$LOG/stream.png"
}
kernels() {  # where a frame's GPU time goes, and which stream is its critical path
  local profiles set
  IFS=';' read -ra profiles <<<"${KERNEL_PROFILES:- ;--bf16-heads}"
  for set in "${profiles[@]}"; do
    # shellcheck disable=SC2086  # an argument set splits into its arguments
    python benchmarks/profile_kernels.py $set 2>&1 | quiet | tee -a "$LOG/profile_kernels.txt"
  done
}
linear_rows() {  # the few-rows kernel against cuBLAS at the camera trunk's shapes
  python benchmarks/bench_linear_rows.py $([ "${SWEEP:-0}" = 1 ] && echo --sweep --sweep-rows "${SWEEP_ROWS:-1}") \
    --csv "$LOG/linear_rows.csv" 2>&1 \
    | quiet | tee "$LOG/bench_linear_rows.txt"
}
decode() {  # kernel 1's one-query launch against SDPA, its merge a chunk at a time and split by split
  python benchmarks/bench_decode.py $([ "${SWEEP:-0}" = 1 ] && echo --sweep) --csv "$LOG/decode.csv" 2>&1 \
    | quiet | tee "$LOG/bench_decode.txt"
}
pieces() {  # the default beside the default less each fused piece (one stream each), then its kernel profile
  python benchmarks/bench_stream.py --frames "${PIECES_FRAMES:-40}" --report 1000 --csv "$LOG/pieces.csv" \
    --policies regvggt,regvggt-cublas-rows,regvggt-sdpa-frame,regvggt-torch-upsample,regvggt-no-handoff,\
regvggt-heads-in-line,regvggt-torch-conv-bias,regvggt-bias-apart,regvggt-unfused 2>&1 | quiet \
    | tee "$LOG/bench_pieces.txt" | tail -14
  python benchmarks/profile_kernels.py 2>&1 | quiet | tee "$LOG/profile_kernels.txt" | head -16
}
streams() {  # one CSV per B: streams_b<B>.csv
  local b
  for b in ${STREAM_BATCHES:-1 4 8}; do
    python benchmarks/bench_stream.py --frames "${BATCH_FRAMES:-60}" --policies "${BATCH_POLICIES:-regvggt}" \
      --report 1000 --batch "$b" --csv "$LOG/streams_b$b.csv" 2>&1 | quiet | tee -a "$LOG/bench_streams.txt" \
      | grep -E "^bench_stream|frames per second|out of memory"
  done
}
start() {
  python benchmarks/bench_start.py --policies "${START_POLICIES:-regvggt,regvggt-compile}" ${START_WORKERS:+--workers ${START_WORKERS// /,}} \
    $([ "${START_PROBE:-0}" = 1 ] && echo --cache-probe) \
    --csv "$LOG/start.csv" 2>&1 | quiet | tee "$LOG/bench_start.txt"
}
official() {  # the official StreamVGGT (its src/ at $OFFICIAL_SRC, an ignored copy), for the stream's baseline
  local src=${OFFICIAL_SRC:-benchmarks/out/official/src}
  [ -d "$src" ] || { echo "no official source at $src (set OFFICIAL_SRC)"; return; }
  python benchmarks/bench_official.py --src "$src" --frames "${OFFICIAL_FRAMES:-40}" --csv "$LOG/official.csv" 2>&1 \
    | quiet | tee "$LOG/bench_official.txt"
}
pack() {  # after every step
  if [ -n "$PACK" ]; then tar czf "$PACK/suite.tar.gz" -C "$LOG" .; fi
}

# The short table: the headline rows of every step that ran, in the schema of benchmarks/results/<card>.csv.
summary() {
  python - "$LOG" <<'PY'
import csv, datetime, re, statistics, sys
from pathlib import Path

log = Path(sys.argv[1])
try:
    import torch, triton
    card = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    versions = dict(torch=torch.__version__, triton=triton.__version__)
except Exception as exc:  # the table still lists what the logs hold
    card, versions = f"unknown ({type(exc).__name__})", dict(torch="", triton="")
day = datetime.date.today().isoformat()
FIELDS = ["card", "benchmark", "case", "impl", "metric", "value", "unit", "date", "torch", "triton", "note"]
rows, shown = [], []

def add(benchmark, case, impl, metric, value, unit, note="", show=False):
    if value in ("", None, "nan"):
        return
    row = dict(card=card, benchmark=benchmark, case=case, impl=impl, metric=metric, value=value, unit=unit,
               date=day, note=note, **versions)
    rows.append(row)
    if show:
        shown.append(row)

def read(name):
    path = log / name
    return list(csv.DictReader(path.open())) if path.exists() else []

for r in read("attention.csv"):  # every row: ours, the baselines, the regulated layer, sweep rows
    head = r["impl"] in ("regvggt", "cudnn-sdpa", "regvggt+regulate")
    add("attention", r["shape"], r["impl"], "gpu_us", r.get("graph_median_us", ""), "us", show=head)
    add("attention", r["shape"], r["impl"], "e2e_us", r["median_us"], "us", show=head)
for r in read("regulate.csv"):
    head = r["impl"] in ("triton_fused", "triton_saliency", "eager_reference")
    case = "1041x2082" if r["impl"] in ("cudnn_attention_lse", "regvggt_attention_lse") else "266q-1041k-H16-top10"
    add("regulate", case, r["impl"], "gpu_us", r.get("graph_median_us", ""), "us", show=head)
    add("regulate", case, r["impl"], "e2e_us", r["median_us"], "us", show=head)
for r in read("linear_rows.csv"):
    add("linear_rows", f"{r['shape']}-rows{r['rows']}-{r['dtype']}", r["impl"], "gpu_us", r["us"], "us")
for r in read("decode.csv"):
    add("decode", f"B{r['streams']}-1x{int(r['memory']) + 1}-{r['dtype']}", f"{r['impl']}[splits={r['splits']}]",
        "gpu_us", r["us"], "us", show=r["streams"] == "1" and r["dtype"] == "float32" and r["impl"] != "swept")
stream = read("stream.csv") + read("pieces.csv")
for policy in dict.fromkeys(r["policy"] for r in stream):
    ran = [r for r in stream if r["policy"] == policy and r.get("latency_ms")]
    marks = {int(r["frame"]) for r in ran if int(r["frame"]) in (10, 100, 1000, 10000)}
    if ran:
        marks.add(int(ran[-1]["frame"]))
    for r in ran:
        if int(r["frame"]) in marks:
            case = f"frame={r['frame']}"
            add("stream", case, policy, "latency_ms", r["latency_ms"], "ms", show=True)
            add("stream", case, policy, "peak_mib", r["max_allocated_mib"], "MiB", show=True)
            add("stream", case, policy, "kv_mib", r["kv_mib"], "MiB")
            add("stream", case, policy, "other_mib", r["other_mib"], "MiB", "leak check: allocated beyond the KV memory")
    for r in stream:
        if r["policy"] == policy and not r.get("latency_ms") and r.get("status"):
            metric = "oom_frame" if r["status"] == "out_of_memory" else "stopped_frame"
            add("stream", "end", policy, metric, r["frame"], "frame", r["status"], show=True)
for batch, path in sorted((int(p.stem[len("streams_b"):]), p) for p in log.glob("streams_b*.csv")):
    rows_b = read(path.name)
    for policy in dict.fromkeys(r["policy"] for r in rows_b):
        steady = [float(r["latency_ms"]) for r in rows_b if r["policy"] == policy and r.get("latency_ms")][10:]
        if steady:  # bench_stream's own steady window: the frames after the tenth
            ms = statistics.median(steady)
            add("streams", f"B={batch}", policy, "step_ms", f"{ms:.2f}", "ms", "median after frame 10")
            add("streams", f"B={batch}", policy, "fps", f"{batch * 1e3 / ms:.1f}", "frames/s",
                "frames per second over the B streams", show=True)
for r in read("start.csv"):
    if r["status"] == "ok":
        for metric in ("to_first_frame_s", "to_steady_s", "session_s", "frame1_s", "triton_compile_s", "precompile_s"):
            add("start", r["start"], r["policy"], metric, r.get(metric, ""), "s",
                show=metric not in ("frame1_s", "session_s"))
    else:
        add("start", r["start"], r["policy"], "status", r["status"], "", show=True)
for r in read("official.csv"):
    if int(r["frame"]) in (2, 10, 40):
        add("stream", f"frame={r['frame']}", "official StreamVGGT", "latency_ms", r["latency_ms"], "ms", show=True)
        add("stream", f"frame={r['frame']}", "official StreamVGGT", "peak_mib", r["peak_mib"], "MiB")
prec = log / "precision.txt"
if prec.exists():
    for line in prec.read_text().splitlines():
        m = re.match(r"(FullCache|RegVGGT)\s+(\w+)\s+([\d.e+-]+)\s+([\d.e+-]+)$", line.strip())
        if m:
            add("precision", m[2], m[1] + "()", "rel_err_first_frame", m[3], "")
            add("precision", m[2], m[1] + "()", "rel_err_last_frame", m[4], "", show=m[2] == "pose_enc")
fp = log / "profile_stream.txt"
if fp.exists():
    m = re.search(r"eager ([\d.]+) ms(?:, CUDA graphs ([\d.]+) ms)?", fp.read_text())
    if m:
        add("frame_profile", "frame wall time", "RegVGGT() eager", "latency_ms", m[1], "ms", show=True)
        add("frame_profile", "frame wall time", "RegVGGT() CUDA graphs", "latency_ms", m[2], "ms", show=True)
for name in ("pytest.log", "pytest_quick.log"):
    path = log / name
    if path.exists():
        last = [l for l in path.read_text().splitlines() if re.search(r"\d+ (passed|failed)", l)]
        if last:
            shown.append(dict(benchmark="tests", case=name, impl="pytest", metric="", value=last[-1].strip("= "), unit=""))

with (log / "summary.csv").open("w", newline="") as fh:
    writer = csv.DictWriter(fh, fieldnames=FIELDS)
    writer.writeheader()
    writer.writerows(rows)
print(f"{card} | torch {versions['torch']} | triton {versions['triton']} | {day}")
if not shown:
    print("(no results in", log, ")")
for r in shown:
    print(f"  {r['benchmark']:<13} {r['case']:<20} {r['impl']:<24} {r['metric']:<20} {r['value']} {r['unit']}")
print(f"{len(rows)} rows in {log / 'summary.csv'}")
PY
}

step build
python -m pip install -q --no-build-isolation --no-deps --no-index -e . >"$LOG/build.log" 2>&1 \
  || { tail -40 "$LOG/build.log"; exit 1; }
{ python -m regvggt.info; nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv,noheader; } \
  2>&1 | quiet | tee "$LOG/info.txt"
STEPS=${STEPS:-bench profile frame_profile precision tests stream}
[ "$STEPS" = all ] && STEPS="bench profile frame_profile precision tests official stream pieces streams start linear_rows decode"
for s in $STEPS; do
  step "$s"
  "$s"
  pack
done
step summary
summary | tee "$LOG/summary.txt"
pack
if [ -n "$PACK" ]; then
  cp "$LOG/summary.txt" "$LOG/summary.csv" "$PACK/" 2>/dev/null
  echo "packed $(ls "$LOG" | wc -l) files into $PACK/suite.tar.gz"
else
  echo "logs and raw outputs: $LOG"
fi
