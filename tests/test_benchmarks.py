"""The benchmark scripts run end to end on a tiny model (the full sizes need a GPU)."""

import csv
import importlib.util
import json
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

from regvggt.model import MemoryReport

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"

pytestmark = pytest.mark.usefixtures("one_thread", "benchmarks_importable")


@pytest.fixture
def benchmarks_importable(monkeypatch):
    """Scripts import their neighbours (bench_stream) as ``python benchmarks/<name>.py`` lets them."""
    monkeypatch.syspath_prepend(str(BENCH))


def _script(name):
    """Load ``benchmarks/<name>.py`` as a module (benchmarks/ is no package; the scripts import ``regvggt``)."""
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stream_benchmark_writes_rows_with_the_leak_check_and_a_plot(tmp_path, capsys):
    out = tmp_path / "stream.csv"
    assert _script("bench_stream").main(["--tiny", "--frames", "12", "--policies", "regvggt,full", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert {r["policy"] for r in rows} == {"RegVGGT()", "FullCache()"}
    assert all(r["kv_used_mib"] and r["status"] == "ok" for r in rows)
    reg = [r for r in rows if r["policy"] == "RegVGGT()"]
    assert [int(r["frame"]) for r in reg] == list(range(1, 13))
    assert int(reg[-1]["kv_tokens_max_layer"]) == 25  # N = 25 tokens: floor(0.01 * 25) = 0 admitted per frame
    full = [r for r in rows if r["policy"] == "FullCache()"]
    work = [float(r["memory_tflop"]) for r in full]
    assert work == sorted(work) and work[-1] > work[0] > 0  # every frame's tokens stay
    assert float(reg[-1]["memory_tflop"]) == float(reg[1]["memory_tflop"])
    assert _script("plot_stream").main([str(out)]) == 0 and out.with_suffix(".png").stat().st_size > 0


def test_stream_benchmark_sets_latency_growth_beside_the_memorys_floor(capsys):
    bench = _script("bench_stream")
    config = bench.StreamVGGTConfig()  # full size: 16 heads of 64, 4 refinement iterations
    rep = MemoryReport(tokens_per_layer=[101_031] * 7 + [1041] * 17, camera_used_bytes=10**9)
    tflop, gb = bench.memory_work(config, rep, batch=1, tokens_per_frame=1041)
    assert tflop == pytest.approx(4 * 1041 * 16 * 64 * (7 * 101_031 + 17 * 1041) / 1e12) and gb == 4.0
    latencies = [10.0] * 20 + [15.0] * 10
    work = [(0.0, 0.0)] * 20 + [(1.0, 2.0)] * 10
    bench.growth_against_floor("P", latencies, work, rates=(500.0, 1000.0))
    out = capsys.readouterr().out  # 1 TFLOP at 500 TFLOP/s + 2 GB at 1000 GB/s: a 4 ms floor under 5 ms of growth
    assert "+5.00 ms" in out and "a floor of 4.00 ms" in out and "1.25x it" in out
    bench.growth_against_floor("P", latencies[:25], work[:25], rates=(500.0, 1000.0))
    assert capsys.readouterr().out == ""  # too few frames for both windows


def test_stream_benchmark_runs_the_baselines_at_equal_budget(tmp_path, capsys):
    out = tmp_path / "stream.csv"
    bench = _script("bench_stream")
    assert bench.main(["--tiny", "--frames", "4", "--policies", "xstream,infinite,evict3r", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert {r["policy"] for r in rows} == {"XStreamVGGT (equal budget)", "InfiniteVGGT (equal budget)",
                                           "Evict3R (equal budget)"}
    assert all(r["status"] == "ok" for r in rows) and len(rows) == 12


def test_each_fused_piece_can_be_taken_out_of_the_default_and_comes_back(monkeypatch):
    import torch

    from regvggt import settings
    from regvggt.model import dpt_head, graphs, layers

    bench = _script("bench_stream")
    monkeypatch.setattr(settings, "backend", "triton")  # the fused pieces run (the interpreter on a CPU)
    block = layers.Block(32, 2)
    x = torch.randn(1, 6, 32)
    frame_attention, upsample, post = layers.sdpa, dpt_head.upsample_bilinear_add, layers.Block.post_attention
    calls = []
    monkeypatch.setattr(layers, "flash_attn_with_saliency", lambda *a: calls.append(a) or a[0])

    def runs(piece):
        calls.clear()
        with torch.no_grad(), bench.without((piece,)):
            handed_on = block(x, defer=True)
            fused = layers.fused_kernels(x), dpt_head.fused_kernels(x), dpt_head.channels_last(x)
            upsample_reference = dpt_head.upsample_bilinear_add is not upsample
            assert dpt_head.upsample_bilinear_add(x[None], (4, 8)).shape == (1, 1, 4, 8)
            beside = graphs.PieceGraphs.beside
        return dict(kernel_1=bool(calls), handoff=isinstance(handed_on, layers.Residual), fused=fused,
                    upsample_reference=upsample_reference, beside=beside)

    everything = dict(kernel_1=True, handoff=True, fused=(True, True, False), upsample_reference=False, beside=True)
    with torch.no_grad(), bench.without(()):
        assert isinstance(block(x, defer=True), layers.Residual) and bool(calls)
    assert runs("frame-kernel") == dict(everything, kernel_1=False)
    assert runs("residual-handoff") == dict(everything, handoff=False)
    assert runs("upsample-kernel") == dict(everything, upsample_reference=True)
    assert runs("heads-beside") == dict(everything, beside=False)
    assert runs("fused") == dict(everything, kernel_1=False, handoff=False, fused=(False, False, False))
    # every patch undone
    assert (layers.sdpa, dpt_head.upsample_bilinear_add, layers.Block.post_attention) == (frame_attention, upsample, post)
    assert graphs.PieceGraphs.beside is True
    with pytest.raises(ValueError, match="unknown pieces"):
        with bench.without(("no-such-piece",)):
            pass


def test_taking_a_piece_out_drops_the_recorded_plans_on_entry_and_exit():
    """Natively replayed programs keep the launch settings they were recorded with: a policy without a piece
    must not replay the default's, nor the default after it the policy's."""
    from regvggt.kernels import tuning
    from regvggt.ops.plans import PlanCache

    bench = _script("bench_stream")
    chunk = tuning.DECODE_MERGE_CHUNK
    plans = PlanCache()
    plans.lookup("default's", lambda: "recorded")
    with bench.without(("merge-chunks",)):
        assert len(plans) == 0 and tuning.DECODE_MERGE_CHUNK == 1
        plans.lookup("the policy's", lambda: "recorded")
    assert len(plans) == 0 and tuning.DECODE_MERGE_CHUNK == chunk
    plans.lookup("default's", lambda: "recorded")
    with bench.without(()):  # nothing taken out: nothing dropped
        assert len(plans) == 1


def test_stream_benchmark_runs_the_default_less_each_piece(tmp_path, capsys):
    out = tmp_path / "stream.csv"
    keys = "regvggt-sdpa-frame,regvggt-torch-upsample,regvggt-no-handoff,regvggt-heads-in-line,regvggt-unfused"
    assert _script("bench_stream").main(["--tiny", "--frames", "2", "--policies", keys, "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 10 and all(r["status"] == "ok" for r in rows)


def test_precision_and_profile_scripts_run(capsys):
    assert _script("check_precision").main(["--tiny", "--frames", "2"]) == 0
    assert "world_points" in capsys.readouterr().out
    assert _script("profile_stream").main(["--tiny", "--warm", "1", "--frames", "1", "--timed", "2"]) == 0
    out = capsys.readouterr().out
    assert "global_blocks" in out and "frame wall time" in out


def test_kernel_profile_tells_cudnn_convolutions_from_attention_and_matmuls():
    kind_of = _script("profile_kernels").kind_of
    kinds = {name: kind_of(name) for name in (
        "cudnn_generated_fort_native_sdpa_sm90_flash_fprop_wgmma_f16_knob_3_64x64x64",
        "cutlass__5x_cudnn::Kernel<cutlass_tensorop_s1688dgrad_optimized_tf32_64x128_32x3_nhwc_align4>",
        "sm90_xmma_fprop_implicit_gemm_f32f32_tf32f32_f32_nhwckrsc_nhwc_tilesize128x128x32",
        "nvjet_sm90_tst_128x88_64x7_2x4_h_bz_bias_TNT",
        "void gemv2T_kernel_val<int, int, float, float, float, float, 128, 16, 4, 4, false, true>",
        "_attn_fwd_kernel",
    )}
    assert list(kinds.values()) == ["attention (cuDNN/flash)", "conv", "conv", "matmul", "matmul", "attention (ours)"]


def test_start_benchmark_times_a_cold_and_a_warm_process(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the child processes' tiny tensors
    bench, out = _script("bench_start"), tmp_path / "start.csv"
    assert bench.main(["--tiny", "--policies", "regvggt", "--frames", "4", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [(r["policy"], r["start"], r["status"]) for r in rows] == [("RegVGGT()", "cold", "ok"),
                                                                      ("RegVGGT()", "warm", "ok"),
                                                                      ("RegVGGT()", "cold-no-precompile", "ok"),
                                                                      ("RegVGGT()", "cold-unshipped", "ok")]
    assert json.loads((tmp_path / "variants_regvggt.json").read_text())["variants"] == []  # the CPU: no Triton
    times = bench.FIELDS[2:bench.FIELDS.index("triton_compile_s")]
    for r in rows:
        t = {name: float(r[name]) for name in times}
        assert all(value > 0 for value in t.values())
        assert t["to_steady_s"] > t["to_first_frame_s"] > t["import_s"] + t["build_s"] + t["session_s"] + t["frame1_s"]
        assert (float(r["triton_compile_s"]), int(r["triton_kernels"])) == (0.0, 0)  # the CPU reference: no Triton


def test_start_benchmark_counts_the_triton_jits_compiles_through_its_hooks(monkeypatch):
    knobs = pytest.importorskip("triton").knobs
    monkeypatch.setattr(knobs.runtime, "jit_cache_hook", None)  # restored after the test
    monkeypatch.setattr(knobs.runtime, "jit_post_compile_hook", None)
    stats = _script("bench_start").time_triton_compiles()
    for _ in range(3):  # what the JIT calls around each compile: the hook before (None: go on) and after
        assert knobs.runtime.jit_cache_hook(key="k", repr="r", fn=None, compile={}, is_manual_warmup=False,
                                            already_compiled=False) is None
        knobs.runtime.jit_post_compile_hook(key="k", repr="r", fn=SimpleNamespace(name="_attention"), compile={},
                                            is_manual_warmup=False, already_compiled=False)
    assert stats["kernels"] == 3 and stats["seconds"] >= 0
    assert stats["by_kernel"]["_attention"][1] == 3
    assert _script("bench_start").slowest({"a": [0.5, 1], "b": [2.25, 4]}) == "b 2.2 x4, a 0.5 x1"


def test_start_benchmarks_cache_probe_starts_each_with_only_one_of_the_cold_starts_caches(tmp_path, monkeypatch):
    bench, out = _script("bench_start"), tmp_path / "start.csv"
    found = []  # per start: the cache folders it found filled

    def fake_run(cmd, env, **kwargs):  # a child that leaves something in each cache folder
        caches = {name: Path(env[name]) for name in bench.CACHES}
        found.append(sorted(bench.CACHES[name] for name, path in caches.items() if path.exists()))
        for path in caches.values():
            path.mkdir(parents=True, exist_ok=True)
            (path / "kernel").write_text("compiled")
        times = dict.fromkeys(bench.FIELDS[2:-1], 1.0)
        return subprocess.CompletedProcess(cmd, 0, stdout=bench.RESULT + json.dumps(times) + "\n", stderr="")

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    assert bench.main(["--tiny", "--policies", "regvggt", "--cache-probe", "--no-baseline", "--csv", str(out)]) == 0
    starts = [r["start"] for r in csv.DictReader(out.open())]
    assert starts == ["cold", "cold-with-its-triton-cache", "cold-with-its-inductor-cache", "cold-with-its-cuda-cache",
                      "warm"]
    assert found == [[], ["triton"], ["inductor"], ["cuda"], ["cuda", "inductor", "triton"]]


def test_start_benchmark_warms_one_fresh_cache_per_setting_and_reports_a_failed_process(tmp_path, monkeypatch):
    bench, out = _script("bench_start"), tmp_path / "start.csv"
    folders = []

    def fake_run(cmd, env, **kwargs):  # a child that leaves a compiled kernel in its cache
        policy = cmd[cmd.index("--child") + 1]
        caches = [Path(env[name]) for name in bench.CACHES]
        first = not any(path.exists() for path in caches)  # the cold process finds nothing
        setting = env.get("REGVGGT_PRECOMPILE") or (env.get("REGVGGT_SHIPPED_KERNELS") and "unshipped")
        folders.append((policy, caches[0].parent, first, setting))
        for path in caches:
            path.mkdir(parents=True, exist_ok=True)
            (path / "kernel").write_text("compiled")
        if policy == "regvggt-compile":
            return subprocess.CompletedProcess(cmd, 1, stdout="", stderr="Traceback ...\nRuntimeError: no compiler")
        if "--record" in cmd:  # the variants the cold start compiled
            Path(cmd[cmd.index("--record") + 1]).write_text('{"triton": "3.6.0", "variants": []}')
        times = dict.fromkeys(bench.FIELDS[2:-1], 1.0)
        return subprocess.CompletedProcess(cmd, 0, stdout=bench.RESULT + json.dumps(times) + "\n", stderr="")

    monkeypatch.delenv("REGVGGT_PRECOMPILE", raising=False)
    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    assert bench.main(["--tiny", "--policies", "regvggt,regvggt-compile", "--workers", "4", "--csv", str(out)]) == 0
    starts = [(p, first, precompile) for p, _, first, precompile in folders]
    assert starts == [("regvggt", True, None), ("regvggt", False, None), ("regvggt", True, "0"),
                      ("regvggt", True, "unshipped"), ("regvggt", True, "4"),
                      ("regvggt-compile", True, None), ("regvggt-compile", False, None),
                      ("regvggt-compile", True, "0"), ("regvggt-compile", True, "unshipped"),
                      ("regvggt-compile", True, "4")]
    # the warm start shares the cold one's caches; the others start cold in folders of their own
    assert folders[0][1] == folders[1][1] and len({folders[i][1] for i in (0, 2, 3, 4, 5)}) == 5
    assert folders[5][1] == folders[6][1]
    assert not any(folder.exists() for _, folder, _, _ in folders)  # its own folders, removed after
    rows = list(csv.DictReader(out.open()))
    failed = "failed (exit 1): RuntimeError: no compiler"
    assert [(r["start"], r["status"]) for r in rows] == [
        ("cold", "ok"), ("warm", "ok"), ("cold-no-precompile", "ok"), ("cold-unshipped", "ok"),
        ("cold-4-workers", "ok"),
        ("cold", failed), ("warm", failed), ("cold-no-precompile", failed), ("cold-unshipped", failed),
        ("cold-4-workers", failed)]
    with pytest.raises(SystemExit):  # an equal-budget baseline needs a stream length: not a start setting
        bench.main(["--tiny", "--policies", "xstream", "--csv", str(out)])
