"""regvggt.kernels.precompile: Triton variants compiled ahead in worker processes, found by the JIT."""

import json
import os
import subprocess
import sys
import threading
import time
from contextlib import nullcontext
from pathlib import Path

import pytest
import torch

triton = pytest.importorskip("triton")
from regvggt.kernels import precompile  # noqa: E402

HERE = Path(__file__).parent


def test_precompiled_variants_are_the_jits_cache_hits(tmp_path):
    env = dict(os.environ, TRITON_INTERPRET="0")  # compile for real (for sm_90 where no GPU is here)
    caches = [str(tmp_path / name) for name in "abc"]
    done = subprocess.run([sys.executable, str(HERE / "precompile_run.py"), *caches], env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["recorded"] == 1 and not seen["cached_before"]  # one variant, each compile of it once
    assert seen["started"] == 1 and seen["failed"] == [] and seen["cached_after"]
    assert seen["jit_cache_hits"] == [True]  # the JIT's own compile loads what the worker wrote
    assert seen["launchers_built"] == 0  # and its first launch finds its launcher and the driver's module
    if hasattr(os, "fork"):  # the same from copies of the process
        assert seen["forked_failed"] == [] and seen["forked_jit_cache_hits"] == [True]
        assert seen["forked_launchers_built"] == 0
    assert seen["started_when_warm"] == 0  # a warm cache starts no worker
    assert seen["for_other_card"] == 0  # a variant recorded for another architecture is left out
    assert seen["renamed"] == [0, 1]  # no such kernel here: left out, not started
    assert seen["broken_failed"] == 1  # a worker's compile error is reported, not raised
    # shipped as the package builds it: the kernel's metadata and cubin (no launcher: built where it runs)
    assert seen["shipped_groups"] == ["_sum_relu_kernel.json"] and seen["shipped_suffixes"] == [".cubin", ".json"]
    assert seen["seeded"] == [1, 0] and seen["seeded_cached"]  # then nothing left to write
    assert seen["seeded_started_without_launchers_for"] == 0  # cached: without launchers_for no worker would start
    assert seen["seeded_started"] == 1 and seen["seeded_failed"] == []  # the worker builds its launcher
    assert seen["seeded_jit_cache_hits"] == [True] and seen["seeded_launchers_built"] == 0


def test_recording_collects_each_variant_once_and_keeps_the_previous_hook(monkeypatch):
    calls = []
    monkeypatch.setattr(triton.knobs.runtime, "jit_post_compile_hook", lambda **kw: calls.append(kw["key"]))
    previous = triton.knobs.runtime.jit_post_compile_hook
    with precompile.recording() as specs:
        for key, spec in (("a", "s1"), ("b", "s2"), ("a", "s1")):
            triton.knobs.runtime.jit_post_compile_hook(key=key, compile={"specialization_data": spec})
    assert specs == ["s1", "s2"] and calls == ["a", "b", "a"]
    assert triton.knobs.runtime.jit_post_compile_hook is previous


def test_warm_start_without_shipped_variants_asks_nothing_of_the_driver(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    monkeypatch.setattr(precompile, "read_variants", lambda: [])
    monkeypatch.setattr(precompile, "current_target", lambda: pytest.fail("the driver was asked"))
    assert precompile.warm_start("cuda").specs == []


def test_an_unknown_start_method_is_refused():
    with pytest.raises(ValueError, match="start must be 'spawn' or 'fork'"):
        precompile.Precompile([], None, 1, start="thread")


def test_nothing_starts_in_the_interpreter(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    job = precompile.precompile(["{}"])
    assert job.specs == [] and job.wait() == []


def test_variants_files_are_used_only_with_the_triton_they_were_recorded_with(tmp_path):
    path = tmp_path / "variants.json"
    assert precompile.read_variants(path) == []  # none shipped
    path.write_text(json.dumps({"triton": triton.__version__, "variants": ["s1", "s2"]}))
    assert precompile.read_variants(path) == ["s1", "s2"]
    path.write_text(json.dumps({"triton": "0.0.1", "variants": ["s1"]}))
    assert precompile.read_variants(path) == []


@pytest.fixture
def one_shipped_variant_on_sm90(monkeypatch):
    """warm_start on a stand-in GPU whose driver names sm_90, one variant shipped -> the target."""
    from triton.backends.compiler import GPUTarget

    target = GPUTarget("cuda", 90, 32)
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    monkeypatch.delenv("REGVGGT_PRECOMPILE", raising=False)
    monkeypatch.setattr(precompile, "_warm_starts", {})
    monkeypatch.setattr(precompile, "current_target", lambda: target)
    monkeypatch.setattr(torch.cuda, "device", lambda device: nullcontext())
    monkeypatch.setattr(precompile, "read_variants", lambda: ["spec"])
    monkeypatch.setattr(precompile, "seed_shipped", lambda target: set())  # no compiled kernels ship here
    return target


def started_job(record):
    """A stand-in ``precompile`` that records its call -> an empty job."""
    return lambda specs, target, start, workers, launchers_for: record.append(
        (target, start, workers, *([launchers_for] if launchers_for else []))) or precompile.Precompile([], None, 0)


def test_warm_start_runs_once_per_process_and_target(monkeypatch, one_shipped_variant_on_sm90):
    started = []
    monkeypatch.setattr(precompile, "precompile", started_job(started))
    first = precompile.warm_start("cuda")
    assert precompile.warm_start("cuda:0") is first and started == [(one_shipped_variant_on_sm90, "fork", None)]
    assert precompile.warm_start("cpu").specs == [] and len(started) == 1  # nothing to compile off CUDA


def test_warm_start_that_cannot_start_warns_and_returns_an_empty_job(monkeypatch, one_shipped_variant_on_sm90):
    def no_gpu():
        raise RuntimeError("no CUDA GPUs are available")

    monkeypatch.setattr(precompile, "current_target", no_gpu)
    with pytest.warns(UserWarning, match="compile at first launch: no CUDA GPUs"):
        job = precompile.warm_start("cuda")
    assert job.specs == [] and job.wait() == []


needs_fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")


@needs_fork
def test_forked_workers_report_every_variant(monkeypatch):
    def compile_or_fail(spec, target):  # the workers are copies: they run this
        if spec == "bad":
            raise RuntimeError("no such variant")

    monkeypatch.setattr(precompile, "_compile", compile_or_fail)
    job = precompile.Precompile(["s1", "bad", "s3", "s4"], None, workers=3, start="fork")
    assert job.wait(timeout=60) == [("bad", "RuntimeError: no such variant")]


@needs_fork
def test_a_forked_precompile_past_its_timeout_is_stopped(monkeypatch):
    monkeypatch.setattr(precompile, "_compile", lambda spec, target: time.sleep(60))
    job = precompile.Precompile(["s1", "s2"], None, workers=2, start="fork")
    started = time.monotonic()
    with pytest.raises(TimeoutError, match="2 variants not compiled in 0.5 s"):
        job.wait(timeout=0.5)
    for thread in job._threads:  # each worker was killed: its pipe closed, its process reaped
        thread.join(timeout=20)
    assert not any(t.is_alive() for t in job._threads) and time.monotonic() - started < 20


@pytest.mark.parametrize("value, workers", [("3", 3), ("", None), ("many", None)])
def test_regvggt_precompile_sets_the_workers(monkeypatch, one_shipped_variant_on_sm90, value, workers):
    started = []
    monkeypatch.setenv("REGVGGT_PRECOMPILE", value)
    monkeypatch.setattr(precompile, "precompile", started_job(started))
    with pytest.warns(UserWarning, match="REGVGGT_PRECOMPILE must be") if value == "many" else nullcontext():
        precompile.warm_start("cuda")
    assert [w for _, _, w in started] == [workers]


def test_warm_start_seeds_the_shipped_kernels_before_it_looks_for_missing_ones(monkeypatch,
                                                                                one_shipped_variant_on_sm90):
    order = []
    monkeypatch.setattr(precompile, "seed_shipped", lambda target: order.append(("seed", target)) or {"k1", "k2"})
    monkeypatch.setattr(precompile, "precompile", started_job(order))
    job = precompile.warm_start("cuda")  # the seeded variants' workers build their launchers
    assert order == [("seed", one_shipped_variant_on_sm90), (one_shipped_variant_on_sm90, "fork", None, {"k1", "k2"})]
    assert job.seeded == 2


def test_seed_shipped_for_its_target_and_not_when_turned_off(monkeypatch):
    from triton.backends.compiler import GPUTarget

    from regvggt.kernels import compiled_cache

    asked = []
    monkeypatch.setattr(compiled_cache, "seed", lambda target: asked.append(target) or {"k"})
    monkeypatch.delenv("REGVGGT_SHIPPED_KERNELS", raising=False)
    assert precompile.seed_shipped(GPUTarget("cuda", 90, 32)) == {"k"}
    assert asked == [GPUTarget("cuda", 90, 32)]  # seed leaves out kernels built for another card
    monkeypatch.setenv("REGVGGT_SHIPPED_KERNELS", "0")
    assert precompile.seed_shipped(GPUTarget("cuda", 90, 32)) == set() and len(asked) == 1

    def unwritable(target):
        raise PermissionError("read-only cache")

    monkeypatch.delenv("REGVGGT_SHIPPED_KERNELS")
    monkeypatch.setattr(compiled_cache, "seed", unwritable)
    with pytest.warns(UserWarning, match="not copied into Triton's cache: read-only cache"):
        assert precompile.seed_shipped(GPUTarget("cuda", 90, 32)) == set()


@pytest.mark.parametrize("value", ["0", "00"])
def test_regvggt_precompile_0_turns_it_off(monkeypatch, value):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    monkeypatch.setenv("REGVGGT_PRECOMPILE", value)
    monkeypatch.setattr(precompile, "_warm_starts", {})
    monkeypatch.setattr(precompile, "read_variants", lambda: pytest.fail("the variants were read"))
    assert precompile.warm_start("cuda").specs == []


def test_the_shipped_variants_name_kernels_of_this_package_with_their_parameters():
    """A kernel renamed or given other parameters leaves its shipped variants stale: record them again
    (``benchmarks/bench_start.py`` writes ``variants_regvggt.json`` from a cold start on a GPU)."""
    import importlib

    shipped = json.loads(precompile.SHIPPED.read_text())
    assert shipped["variants"], "no variants ship"
    for spec in shipped["variants"]:
        data = json.loads(spec)
        module, _, name = data["name"].rpartition(".")
        fn = getattr(importlib.import_module(module), name)
        assert list(data["signature"]) == fn.arg_names, data["name"]
        assert data["options"]["arch"] == "sm90", data["name"]  # the card it was recorded on


@needs_fork
def test_forked_workers_reaped_elsewhere_still_report(monkeypatch):
    waitpid = os.waitpid
    pids = []

    def reaped_elsewhere(pid, options):
        pids.append(pid)
        raise ChildProcessError(10, "No child processes")

    monkeypatch.setattr(precompile, "_compile", lambda spec, target: None)
    monkeypatch.setattr(os, "waitpid", reaped_elsewhere)
    job = precompile.Precompile(["s1", "s2"], None, workers=2, start="fork")
    failed = job.wait(timeout=60)
    monkeypatch.undo()
    for pid in pids:  # as the caller's handler would have
        waitpid(pid, 0)
    assert failed == [] and len(pids) == 2 and not any(t.is_alive() for t in job._threads)


@needs_fork
def test_workers_run_at_a_lower_priority_than_their_caller(monkeypatch):
    def report_niceness(spec, target):
        raise RuntimeError(f"niceness {os.nice(0)}")

    monkeypatch.setattr(precompile, "_compile", report_niceness)
    (_, why), = precompile.Precompile(["s1"], None, workers=1, start="fork").wait(timeout=60)
    assert why == f"RuntimeError: niceness {min(19, os.nice(0) + precompile.WORKER_NICENESS)}"


@pytest.mark.parametrize("cpus, local, workers", [(16, None, 15), (64, None, 16), (16, "4", 3), (2, "8", 1),
                                                  (None, "x", 1)])
def test_the_default_workers_share_the_cpus_among_a_hosts_ranks(monkeypatch, cpus, local, workers):
    monkeypatch.setattr(os, "cpu_count", lambda: cpus)
    if local is None:
        monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    else:
        monkeypatch.setenv("LOCAL_WORLD_SIZE", local)
    assert precompile.default_workers() == workers


def test_the_installation_hash_runs_once_beside_the_caller_and_precompile_waits_for_it(monkeypatch):
    import triton.runtime.cache as cache
    from triton.backends.compiler import GPUTarget

    release, hashed_on = threading.Event(), []

    def slow_key():
        hashed_on.append(threading.current_thread().name)
        release.wait(20)

    monkeypatch.setattr(cache, "triton_key", slow_key)
    monkeypatch.setattr(precompile, "_hashing", None)
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    precompile.hash_triton_installation()
    precompile.hash_triton_installation()  # once per process
    hashing_when_checked = []
    monkeypatch.setattr(precompile, "cache_key", lambda spec, target: hashing_when_checked.append(
        precompile._hashing.is_alive()) or ("key", "metadata.json"))
    monkeypatch.setattr(precompile, "_in_cache", lambda key, metadata: True)
    threading.Timer(0.3, release.set).start()
    job = precompile.precompile([json.dumps({"options": {}})], target=GPUTarget("cuda", 90, 32))
    assert hashed_on == ["regvggt-triton-key"] and hashing_when_checked == [False] and job.specs == []


@pytest.mark.parametrize("has_cuda, env, started", [(True, None, True), (True, "0", False), (False, None, False)])
def test_a_model_starts_the_installation_hash_where_torch_has_cuda(monkeypatch, has_cuda, env, started):
    from regvggt.model.config import StreamVGGTConfig
    from regvggt.model.streamvggt import StreamVGGT

    calls = []
    monkeypatch.setattr(torch.cuda, "_is_compiled", lambda: has_cuda)
    monkeypatch.setattr(precompile, "hash_triton_installation", lambda: calls.append(1))
    monkeypatch.delenv("REGVGGT_PRECOMPILE", raising=False)
    if env is not None:
        monkeypatch.setenv("REGVGGT_PRECOMPILE", env)
    StreamVGGT(StreamVGGTConfig.tiny())
    assert calls == ([1] if started else [])


def test_info_reports_the_shipped_variants_and_whether_streams_precompile_them(monkeypatch, tmp_path):
    from regvggt.app import info

    shipped = json.loads(precompile.SHIPPED.read_text())
    monkeypatch.delenv("REGVGGT_PRECOMPILE", raising=False)
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    lines = info._precompile_lines()
    assert lines[0].startswith(f"shipped Triton variants: {len(shipped['variants'])} for Triton {shipped['triton']}")
    assert lines[1].startswith("  compiled with the package: ")
    assert "precompiled when a CUDA stream opens: in " in lines[2]
    monkeypatch.setenv("REGVGGT_PRECOMPILE", "0")
    assert info._precompile_lines()[2].endswith("no (REGVGGT_PRECOMPILE=0)")
    other = tmp_path / "variants.json"  # recorded with another Triton: not used
    other.write_text(json.dumps({"triton": "0.0.1", "variants": shipped["variants"][:2]}))
    monkeypatch.setattr(precompile, "SHIPPED", other)
    assert info._precompile_lines()[0].endswith(f"not used with Triton {triton.__version__} (launches compile their own)")
    assert "shipped Triton variants" in info.report()


def test_info_says_whether_the_compiled_kernels_are_used(monkeypatch):
    from regvggt.app import info
    from regvggt.kernels import compiled_cache

    index = {"triton": "3.6.0", "target": ["cuda", 90, 32], "entries": [{}] * 3}
    monkeypatch.delenv("REGVGGT_SHIPPED_KERNELS", raising=False)
    monkeypatch.setattr(compiled_cache, "read_index", lambda: None)
    assert "none (built without Triton" in info._compiled_line()
    monkeypatch.setattr(compiled_cache, "read_index", lambda: dict(index, installation="0" * 64))
    assert info._compiled_line() == ("  compiled with the package: 3 kernels for sm90, Triton 3.6.0; not used: "
                                     "this Triton installation is not the one that built them")
    mine = compiled_cache.installation_hash()
    monkeypatch.setattr(compiled_cache, "read_index", lambda: dict(index, installation=mine))
    assert info._compiled_line().endswith("; copied into Triton's cache when a stream opens")
    monkeypatch.setenv("REGVGGT_SHIPPED_KERNELS", "0")
    assert info._compiled_line().endswith("; not used (REGVGGT_SHIPPED_KERNELS=0)")
