"""regvggt.kernels.compiled_cache: the shipped kernels, copied into Triton's cache only where they fit.

The end-to-end path (compiled as the package builds it, seeded into an empty cache, its launcher built by a
worker, found there by the JIT) runs in ``precompile_run.py`` (``test_precompile.py``); these check what
``seed`` writes and skips.
"""

import json

import pytest

pytest.importorskip("triton")
from triton.runtime.cache import get_cache_manager  # noqa: E402

from regvggt.kernels import compiled_cache  # noqa: E402

KEYS = ("ab" * 32, "cd" * 32)  # cache keys (hex; Triton names their folders by the base32)


def shipped(tmp_path, installation=None):
    """A shipped folder of two kernels (metadata, cubin)."""
    folder = tmp_path / "compiled"
    entries = []
    for i, key in enumerate(KEYS):
        (folder / f"F{i}").mkdir(parents=True)
        (folder / f"F{i}" / f"_k{i}.json").write_text(json.dumps({"name": f"_k{i}"}))
        (folder / f"F{i}" / f"_k{i}.cubin").write_bytes(b"\x7fELF cubin %d" % i)
        files = [f"_k{i}.cubin", f"_k{i}.json"]
        entries.append({"key": key, "folder": f"F{i}", "group": f"_k{i}.json", "files": files})
    index = {"triton": "3.6.0", "installation": installation or compiled_cache.installation_hash(),
             "target": ["cuda", 90, 32], "entries": entries}
    (folder / "index.json").write_text(json.dumps(index))
    return folder


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "triton-cache"
    monkeypatch.setenv("TRITON_CACHE_DIR", str(folder))
    return folder


def test_seeded_kernels_are_where_the_jit_looks(tmp_path, cache):
    folder = shipped(tmp_path)
    assert compiled_cache.seed(folder) == set(KEYS)
    for i, key in enumerate(KEYS):
        group = get_cache_manager(key).get_group(f"_k{i}.json")  # the lookup compile() makes
        assert sorted(group) == [f"_k{i}.cubin", f"_k{i}.json"]
        assert all(path.startswith(str(cache)) for path in group.values())  # the group names this cache's copies
        assert open(group[f"_k{i}.cubin"], "rb").read() == b"\x7fELF cubin %d" % i
    assert compiled_cache.seed(folder) == set()  # all there


def test_kernels_built_for_another_card_are_not_copied(tmp_path, cache):
    from triton.backends.compiler import GPUTarget

    folder = shipped(tmp_path)
    assert compiled_cache.seed(folder, target=GPUTarget("cuda", 80, 32)) == set()
    assert compiled_cache.seed(folder, target=GPUTarget("cuda", 90, 32)) == set(KEYS)


def test_another_installations_kernels_are_not_copied(tmp_path, cache):
    assert compiled_cache.seed(shipped(tmp_path, installation="0" * 64)) == set()
    assert not cache.exists() or not any(cache.iterdir())


def test_what_the_cache_holds_is_not_overwritten(tmp_path, cache):
    manager = get_cache_manager(KEYS[0])
    mine = manager.put(b"compiled here", "_k0.cubin")
    manager.put_group("_k0.json", {"_k0.json": manager.put("{}", "_k0.json", binary=False), "_k0.cubin": mine})
    assert compiled_cache.seed(shipped(tmp_path)) == {KEYS[1]}
    assert open(mine, "rb").read() == b"compiled here"


def test_no_shipped_folder_seeds_nothing(tmp_path, cache):
    assert compiled_cache.read_index(tmp_path / "none") is None
    assert compiled_cache.seed(tmp_path / "none") == set()


def test_build_never_replaces_a_folder_it_did_not_write(tmp_path):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("keep")
    with pytest.raises(RuntimeError, match="not a shipped kernel cache"):
        compiled_cache.build(theirs, [], None)
    assert (theirs / "notes.txt").read_text() == "keep"
