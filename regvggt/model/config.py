"""Sizes of a StreamVGGT model; the defaults are the official checkpoint's."""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any, Mapping


@dataclass(frozen=True)
class StreamVGGTConfig:
    """Every size of the architecture.

    Defaults are the released StreamVGGT (``lch01/StreamVGGT``): DINOv2
    ViT-L/14 with 4 registers as patch embed, 24 frame + 24 global blocks of
    width 1024 with 16 heads, a 4-block camera trunk, DPT heads of 256
    features reading aggregator layers 4, 11, 17, 23.
    """

    img_size: int = 518  # training resolution; sets the DINOv2 pos-embed grid
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24  # frame blocks = global blocks = depth
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    dino_depth: int = 24
    dino_heads: int | None = None  # None: num_heads
    rope_freq: float = 100.0
    trunk_depth: int = 4
    camera_heads: int = 16
    camera_iterations: int = 4
    features: int = 256
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)

    def __post_init__(self):
        for name in (
            "img_size", "patch_size", "embed_dim", "depth", "num_heads", "dino_depth",
            "trunk_depth", "camera_heads", "camera_iterations", "features",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"config {name} must be a positive int, got {value!r}")
        if self.num_register_tokens < 0:
            raise ValueError(f"config num_register_tokens must be >= 0, got {self.num_register_tokens!r}")
        object.__setattr__(self, "out_channels", tuple(int(c) for c in self.out_channels))
        object.__setattr__(self, "intermediate_layer_idx", tuple(int(i) for i in self.intermediate_layer_idx))
        if self.dino_heads is None:
            object.__setattr__(self, "dino_heads", self.num_heads)
        if self.embed_dim % self.num_heads:
            raise ValueError(f"config embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})")
        if self.embed_dim % self.dino_heads:
            raise ValueError(f"config embed_dim ({self.embed_dim}) must be divisible by dino_heads ({self.dino_heads})")
        if (2 * self.embed_dim) % self.camera_heads:
            raise ValueError(
                f"config 2*embed_dim ({2 * self.embed_dim}) must be divisible by camera_heads ({self.camera_heads})"
            )
        if (self.embed_dim // self.num_heads) % 4:
            raise ValueError(
                f"config head dim embed_dim/num_heads = {self.embed_dim // self.num_heads} must be a multiple "
                "of 4 (2D RoPE rotates pairs in each half)"
            )
        if len(self.out_channels) != 4 or len(self.intermediate_layer_idx) != 4:
            raise ValueError(
                "config out_channels and intermediate_layer_idx must have 4 entries each (one per DPT level), got "
                f"{list(self.out_channels)} and {list(self.intermediate_layer_idx)}"
            )
        bad = [i for i in self.intermediate_layer_idx if not -self.depth <= i < self.depth]
        if bad:
            raise ValueError(f"config intermediate_layer_idx {bad} out of range for depth {self.depth}")
        if self.img_size % self.patch_size:
            raise ValueError(f"config img_size ({self.img_size}) must be a multiple of patch_size ({self.patch_size})")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def num_special_tokens(self) -> int:
        """Camera token + registers, placed before the patch tokens of every frame."""
        return 1 + self.num_register_tokens

    @property
    def head_layers(self) -> tuple[int, ...]:
        """Aggregator layers the heads read (0-based, non-negative): DPT levels, then the last layer."""
        layers = [i % self.depth for i in self.intermediate_layer_idx] + [self.depth - 1]
        return tuple(sorted(set(layers)))

    @classmethod
    def tiny(cls, **overrides: Any) -> "StreamVGGTConfig":
        """A few-MB model for tests, demos and CPU runs: the golden fixture's sizes.

        Width 64 with 4 heads (head dim 16; camera head dim 32), 4 frame + 4
        global blocks, a 2-block DINOv2, small DPT heads. ``overrides`` replace
        any field; with another ``depth`` the DPT heads read the official
        layers at depth 24 and the last four layers otherwise.
        """
        depth = overrides.get("depth", 4)
        layers = cls.intermediate_layer_idx if depth == 24 else tuple(max(0, depth - 4 + i) for i in range(4))
        sizes = dict(
            img_size=56, embed_dim=64, depth=4, num_heads=4, dino_depth=2, trunk_depth=4, camera_heads=4,
            features=16, out_channels=(16, 32, 64, 64), intermediate_layer_idx=layers,
        )
        return cls(**{**sizes, **overrides})

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | "StreamVGGTConfig" | None, strict: bool = False) -> "StreamVGGTConfig":
        """Build from a dict such as a fixture's ``config``; missing keys default.

        Unknown keys are ignored, or with ``strict`` raise ``ValueError``
        naming them and the closest known key (a typo would otherwise leave
        that size at its default).
        """
        if cfg is None:
            return cls()
        if isinstance(cfg, cls):
            return cfg
        if not isinstance(cfg, Mapping):
            raise TypeError(f"config must be a dict or StreamVGGTConfig, got {type(cfg).__name__}")
        known = cls.field_names()
        if strict:
            unknown = [k for k in cfg if k not in known]
            if unknown:
                raise ValueError(f"unknown config key{'s' if len(unknown) > 1 else ''}: "
                                 + "; ".join(_suggest(str(k), known) for k in unknown)
                                 + f" (known keys: {', '.join(known)})")
        return cls(**{k: v for k, v in cfg.items() if k in known})

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The config keys, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out_channels"] = list(self.out_channels)
        d["intermediate_layer_idx"] = list(self.intermediate_layer_idx)
        return d


def _suggest(key: str, known: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    return f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key)


__all__ = ["StreamVGGTConfig"]
