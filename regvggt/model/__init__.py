"""StreamVGGT model: checkpoint-compatible architecture and its streaming session."""

from .config import StreamVGGTConfig
from .loading import CheckpointError, CheckpointMismatchError
from .streamvggt import MemoryReport, StreamSession, StreamVGGT

__all__ = [
    "StreamVGGT",
    "StreamVGGTConfig",
    "StreamSession",
    "MemoryReport",
    "CheckpointError",
    "CheckpointMismatchError",
]
