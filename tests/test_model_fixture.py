"""Golden fixture: the official StreamVGGT's outputs at a tiny size, float64, full KV cache.

The model is built from the fixture's config, loaded strictly from its
(official-named) state_dict and streamed frame by frame with FullCache().
"""

import os
from pathlib import Path

import pytest
import torch

import regvggt
from regvggt.model import StreamVGGT

_NAME = "streamvggt_tiny_s0.pt"
_CANDIDATES = [
    Path(__file__).resolve().parent / "data" / _NAME,  # the copy kept with the tests
    Path(os.environ.get("REGVGGT_FIXTURES", "/nonexistent")) / _NAME,
]
FIXTURE = next((p for p in _CANDIDATES if p.exists()), _CANDIDATES[0])

RTOL = 1e-6


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fixture():
    if not FIXTURE.exists():
        if os.environ.get("CI"):  # the golden comparison is the model's proof: CI never skips it
            pytest.fail(f"golden fixture not found: {FIXTURE}")
        pytest.skip(f"fixture not found: {FIXTURE}")
    return torch.load(FIXTURE, weights_only=False)


@pytest.fixture(scope="module")
def streamed(fixture):
    model = StreamVGGT.from_config(fixture["config"])
    model.load_state_dict(fixture["state_dict"], strict=True)
    session = model.stream(policy=regvggt.FullCache(), dtype=torch.float64)
    return [session.step(img, return_tokens=True) for img in fixture["images"]]


def _ours(pred: dict, name: str) -> torch.Tensor:
    if name == "pose_enc":
        return pred["pose_enc"][0]
    if name == "depth":  # the official head keeps a trailing channel: (H, W, 1)
        return pred["depth"][0][..., None]
    return pred[name][0]


def test_state_dict_matches_checkpoint_layout(fixture):
    model = StreamVGGT.from_config(fixture["config"])
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in fixture["state_dict"].items()}
    assert ours == theirs


@pytest.mark.parametrize("name", ["pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "last_tokens"])
def test_every_frame_matches_official(fixture, streamed, name):
    assert len(streamed) == len(fixture["outputs"]) == fixture["images"].shape[0]
    for t, (pred, ref) in enumerate(zip(streamed, fixture["outputs"])):
        ours, theirs = _ours(pred, name), ref[name]
        assert ours.dtype == torch.float64
        assert ours.shape == theirs.shape, f"frame {t} {name}: shape {tuple(ours.shape)} vs {tuple(theirs.shape)}"
        err = (ours - theirs).abs()
        bound = RTOL * theirs.abs() + 1e-12 * theirs.abs().max()
        worst = (err / theirs.abs().max()).max().item()
        assert bool((err <= bound).all()), f"frame {t} {name}: max error {worst:.3e} relative to max |ref|"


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
