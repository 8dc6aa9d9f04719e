"""StreamVGGT.from_pretrained: strict loading from local files, and each error it reports."""

import sys

import pytest
import torch
from safetensors.torch import save_file

from regvggt.model import CheckpointError, CheckpointMismatchError, StreamVGGT, StreamVGGTConfig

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
