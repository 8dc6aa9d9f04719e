"""Test setup: Triton runs on CPU tensors through its interpreter when no GPU is visible.

TRITON_INTERPRET must be set before triton is first imported, hence here.
"""

import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.fixture
def device() -> torch.device:
    return DEVICE


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny model tensors: OpenMP fan-out costs more than it saves, badly so on a loaded machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory):
    """A tiny checkpoint, a plain state_dict (no config inside), and its config JSON: (path.pth, path.json)."""
    import json

    from regvggt.model import StreamVGGT, StreamVGGTConfig

    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    torch.save(StreamVGGT.from_config(StreamVGGTConfig.tiny()).state_dict(), d / "tiny.pth")
    (d / "tiny.json").write_text(json.dumps(StreamVGGTConfig.tiny().to_dict()))
    return str(d / "tiny.pth"), str(d / "tiny.json")
