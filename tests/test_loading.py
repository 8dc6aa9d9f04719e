"""StreamVGGT.from_pretrained: strict loading from local files, and each error it reports."""

import argparse
import sys
import time

import pytest
import torch
from safetensors.torch import save_file

from regvggt.model import CheckpointError, CheckpointMismatchError, StreamVGGT, StreamVGGTConfig, loading

TINY = StreamVGGTConfig.tiny(img_size=28, depth=2).to_dict()


@pytest.fixture(scope="module")
def source():
    torch.manual_seed(0)
    return StreamVGGT.from_config(TINY)


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


@pytest.mark.parametrize("suffix", [".pt", ".pth"])
def test_torch_file_strict(tmp_path, source, suffix):
    path = tmp_path / f"ckpt{suffix}"
    torch.save(source.state_dict(), path)
    _same_weights(StreamVGGT.from_pretrained(str(path), config=TINY), source)


def test_model_key_wrapper(tmp_path, source):
    path = tmp_path / "ckpt.pth"
    torch.save({"model": source.state_dict(), "epoch": 3}, path)
    _same_weights(StreamVGGT.from_pretrained(path, config=TINY), source)


def test_safetensors_strict(tmp_path, source):
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(path))
    _same_weights(StreamVGGT.from_pretrained(str(path), config=TINY), source)


def test_folder(tmp_path, source):
    torch.save(source.state_dict(), tmp_path / "checkpoints.pth")
    _same_weights(StreamVGGT.from_pretrained(tmp_path, config=TINY), source)


def test_track_head_is_reported(tmp_path, source):
    sd = dict(source.state_dict())
    sd["track_head.fnet.weight"] = torch.zeros(3)
    sd["track_head.tracker.bias"] = torch.zeros(2)
    path = tmp_path / "ckpt.pth"
    torch.save(sd, path)
    with pytest.warns(UserWarning, match=r"ignored 2 track_head\.\* keys"):
        model = StreamVGGT.from_pretrained(path, config=TINY)
    _same_weights(model, source)


def test_missing_key(tmp_path, source):
    sd = dict(source.state_dict())
    del sd["camera_head.embed_pose.bias"]
    path = tmp_path / "ckpt.pth"
    torch.save(sd, path)
    with pytest.raises(CheckpointMismatchError, match=r"1 missing keys .*camera_head\.embed_pose\.bias") as info:
        StreamVGGT.from_pretrained(path, config=TINY)
    assert info.value.missing == ["camera_head.embed_pose.bias"]
    assert str(path) in str(info.value)


def test_unexpected_key(tmp_path, source):
    sd = dict(source.state_dict())
    sd["aggregator.extra.weight"] = torch.zeros(1)
    path = tmp_path / "ckpt.pth"
    torch.save(sd, path)
    with pytest.raises(CheckpointMismatchError, match=r"1 unexpected keys .*aggregator\.extra\.weight") as info:
        StreamVGGT.from_pretrained(path, config=TINY)
    assert info.value.unexpected == ["aggregator.extra.weight"]


def test_shape_mismatch(tmp_path, source):
    path = tmp_path / "ckpt.pth"
    torch.save(source.state_dict(), path)
    with pytest.raises(CheckpointMismatchError, match=r"shape mismatches: .*camera_token \(checkpoint \[1, 2, 1, 64\] vs model \[1, 2, 1, 32\]\)"):
        StreamVGGT.from_pretrained(path, config={**TINY, "embed_dim": 32})


def test_wrong_config_lists_every_kind(tmp_path, source):
    path = tmp_path / "ckpt.pth"
    torch.save(source.state_dict(), path)
    with pytest.raises(CheckpointMismatchError, match=r"(?s)missing keys.*shape mismatches.*more\)") as info:
        StreamVGGT.from_pretrained(path, config={**TINY, "depth": 3, "features": 8})
    assert "aggregator.global_blocks.2.attn.qkv.weight" in info.value.missing
    assert len(info.value.mismatched) > 20  # listed up to 20, then counted


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_corrupt_file(tmp_path, source, suffix):
    path = tmp_path / f"broken{suffix}"
    good = tmp_path / f"good{suffix}"
    if suffix == ".pth":
        torch.save(source.state_dict(), good)
    else:
        save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(good))
    path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # truncated
    with pytest.raises(CheckpointError, match=rf"could not read checkpoint .*broken\{suffix}"):
        StreamVGGT.from_pretrained(path, config=TINY)


def test_not_a_state_dict(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError, match=r"holds no state_dict"):
        StreamVGGT.from_pretrained(path, config=TINY)


def test_missing_path():
    with pytest.raises(FileNotFoundError, match=r"checkpoint not found: /no/such/file\.pth"):
        StreamVGGT.from_pretrained("/no/such/file.pth", config=TINY)


def test_hub_without_huggingface_hub(monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # import fails
    with pytest.raises(ImportError, match=r"needs huggingface_hub"):
        StreamVGGT.from_pretrained("someone/some-model", config=TINY)


# --------------------------------------------------------------------------- sizes carried, formats, shapes first

TINY_FULL = StreamVGGTConfig.tiny().to_dict()  # width 64: the official model's camera token is 1024 wide


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "tiny.pth"
    torch.manual_seed(0)
    torch.save(StreamVGGT.from_config(TINY_FULL).state_dict(), path)
    return str(path)


def test_library_reads_a_carried_config(tmp_path):
    torch.manual_seed(1)
    cfg = StreamVGGTConfig.tiny(depth=2, img_size=28)
    model = StreamVGGT.from_config(cfg)
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, tmp_path / "c.pt")
    loaded = StreamVGGT.from_pretrained(tmp_path / "c.pt")
    assert loaded.config == cfg
    sd = model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in loaded.state_dict().items())
    with pytest.warns(UserWarning, match=r"differs from the one checkpoint .* camera_iterations 3"):
        StreamVGGT.from_pretrained(tmp_path / "c.pt", config=cfg.to_dict() | {"camera_iterations": 3})


def test_pickle_garbage_and_pickled_objects(tmp_path):
    # starts like a pickle (0x80) but is not one; and a real pickle holding a non-tensor object
    (tmp_path / "bad.pt").write_bytes(b"\x80\x02" + bytes(range(200)))
    with pytest.raises(CheckpointError, match=r"bad\.pt: the file is corrupt or truncated") as e:
        loading.read_checkpoint(tmp_path / "bad.pt")
    assert "weights_only" not in str(e.value)
    torch.save({"model": {"w": torch.zeros(1)}, "args": argparse.Namespace(lr=1)}, tmp_path / "ns.pt")
    with pytest.raises(CheckpointError, match=r"ns\.pt holds Python objects besides tensors \(argparse\.Namespace\)") as e:
        loading.read_checkpoint(tmp_path / "ns.pt")
    assert "weights_only" not in str(e.value)


def test_sniff_format(tmp_path):
    torch.save({"a": torch.ones(2)}, tmp_path / "x.safetensors")  # a torch file whatever its name
    save_file({"a": torch.ones(2)}, str(tmp_path / "y.pth"))
    assert loading.sniff_format(tmp_path / "x.safetensors") == "torch"
    assert loading.sniff_format(tmp_path / "y.pth") == "safetensors"
    assert torch.equal(loading.read_state_dict(tmp_path / "y.pth")["a"], torch.ones(2))


def test_mismatch_reported_before_the_model_is_built(tmp_path, monkeypatch, tiny_ckpt):
    built = []
    real_init = StreamVGGT.__init__

    def init(self, config=None):
        built.append(str(torch.get_default_device()))
        real_init(self, config)

    monkeypatch.setattr(StreamVGGT, "__init__", init)
    t0 = time.perf_counter()
    # no config: the official 1.2B-parameter sizes against a tiny checkpoint
    with pytest.raises(CheckpointMismatchError) as e:
        StreamVGGT.from_pretrained(tiny_ckpt)
    assert built == ["meta"]  # only the allocation-free model was built
    assert time.perf_counter() - t0 < 15
    msg = str(e.value)
    assert "aggregator.camera_token (checkpoint [1, 2, 1, 64] vs model [1, 2, 1, 1024])" in msg
    built.clear()
    assert isinstance(StreamVGGT.from_pretrained(tiny_ckpt, config=TINY_FULL), StreamVGGT)
    assert built == ["meta", "cpu"]


def test_hub_probe_fails_fast():
    t0 = time.perf_counter()
    reason = loading.hub_unreachable("http://127.0.0.1:9", timeout=2.0)
    assert reason is not None and "127.0.0.1:9" in reason
    assert time.perf_counter() - t0 < 3
