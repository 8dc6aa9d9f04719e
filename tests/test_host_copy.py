"""to_host: GPU tensors copied to pageable CPU memory through pinned chunks, bit for bit."""

import pytest
import torch

from regvggt.model.host_copy import to_host


def random_tensors(device):
    """Odd sizes and dtypes, one non-contiguous, one 0-dim, one empty; float bits drawn at random
    (NaN payloads and infinities among them), so only an exact copy compares equal."""
    bits = torch.randint(-2**31, 2**31 - 1, (1000, 37), dtype=torch.int32, device=device)
    return [
        bits.view(torch.float32),
        torch.randint(-2**15, 2**15 - 1, (3, 5, 7), dtype=torch.int16, device=device).view(torch.bfloat16),
        torch.randn(64, 48, dtype=torch.float64, device=device).t(),  # non-contiguous
        torch.tensor(3.5, device=device),
        torch.empty(0, 4, device=device),
        torch.rand(9, device=device) > 0.5,
        torch.randn(4096 * 3 + 5, device=device),
    ]


def check_copies(tensors, copies):
    assert len(copies) == len(tensors)
    for t, c in zip(tensors, copies):
        assert c.device.type == "cpu" and c.shape == t.shape and c.dtype == t.dtype and not c.is_pinned()
        as_bits = (lambda x: x.contiguous().view(torch.uint8)) if t.numel() and t.dim() else (lambda x: x)
        assert torch.equal(as_bits(c), as_bits(t.cpu()))


def test_cpu_tensors_are_copied_not_aliased():
    tensors = random_tensors("cpu")
    copies = to_host(tensors)
    check_copies(tensors, copies)
    tensors[0].zero_()
    assert copies[0].view(torch.int32).ne(0).any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("chunk_bytes", [1000, 4096, 64 << 20])  # tensors split over chunks; one chunk each
def test_cuda_tensors_are_copied_bit_for_bit(chunk_bytes):
    tensors = random_tensors("cuda")
    copies = to_host(tensors, chunk_bytes=chunk_bytes)
    check_copies(tensors, copies)


def test_nothing_to_copy():
    assert to_host([]) == []
