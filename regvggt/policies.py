"""Memory policies; they live in ``regvggt.memory`` (this name is kept for existing imports)."""

from .memory import *  # noqa: F401,F403
from .memory import __all__  # noqa: F401
