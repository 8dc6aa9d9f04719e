"""Reading StreamVGGT checkpoints: local files or the Hugging Face hub, strictly checked.

Accepted: a state_dict saved with ``torch.save`` (.pth / .pt / .bin) or
safetensors (.safetensors), or a dict holding it under ``"model"`` (or
``"state_dict"``), optionally with the model sizes under ``"config"`` (a
safetensors file: a ``"config"`` JSON entry in its metadata); a folder
holding one of those; a hub id such as ``lch01/StreamVGGT`` (needs
``huggingface_hub`` and a network or a warm cache).

The file's format is read from its first bytes, so an empty or foreign file
is named as such. Its keys and shapes are checked against the model's
before the model is built (the sizes come from a ``meta``-device model, which
allocates nothing): any difference raises ``CheckpointMismatchError`` listing
the keys at once. The official checkpoint's ``track_head.*`` keys are
dropped with a warning that counts them.
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import urllib.parse
import urllib.request
import warnings
from pathlib import Path
from typing import Mapping, Optional

import torch

from .config import StreamVGGTConfig

DEFAULT_HUB_ID = "lch01/StreamVGGT"
HUB_FILENAMES = ("checkpoints.pth", "model.safetensors", "pytorch_model.bin", "model.pt")
HUB_PROBE_TIMEOUT = 3.0  # seconds to reach the hub (or the proxy) before it counts as unreachable
IGNORED_PREFIXES = ("track_head.",)
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_SHOWN = 20  # keys listed per kind of mismatch
# torch.load(weights_only=True) before 2.6 can run code from a crafted file (CVE-2025-32434)
SAFE_PICKLE_TORCH = (2, 6)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (empty, corrupt, truncated, wrong format)."""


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


# --------------------------------------------------------------------------- reading a file


def _unwrap(obj, source: str) -> tuple[dict[str, torch.Tensor], Optional[dict]]:
    """A checkpoint object -> its flat {name: tensor} state_dict and the config it carries (or None)."""
    config = None
    if isinstance(obj, Mapping):
        if isinstance(obj.get("config"), Mapping):
            config = dict(obj["config"])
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
    return sd, config


def sniff_format(path: str | os.PathLike) -> str:
    """``"torch"`` or ``"safetensors"`` from a file's first bytes; ``CheckpointError`` for anything else.

    ``torch.save`` writes a zip archive (``PK``) or, in its legacy format, a
    pickle (``0x80``); a safetensors file starts with the 8-byte length of
    its JSON header, then ``{``.
    """
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"checkpoint {path} is an empty file (0 bytes): an interrupted download or copy?")
    with open(path, "rb") as f:
        head = f.read(9)
    if head.startswith(b"PK\x03\x04") or head[:1] == b"\x80":
        return "torch"
    if len(head) == 9 and head[8:9] == b"{" and 0 < int.from_bytes(head[:8], "little") <= size - 8:
        return "safetensors"
    raise CheckpointError(
        f"{path} is not a PyTorch/safetensors checkpoint: it starts with bytes {head[:8].hex(' ')} "
        f"({size} bytes in all), while torch.save files start with 'PK' or 0x80 and safetensors files "
        "with their header's length and '{'"
    )


def _torch_version() -> tuple[int, int]:
    major, minor = re.match(r"(\d+)\.(\d+)", torch.__version__).groups()
    return int(major), int(minor)


def _torch_load_error(path: Path, exc: Exception) -> CheckpointError:
    """torch.load's failure, said in our words: what is wrong with the file, not how to unpickle it unsafely."""
    text = str(exc)
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if found:
        return CheckpointError(
            f"checkpoint {path} holds Python objects besides tensors ({found.group(1)}); checkpoints are read "
            "without running pickled code, so save just the state_dict (a dict of tensors, optionally with a "
            "'config' dict) with torch.save"
        )
    if "Weights only load failed" in text or isinstance(exc, EOFError):
        detail = "its pickle data is invalid"
    else:
        detail = f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")
    return CheckpointError(f"could not read checkpoint {path}: the file is corrupt or truncated ({detail})")


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], Optional[dict]]:
    """Read a local checkpoint file -> ``(state_dict on the CPU, the config it carries or None)``.

    Raises ``FileNotFoundError`` for a missing file, ``CheckpointError`` for
    one that is empty, not a checkpoint, corrupt or holds no state_dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    kind = sniff_format(path)
    if kind == "safetensors":
        try:
            from safetensors import safe_open
            from safetensors.torch import load_file
        except ImportError as exc:
            raise ImportError(f"reading {path} needs the safetensors package: pip install safetensors") from exc
        try:
            obj = load_file(str(path), device="cpu")
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
        except Exception as exc:
            raise CheckpointError(
                f"could not read checkpoint {path}: the file is corrupt or truncated ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''})"
            ) from exc
        sd, _ = _unwrap(obj, str(path))
        try:
            config = json.loads(meta["config"]) if "config" in meta else None
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"checkpoint {path}: its metadata 'config' is not JSON ({exc})") from None
        return sd, config if isinstance(config, dict) else None
    if _torch_version() < SAFE_PICKLE_TORCH:
        raise CheckpointError(
            f"checkpoint {path} is a pickle, and torch {torch.__version__}'s weights_only loader has published "
            f"bypasses; upgrade to torch>={'.'.join(map(str, SAFE_PICKLE_TORCH))} or convert the checkpoint to "
            ".safetensors on a machine that has it"
        )
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol ..." on a damaged file
            warnings.simplefilter("ignore")
            # weights_only: a checkpoint is data; unpickling arbitrary objects is not needed for a state_dict
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise _torch_load_error(path, exc) from exc
    return _unwrap(obj, str(path))


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a local checkpoint file -> state_dict on the CPU (see :func:`read_checkpoint`)."""
    return read_checkpoint(path)[0]


# --------------------------------------------------------------------------- finding a file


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


def _resolve_host(host: str, port: int, timeout: float):
    """``getaddrinfo`` bounded by ``timeout`` (a resolver without network may take many seconds)."""
    result: dict = {}

    def run():
        try:
            result["addrs"] = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as exc:
            result["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if "error" in result:
        raise result["error"]
    if "addrs" not in result:
        raise TimeoutError(f"name lookup of {host} took more than {timeout:g} s")
    return result["addrs"]


def hub_unreachable(endpoint: str, timeout: float = HUB_PROBE_TIMEOUT) -> Optional[str]:
    """None when a TCP connection to ``endpoint`` (or to the proxy the environment names for it) opens
    within ``timeout`` seconds, else why not, in a few words."""
    url = urllib.parse.urlsplit(endpoint)
    host, port = url.hostname or "", url.port or (443 if url.scheme == "https" else 80)
    what = "the hub"
    proxy = urllib.request.getproxies().get(url.scheme)
    if proxy and not urllib.request.proxy_bypass(host):
        purl = urllib.parse.urlsplit(proxy if "://" in proxy else "http://" + proxy)
        host, port, what = purl.hostname or "", purl.port or 80, "the proxy"
    last: OSError = OSError(f"no address for {host}")
    try:
        for family, kind, proto, _, addr in _resolve_host(host, port, timeout):
            with socket.socket(family, kind, proto) as s:
                s.settimeout(timeout)
                try:
                    s.connect(addr)
                    return None
                except OSError as exc:
                    last = exc
        raise last
    except OSError as exc:
        return f"{what} at {host}:{port}: {exc.strerror or exc}"


def _hub_settings() -> tuple[str, bool]:
    """``(endpoint, offline)`` as huggingface_hub will use them, the environment read now."""
    from huggingface_hub import constants

    endpoint = (os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")
    offline = os.environ.get("HF_HUB_OFFLINE", "").upper() in ("1", "ON", "YES", "TRUE") or bool(
        getattr(constants, "HF_HUB_OFFLINE", False))
    return endpoint, offline


def _download(hub_id: str) -> Path:
    """The hub checkpoint's local path (download or cache). An unreachable hub is found by one quick
    connection probe, and then only the cache is asked, so the error comes in seconds, not after retries."""
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as exc:
        if exc.name not in (None, "huggingface_hub"):  # installed, but one of its dependencies is not
            raise ImportError(f"{hub_id!r} is not a local file, and huggingface_hub cannot be imported "
                              f"({exc}); reinstall it, or pass the path of a downloaded checkpoint") from exc
        raise ImportError(
            f"{hub_id!r} is not a local file, and loading from the Hugging Face hub needs huggingface_hub "
            "(pip install huggingface_hub); or pass the path of a downloaded checkpoint"
        ) from exc
    endpoint, offline = _hub_settings()
    unreachable = None if offline else hub_unreachable(endpoint)
    cache_only = offline or unreachable is not None
    errors = []
    for name in HUB_FILENAMES:
        try:
            return Path(hf_hub_download(repo_id=hub_id, filename=name, endpoint=endpoint,
                                        local_files_only=cache_only))
        except Exception as exc:  # missing file in the repo, unknown repo, not cached ...
            errors.append(f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    if cache_only:
        why = "HF_HUB_OFFLINE is set" if offline else f"cannot reach {unreachable}"
        raise FileNotFoundError(
            f"could not fetch a checkpoint of {hub_id!r}: {why}, and the local cache holds none of "
            f"{list(HUB_FILENAMES)}; check the network (or HF_ENDPOINT, a proxy), or download the checkpoint "
            "and pass its path"
        )
    raise FileNotFoundError(f"could not fetch a checkpoint of {hub_id!r} from {endpoint}:\n  " + "\n  ".join(errors))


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


# --------------------------------------------------------------------------- checking against the model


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


def expected_shapes(cls, config=None) -> dict[str, tuple[int, ...]]:
    """``{key: shape}`` of ``cls(config).state_dict()``, from a model built on the ``meta`` device (no memory)."""
    try:
        with torch.device("meta"):
            model = cls(config)
    except (NotImplementedError, RuntimeError):  # a module that cannot be built on meta: build it for real
        model = cls(config)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def check_shapes(expected: Mapping[str, tuple], state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise ``CheckpointMismatchError`` unless the state_dict has exactly the ``expected`` keys and shapes."""
    missing = sorted(k for k in expected if k not in state_dict)
    unexpected = sorted(k for k in state_dict if k not in expected)
    mismatched = sorted(
        (k, tuple(state_dict[k].shape), tuple(expected[k]))
        for k in expected
        if k in state_dict and tuple(state_dict[k].shape) != tuple(expected[k])
    )
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(source, missing, unexpected, mismatched)


def check_compatible(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise ``CheckpointMismatchError`` unless keys and shapes equal the model's."""
    check_shapes({k: tuple(v.shape) for k, v in model.state_dict().items()}, state_dict, source)


def choose_config(config: Optional[Mapping], carried: Optional[Mapping], source: str):
    """The sizes to build: ``config`` when given (a warning says how it differs from the checkpoint's own),
    else the checkpoint's ``carried`` config, else None (the official sizes)."""
    if carried is not None:
        try:
            carried_cfg = StreamVGGTConfig.from_dict(carried)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {source} carries a config that is not valid: {exc}") from None
    if config is None:
        return carried
    if carried is not None:
        given = StreamVGGTConfig.from_dict(config)
        diff = [f for f in StreamVGGTConfig.field_names() if getattr(given, f) != getattr(carried_cfg, f)]
        if diff:
            shown = ", ".join(f"{f} {getattr(given, f)!r} (checkpoint: {getattr(carried_cfg, f)!r})" for f in diff[:4])
            warnings.warn(
                f"the config given differs from the one checkpoint {source} carries in {len(diff)} "
                f"size{'s' if len(diff) > 1 else ''}: {shown}{', ...' if len(diff) > 4 else ''}; using the given one",
                stacklevel=3,
            )
    return config


def load_pretrained(cls, path_or_hub_id=DEFAULT_HUB_ID, config: Optional[Mapping] = None):
    """Check the checkpoint against ``cls(config)``'s shapes, then build the model and load it strictly.

    ``config`` None: the sizes the checkpoint carries, else the official ones.
    """
    path = resolve_checkpoint(path_or_hub_id)
    state_dict, carried = read_checkpoint(path)
    state_dict = drop_ignored(state_dict)
    config = choose_config(config, carried, str(path))
    check_shapes(expected_shapes(cls, config), state_dict, str(path))
    model = cls(config)
    model.load_state_dict(state_dict, strict=True)
    return model.eval()
