"""Golden fixture: the official StreamVGGT's outputs at a tiny size, float64, full KV cache.

The model is built from the fixture's config, loaded strictly from its
(official-named) state_dict and streamed frame by frame with FullCache().
"""

import pytest
import torch

import regvggt
from regvggt.model import StreamVGGT

from helpers import GOLDEN_OUTPUTS, assert_matches_golden, golden_model, load_golden

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fixture():
    return load_golden("streamvggt_tiny_s0.pt")


@pytest.fixture(scope="module")
def streamed(fixture):
    session = golden_model(fixture).stream(policy=regvggt.FullCache(), dtype=torch.float64)
    return [session.step(img, return_tokens=True) for img in fixture["images"]]


def test_state_dict_matches_checkpoint_layout(fixture):
    model = StreamVGGT.from_config(fixture["config"])
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in fixture["state_dict"].items()}
    assert ours == theirs


@pytest.mark.parametrize("name", GOLDEN_OUTPUTS)
def test_every_frame_matches_official(fixture, streamed, name):
    assert len(streamed) == len(fixture["outputs"]) == fixture["images"].shape[0]
    for t, (pred, ref) in enumerate(zip(streamed, fixture["outputs"])):
        assert_matches_golden(pred, ref, name, t)


def test_camera_outputs_are_consistent(streamed, fixture):
    h, w = fixture["images"].shape[-2:]
    pred = streamed[-1]
    assert pred["extrinsic"].shape == (1, 3, 4) and pred["intrinsic"].shape == (1, 3, 3)
    rot = pred["extrinsic"][0, :, :3]
    torch.testing.assert_close(rot @ rot.T, torch.eye(3, dtype=rot.dtype), atol=1e-10, rtol=0)
    k = pred["intrinsic"][0]
    fov_h, fov_w = pred["pose_enc"][0, 7], pred["pose_enc"][0, 8]
    torch.testing.assert_close(k[1, 1], (h / 2) / torch.tan(fov_h / 2))
    torch.testing.assert_close(k[0, 0], (w / 2) / torch.tan(fov_w / 2))
    assert (k[0, 2].item(), k[1, 2].item(), k[2, 2].item()) == (w / 2, h / 2, 1.0)
