"""Reading StreamVGGT checkpoints: local files or the Hugging Face hub, strictly checked.

Accepted: a state_dict saved with ``torch.save`` (.pth / .pt / .bin) or
safetensors (.safetensors), or a dict holding it under ``"model"`` (or
``"state_dict"``); a folder holding one of those; a hub id such as
``lch01/StreamVGGT`` (needs ``huggingface_hub`` and a network or a warm
cache). The official checkpoint's ``track_head.*`` keys are dropped with a
warning that counts them; any other difference between checkpoint and model
raises ``CheckpointMismatchError`` listing the keys.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Mapping, Optional

import torch

DEFAULT_HUB_ID = "lch01/StreamVGGT"
HUB_FILENAMES = ("checkpoints.pth", "model.safetensors", "pytorch_model.bin", "model.pt")
IGNORED_PREFIXES = ("track_head.",)
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_SHOWN = 20  # keys listed per kind of mismatch


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (corrupt, truncated, wrong format)."""


class CheckpointMismatchError(ValueError):
    """A checkpoint whose keys or shapes differ from the model's.

    Attributes ``missing``, ``unexpected`` (lists of keys) and ``mismatched``
    (list of (key, checkpoint shape, model shape)).
    """

    def __init__(self, source: str, missing: list[str], unexpected: list[str], mismatched: list[tuple]):
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        lines = [f"checkpoint {source} does not match the model:"]

        def block(title, items, fmt=str):
            if items:
                shown = ", ".join(fmt(i) for i in items[:_SHOWN])
                more = f", ... ({len(items) - _SHOWN} more)" if len(items) > _SHOWN else ""
                lines.append(f"  {len(items)} {title}: {shown}{more}")

        block("missing keys (in the model, not in the checkpoint)", missing)
        block("unexpected keys (in the checkpoint, not in the model)", unexpected)
        block(
            "shape mismatches",
            mismatched,
            lambda m: f"{m[0]} (checkpoint {list(m[1])} vs model {list(m[2])})",
        )
        lines.append("  (is the config right? StreamVGGT.from_pretrained(path, config={...}) sets the sizes)")
        super().__init__("\n".join(lines))


def _unwrap(obj, source: str) -> dict[str, torch.Tensor]:
    """A checkpoint object -> its flat {name: tensor} state_dict."""
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict"):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"checkpoint {source} holds no state_dict (got {type(obj).__name__})")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"checkpoint {source} is not a state_dict: {len(bad)} entries are not tensors, e.g. {bad[:3]}")
    sd = dict(obj)
    if all(k.startswith("module.") for k in sd):  # saved from DistributedDataParallel
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a local checkpoint file -> state_dict on the CPU; ``CheckpointError`` if it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            obj = load_file(str(path), device="cpu")
        else:
            # weights_only: a checkpoint is data; unpickling arbitrary objects is not needed for a state_dict
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except ImportError as exc:
        raise ImportError(f"reading {path} needs the safetensors package: pip install safetensors") from exc
    except Exception as exc:
        raise CheckpointError(
            f"could not read checkpoint {path} (corrupt, truncated or not a torch/safetensors file): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    return _unwrap(obj, str(path))


def _from_folder(folder: Path) -> Path:
    for name in HUB_FILENAMES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p.name for p in folder.iterdir() if p.suffix in (".pth", ".pt", ".bin", ".safetensors"))
    if len(found) == 1:
        return folder / found[0]
    raise FileNotFoundError(
        f"no checkpoint in folder {folder}: expected one of {list(HUB_FILENAMES)}"
        + (f" or a single checkpoint file, found {found}" if found else "")
    )


def _download(hub_id: str) -> Path:
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as exc:
        raise ImportError(
            f"{hub_id!r} is not a local file, and loading from the Hugging Face hub needs huggingface_hub "
            "(pip install huggingface_hub); or pass the path of a downloaded checkpoint"
        ) from exc
    errors = []
    for name in HUB_FILENAMES:
        try:
            return Path(hf_hub_download(repo_id=hub_id, filename=name))
        except Exception as exc:  # missing file in the repo, offline, unknown repo ...
            errors.append(f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    raise FileNotFoundError(f"could not fetch a checkpoint of {hub_id!r} from the hub:\n  " + "\n  ".join(errors))


def resolve_checkpoint(path_or_hub_id: str | os.PathLike) -> Path:
    """A local file, a folder holding a checkpoint, or a hub id -> local checkpoint file."""
    if not isinstance(path_or_hub_id, (str, os.PathLike)):
        raise TypeError(f"path_or_hub_id must be a path or a hub id string, got {type(path_or_hub_id).__name__}")
    path = Path(path_or_hub_id)
    if path.is_file():
        return path
    if path.is_dir():
        return _from_folder(path)
    text = str(path_or_hub_id)
    if _HUB_ID.match(text) and Path(text).suffix not in (".pth", ".pt", ".bin", ".safetensors"):
        return _download(text)
    raise FileNotFoundError(f"checkpoint not found: {text} is neither a file, a folder nor a hub id (owner/name)")


def drop_ignored(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove the track head's keys, warning how many were ignored."""
    kept = {k: v for k, v in state_dict.items() if not k.startswith(IGNORED_PREFIXES)}
    dropped = len(state_dict) - len(kept)
    if dropped:
        warnings.warn(
            f"ignored {dropped} track_head.* keys of the checkpoint: the track head is not part of this model",
            stacklevel=3,
        )
    return kept


def check_compatible(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise ``CheckpointMismatchError`` unless keys and shapes equal the model's."""
    ours = model.state_dict()
    missing = sorted(k for k in ours if k not in state_dict)
    unexpected = sorted(k for k in state_dict if k not in ours)
    mismatched = sorted(
        (k, tuple(state_dict[k].shape), tuple(ours[k].shape))
        for k in ours
        if k in state_dict and tuple(state_dict[k].shape) != tuple(ours[k].shape)
    )
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(source, missing, unexpected, mismatched)


def load_pretrained(cls, path_or_hub_id=DEFAULT_HUB_ID, config: Optional[Mapping] = None):
    """Build ``cls(config)`` and load the checkpoint strictly (see module doc)."""
    path = resolve_checkpoint(path_or_hub_id)
    state_dict = drop_ignored(read_state_dict(path))
    model = cls(config)
    check_compatible(model, state_dict, str(path))
    model.load_state_dict(state_dict, strict=True)
    return model.eval()
