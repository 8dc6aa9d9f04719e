"""What ``reconstruct`` and ``demo`` both set up: device, dtype, model sizes, the RegVGGT policy."""

from __future__ import annotations

import json
import os

import torch

from ..memory import RegVGGT, regulated_layers_for
from ..model.config import StreamVGGTConfig
from .errors import InputError, info

OFFICIAL_DEPTH = 24  # global layers of the released model; RegVGGT's default layers 10..16 are for it

_DTYPES = {"float32": "float32", "fp32": "float32", "bfloat16": "bfloat16", "bf16": "bfloat16",
           "float16": "float16", "fp16": "float16", "float64": "float64"}


def resolve_device(name: str):
    """``auto`` -> the current CUDA device, else the CPU (said once); an unusable explicit device is an error."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        info("no GPU found (torch.cuda.is_available() is False): running on CPU, which is slow")
        return torch.device("cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"--device: not a device: {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: no CUDA GPU is visible (use --device cpu or auto)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) visible")
    elif dev.type != "cpu":
        raise InputError(f"--device {name}: only cpu and cuda devices are supported")
    return dev


def resolve_dtype(name: str, device):
    """``auto`` -> bfloat16 on a GPU that has it (float16 otherwise), float32 on the CPU."""
    if name == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    if name not in _DTYPES:
        raise InputError(f"--dtype: unknown dtype {name!r} (auto, float32, bfloat16, float16)")
    return getattr(torch, _DTYPES[name])


def dtype_name(dtype) -> str:
    """``torch.bfloat16`` -> ``"bfloat16"``."""
    return str(dtype).replace("torch.", "")


def load_config_arg(value: str | None) -> dict | None:
    """``--config``: a JSON file or an inline JSON object of model sizes (or ``{"config": {...}}``)."""
    if value is None:
        return None
    try:
        if os.path.isfile(value):
            with open(value, encoding="utf-8") as f:
                cfg = json.load(f)
        else:
            cfg = json.loads(value)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"--config: not a JSON file or JSON object: {value!r} ({e})") from None
    if not isinstance(cfg, dict):
        raise InputError(f"--config must be a JSON object, got {type(cfg).__name__}")
    cfg = cfg["config"] if isinstance(cfg.get("config"), dict) else cfg
    try:  # strict here: a misspelt size would silently stay at its default
        StreamVGGTConfig.from_dict(cfg, strict=True)
    except (TypeError, ValueError) as e:
        where = value if os.path.isfile(value) else (value if len(value) <= 60 else value[:57] + "...")
        raise InputError(f"--config {where}: {e}") from None
    return cfg


def model_config(model) -> dict:
    """The sizes of a ``StreamVGGT`` as a plain dict."""
    return model.config.to_dict()


def tokens_per_frame(cfg: dict, width: int, height: int) -> int:
    """Tokens of one preprocessed ``width x height`` frame: camera token + registers + the patch grid."""
    p = int(cfg.get("patch_size", 14))
    return 1 + int(cfg.get("num_register_tokens", 4)) + (height // p) * (width // p)


def make_regvggt(retention: float, depth: int = OFFICIAL_DEPTH, query_stride: int | None = None) -> RegVGGT:
    """The RegVGGT policy for a model of ``depth`` global layers.

    The official depth uses the policy's default layers; any other depth
    regulates the same fraction of its layers (``regulated_layers_for``),
    since the default layers would not exist or would warn.
    """
    kwargs = {"retention": retention}
    if depth != OFFICIAL_DEPTH:
        kwargs["regulated_layers"] = regulated_layers_for(depth)
    if query_stride is not None:
        kwargs["query_stride"] = query_stride
    try:
        return RegVGGT(**kwargs)
    except (TypeError, ValueError) as e:
        raise InputError(f"RegVGGT policy: {e}") from None
