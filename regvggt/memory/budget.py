"""The fair-comparison protocol: every policy gets the total memory RegVGGT keeps for the sequence.

RegVGGT's memory after ``T`` frames of ``N`` tokens, summed over all global
layers, is ``L·N + R·(T−1)·floor(γN)`` rows per head (``L`` global layers,
``R`` of them regulated; 24·N + 7·(T−1)·floor(γN) for the official model).
``equal_budget`` computes that total and maps it onto each baseline's own
knob; ``policy_at_equal_budget`` builds the policy with it. Ablations of
RegVGGT (no anchor, other regulated layers) get the ``floor(γ'N)`` per frame
that keeps them at (or just under) the same total; the head-specific and
query-stride ablations keep RegVGGT's total unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional, Union

from .policy import DEFAULT_REGULATED_LAYERS, regulated_layers_for, retained_per_frame

__all__ = [
    "EqualBudget", "POLICY_NAMES", "budget_caveat", "budget_shortfall", "equal_budget", "policy_at_equal_budget",
    "policy_total", "regvggt_total", "retention_for_topk",
]

# names policy_at_equal_budget builds (the CLI's --policy / --policies choices)
POLICY_NAMES = ("regvggt", "full", "xstream", "infinite", "evict3r", "regulated_evict3r")


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def _layers(regulated_layers, num_layers: int) -> tuple[int, ...]:
    if regulated_layers is None:
        return tuple(regulated_layers_for(num_layers))
    if isinstance(regulated_layers, str):
        if regulated_layers != "all":
            raise ValueError(f"regulated_layers must be 'all' or layer indices, got {regulated_layers!r}")
        return tuple(range(num_layers))
    layers = sorted(set(regulated_layers))
    bad = [i for i in layers if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < num_layers]
    if bad:
        raise ValueError(f"regulated_layers {bad} are not layers of a {num_layers}-layer model (0..{num_layers - 1})")
    return tuple(layers)


@dataclass(frozen=True)
class EqualBudget:
    """RegVGGT's total memory for one sequence and what it means for each policy's knob.

    Attributes:
        num_tokens: N, tokens per frame. num_frames: T. retention: γ.
        num_layers: global layers L. regulated_layers: RegVGGT's regulated layers (0-based).
        total: rows per head summed over all global layers after the last frame,
            ``L·N + len(regulated_layers)·(T−1)·floor(γN)``.
    """

    num_tokens: int
    num_frames: int
    retention: float
    num_layers: int
    regulated_layers: tuple[int, ...]
    total: int

    @property
    def topk(self) -> int:
        """floor(γN): tokens RegVGGT keeps per frame, head and regulated layer."""
        return retained_per_frame(self.retention, self.num_tokens)

    @property
    def per_layer(self) -> int:
        """``total // num_layers``: the total spread evenly over the layers."""
        return self.total // self.num_layers

    @property
    def xstream_cache_size(self) -> int:
        """XStreamVGGT's ``cache_size`` (a cap per layer)."""
        return self.per_layer

    @property
    def infinite_total_budget(self) -> int:
        """InfiniteVGGT's ``total_budget`` (summed over layers, split dynamically)."""
        return self.total

    @property
    def evict3r_P(self) -> float:
        """Evict3R's ``P``: its budget ``P·T·L·N`` equals ``total``."""
        return self.total / (self.num_frames * self.num_layers * self.num_tokens)

    def as_dict(self) -> dict:
        """Every field and knob, JSON-ready (for run records)."""
        return {
            "num_tokens": self.num_tokens, "num_frames": self.num_frames, "retention": self.retention,
            "num_layers": self.num_layers, "regulated_layers": list(self.regulated_layers), "total": self.total,
            "per_layer": self.per_layer, "xstream_cache_size": self.xstream_cache_size,
            "infinite_total_budget": self.infinite_total_budget, "evict3r_P": self.evict3r_P,
        }


def equal_budget(
    num_tokens: int,
    num_frames: int,
    retention: float = 0.01,
    num_layers: int = 24,
    regulated_layers: Union[None, str, Iterable[int]] = None,
) -> EqualBudget:
    """RegVGGT's total for a sequence of ``num_frames`` frames of ``num_tokens`` tokens.

    Args:
        regulated_layers: RegVGGT's regulated layers; None: the paper's split
            for a model of ``num_layers`` (10..16 of 24), ``"all"``: every layer.

    Example: N=1041, T=1000, γ=0.01 -> total = 24·1041 + 7·999·10 = 94,914.
    """
    _positive_int("num_tokens", num_tokens)
    _positive_int("num_frames", num_frames)
    _positive_int("num_layers", num_layers)
    if isinstance(retention, bool) or not isinstance(retention, (int, float)) or not 0.0 <= retention <= 1.0:
        raise ValueError(f"retention must be a number in [0, 1], got {retention!r}")
    layers = _layers(regulated_layers, num_layers)
    k = retained_per_frame(retention, num_tokens)
    total = num_layers * num_tokens + len(layers) * (num_frames - 1) * k
    return EqualBudget(num_tokens, num_frames, float(retention), num_layers, layers, total)


def retention_for_topk(topk: int, num_tokens: int) -> float:
    """A retention γ with ``floor(γN) == topk`` exactly (``(topk + 0.5) / N``, clear of rounding)."""
    if not 0 <= topk <= num_tokens:
        raise ValueError(f"topk must be in [0, num_tokens={num_tokens}], got {topk}")
    gamma = 1.0 if topk == num_tokens else (topk + 0.5) / num_tokens
    if retained_per_frame(gamma, num_tokens) != topk:  # cannot happen for N < 2**50; kept as a guard
        raise ValueError(f"no retention gives floor(retention * {num_tokens}) == {topk}")
    return gamma


def _regvggt_topk(budget: EqualBudget, layers: tuple[int, ...], anchor: bool) -> int:
    """Per-frame k that puts a RegVGGT variant at (or just under) ``budget.total``, at most N."""
    n, t, r = budget.num_tokens, budget.num_frames, len(layers)
    if r == 0:
        return 0
    if anchor:
        if t == 1:
            return budget.topk  # only the anchor is kept; k never acts
        k = (budget.total - budget.num_layers * n) // (r * (t - 1))
    else:
        k = budget.total // (r * t)
    return max(0, min(n, k))


def regvggt_total(num_tokens: int, num_frames: int, topk: int, num_layers: int, num_regulated: int,
                  anchor: bool = True) -> int:
    """Rows per head over all layers a RegVGGT variant keeps after ``num_frames`` frames."""
    if anchor:
        return num_layers * num_tokens + num_regulated * (num_frames - 1) * topk
    return num_regulated * num_frames * topk


def policy_at_equal_budget(name: str, budget: EqualBudget, **kw):
    """The memory policy ``name`` (one of :data:`POLICY_NAMES`) at ``budget``'s total.

    * ``regvggt``: ``RegVGGT``; ``kw`` may hold its ablation settings
      (``regulated_layers``, ``anchor``, ``head_specific``, ``query_stride``).
      A variant whose memory grows differently (no anchor, other layers) gets
      the retention that keeps it at the same total (rounded down per frame).
    * ``xstream``: ``XStreamVGGT(cache_size=total // L)``; ``infinite``:
      ``InfiniteVGGT(total_budget=total)``; ``evict3r``:
      ``Evict3R(P=total / (T·L·N), num_frames=T)``; ``regulated_evict3r``:
      ``RegulatedEvict3R(retention=γ, regulated_layers=RegVGGT's)``; ``full``: ``FullCache()`` (no budget).
      Other ``kw`` go to the constructor (e.g. ``pool_size``, ``temp``).
    """
    from . import baselines
    from .policy import FullCache, RegVGGT

    if not isinstance(budget, EqualBudget):
        raise TypeError(f"budget must be an EqualBudget (from equal_budget), got {type(budget).__name__}")
    if name == "full":
        if kw:
            raise TypeError(f"policy 'full' takes no settings, got {sorted(kw)}")
        return FullCache()
    if name == "regvggt":
        layers_arg = kw.pop("regulated_layers", None)
        layers = budget.regulated_layers if layers_arg is None else _layers(layers_arg, budget.num_layers)
        anchor = bool(kw.get("anchor", True))
        k = budget.topk
        if layers != budget.regulated_layers or not anchor:
            k = _regvggt_topk(budget, layers, anchor)
        retention = budget.retention if k == budget.topk else retention_for_topk(k, budget.num_tokens)
        if layers_arg is None and budget.num_layers == 24 and layers == tuple(DEFAULT_REGULATED_LAYERS):
            layers = DEFAULT_REGULATED_LAYERS  # the policy's own default: its repr stays short
        return RegVGGT(retention=retention, regulated_layers=layers, **kw)
    if name == "xstream":
        return baselines.XStreamVGGT(cache_size=budget.xstream_cache_size, **kw)
    if name == "infinite":
        return baselines.InfiniteVGGT(total_budget=budget.infinite_total_budget, **kw)
    if name == "evict3r":
        return baselines.Evict3R(P=budget.evict3r_P, num_frames=budget.num_frames, **kw)
    if name == "regulated_evict3r":
        kw.setdefault("regulated_layers", budget.regulated_layers)
        return baselines.RegulatedEvict3R(retention=budget.retention, **kw)
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")


def budget_shortfall(name: str, budget: EqualBudget) -> Optional[str]:
    """Why policy ``name`` cannot run at all at ``budget`` (None when it can).

    InfiniteVGGT's first split (uniform, ``int(total / L)`` per layer) must
    hold the first frame's N rows in every layer.
    """
    if name == "infinite":
        import torch

        first = int((torch.softmax(torch.zeros(budget.num_layers), dim=0) * budget.total).int().min())
        if first < budget.num_tokens:
            return (f"InfiniteVGGT's first split of total_budget={budget.total} gives each of the "
                    f"{budget.num_layers} layers {first} rows, fewer than the first frame's N={budget.num_tokens}")
    return None


def budget_caveat(name: str, budget: EqualBudget) -> Optional[str]:
    """How policy ``name``'s own rule makes it hold more than ``budget.total`` (None when it does not).

    XStreamVGGT always keeps the first and the current frame, 2N rows per
    layer, so a ``cache_size`` below 2N is exceeded.
    """
    if name == "xstream" and budget.xstream_cache_size < 2 * budget.num_tokens:
        return (f"XStreamVGGT keeps the first and the current frame (2N = {2 * budget.num_tokens} rows per layer), "
                f"more than its equal-budget cache_size={budget.xstream_cache_size}; it holds "
                f"{2 * budget.num_tokens * budget.num_layers} rows per head in all instead of {budget.total}")
    return None


def policy_total(name: str, budget: EqualBudget, policy) -> Optional[int]:
    """The total the built policy is entitled to (None for ``full``): ``budget.total``, or for a
    RegVGGT variant what its rounded-down per-frame k gives."""
    if name == "full":
        return None
    if name == "regvggt":
        layers = (tuple(range(budget.num_layers)) if policy.regulated_layers == "all"
                  else tuple(sorted(policy.regulated_layers)))
        k = retained_per_frame(policy.retention, budget.num_tokens)
        return regvggt_total(budget.num_tokens, budget.num_frames, k, budget.num_layers, len(layers), policy.anchor)
    return budget.total
