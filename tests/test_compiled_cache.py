"""regvggt.kernels.compiled_cache: the shipped cache entries, copied into Triton's cache only where they fit.

The end-to-end path (compiled as the package builds it, seeded into an empty cache, found there by the JIT with
its launcher) runs in ``precompile_run.py`` (``test_precompile.py``); these check what ``seed`` writes and skips.
"""

import json
import sysconfig

import pytest

pytest.importorskip("triton")
from triton.runtime.cache import get_cache_manager  # noqa: E402

from regvggt.kernels import compiled_cache  # noqa: E402

SUFFIX = sysconfig.get_config_var("EXT_SUFFIX")
KERNEL, MODULE = "ab" * 32, "cd" * 32  # cache keys (hex; Triton names their folders by the base32)


def shipped(tmp_path, installation=None, ext_suffix=SUFFIX):
    """A shipped folder: one kernel (metadata, cubin) and one module entry (this Python's and another's)."""
    folder = tmp_path / "compiled"
    (folder / "K").mkdir(parents=True)
    (folder / "K" / "_k.json").write_text(json.dumps({"name": "_k"}))
    (folder / "K" / "_k.cubin").write_bytes(b"\x7fELF cubin")
    (folder / "M").mkdir()
    (folder / "M" / f"__triton_launcher{ext_suffix}").write_bytes(b"launcher")
    (folder / "M" / "__triton_launcher.cpython-39-x86_64-linux-gnu.so").write_bytes(b"old python's")
    index = {"triton": "3.6.0", "installation": installation or compiled_cache.installation_hash(),
             "ext_suffix": ext_suffix, "target": ["cuda", 90, 32],
             "entries": [{"key": KERNEL, "folder": "K", "files": ["_k.cubin", "_k.json"], "group": "_k.json"},
                         {"key": MODULE, "folder": "M", "files": sorted(p.name for p in (folder / "M").iterdir()),
                          "group": None}]}
    (folder / "index.json").write_text(json.dumps(index))
    return folder


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "triton-cache"
    monkeypatch.setenv("TRITON_CACHE_DIR", str(folder))
    return folder


def test_seeded_entries_are_where_the_jit_looks(tmp_path, cache):
    folder = shipped(tmp_path)
    assert compiled_cache.seed(folder) == 2
    kernel, module = get_cache_manager(KERNEL), get_cache_manager(MODULE)
    group = kernel.get_group("_k.json")  # the lookup compile() makes
    assert sorted(group) == ["_k.cubin", "_k.json"]
    assert all(path.startswith(str(cache)) for path in group.values())  # the group names this cache's copies
    assert open(group["_k.cubin"], "rb").read() == b"\x7fELF cubin"
    assert open(module.get_file(f"__triton_launcher{SUFFIX}"), "rb").read() == b"launcher"
    assert module.get_file("__triton_launcher.cpython-39-x86_64-linux-gnu.so") is None  # another Python's
    assert compiled_cache.seed(folder) == 0  # all there


def test_another_installations_entries_are_not_copied(tmp_path, cache):
    assert compiled_cache.seed(shipped(tmp_path, installation="0" * 64)) == 0
    assert not cache.exists() or not any(cache.iterdir())


def test_modules_built_for_another_python_are_left_out(tmp_path, cache):
    assert compiled_cache.seed(shipped(tmp_path, ext_suffix=".cpython-39-x86_64-linux-gnu.so")) == 1  # the kernel
    assert get_cache_manager(MODULE).get_file(f"__triton_launcher{SUFFIX}") is None
    assert get_cache_manager(KERNEL).get_group("_k.json") is not None


def test_what_the_cache_holds_is_not_overwritten(tmp_path, cache):
    mine = get_cache_manager(MODULE).put(b"built here", f"__triton_launcher{SUFFIX}")
    assert compiled_cache.seed(shipped(tmp_path)) == 1  # the kernel only
    assert open(mine, "rb").read() == b"built here"


def test_no_shipped_folder_seeds_nothing(tmp_path, cache):
    assert compiled_cache.read_index(tmp_path / "none") is None
    assert compiled_cache.seed(tmp_path / "none") == 0


def test_build_never_replaces_a_folder_it_did_not_write(tmp_path):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("keep")
    with pytest.raises(RuntimeError, match="not a shipped kernel cache"):
        compiled_cache.build(theirs, [], None)
    assert (theirs / "notes.txt").read_text() == "keep"
