"""What the paper runs: the policies (and RegVGGT's ablation variants) by name, and the evaluation settings.

A policy spec is ``NAME`` or ``NAME:key=value,...``, e.g. ``regvggt:anchor=off``,
``regvggt:layers=all``, ``regvggt:layers=0-9``, ``regvggt:heads=shared``,
``regvggt:stride=3``, ``xstream:pool=16``, ``evict3r:temp=0.5``. Every policy is
built at RegVGGT's total for the sequence (``regvggt.memory.budget``).

Settings: ``standard`` (the dataset's stride and lengths, the main policies),
``robust`` (one frame in 100, the whole sequence) and ``ablation`` (RegVGGT's
variants at the same total).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ...memory.budget import POLICY_NAMES, EqualBudget, policy_at_equal_budget

__all__ = ["PolicySpec", "parse_policy", "DEFAULT_POLICIES", "ablation_policies", "SETTINGS", "ROBUST_STRIDE"]

DEFAULT_POLICIES = ("regvggt", "xstream", "infinite", "evict3r", "full")
ROBUST_STRIDE = 100
SETTINGS = ("standard", "robust", "ablation")

_ON = {"on": True, "off": False, "1": True, "0": False, "true": True, "false": False}


def _layers(value: str):
    if value == "all":
        return "all"
    layers: list[int] = []
    for part in value.split("+"):
        lo, _, hi = part.partition("-")
        layers += list(range(int(lo), int(hi or lo) + 1))
    return layers


# (policy, spec key) -> (constructor keyword, value parser)
_KEYS = {
    ("regvggt", "anchor"): ("anchor", lambda v: _ON[v]),
    ("regvggt", "layers"): ("regulated_layers", _layers),
    ("regvggt", "heads"): ("head_specific", lambda v: {"specific": True, "shared": False}[v]),
    ("regvggt", "stride"): ("query_stride", int),
    ("xstream", "pool"): ("pool_size", int),
    ("evict3r", "temp"): ("temp", float),
    ("regulated_evict3r", "temp"): ("temp", float),
}


@dataclass(frozen=True)
class PolicySpec:
    """A parsed policy spec: ``name`` (of :data:`POLICY_NAMES`), its constructor keywords, the label it had."""

    name: str
    kwargs: dict = field(default_factory=dict, hash=False)
    label: str = ""

    def build(self, budget: EqualBudget):
        """The policy at ``budget``'s total (``policy_at_equal_budget``)."""
        return policy_at_equal_budget(self.name, budget, **dict(self.kwargs))

    def length_independent(self, budget: EqualBudget) -> bool:
        """Whether the policy streams the same whatever the sequence length (then one run serves every
        prefix): FullCache, and RegVGGT / RegulatedEvict3R whose settings do not depend on the total."""
        if self.name == "full":
            return True
        if self.name not in ("regvggt", "regulated_evict3r"):
            return False
        import dataclasses

        longer = dataclasses.replace(budget, num_frames=budget.num_frames + 1,
                                     total=budget.total + len(budget.regulated_layers) * budget.topk)
        return repr(self.build(budget)) == repr(self.build(longer))


def parse_policy(spec: str) -> PolicySpec:
    """``"regvggt:anchor=off"`` -> ``PolicySpec("regvggt", {"anchor": False}, "regvggt:anchor=off")``; ValueError
    naming the bad part otherwise."""
    name, _, rest = spec.strip().partition(":")
    if name not in POLICY_NAMES:
        raise ValueError(f"policy {spec!r}: unknown name {name!r}; choose from {', '.join(POLICY_NAMES)}")
    kwargs = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq or (name, key) not in _KEYS:
            known = sorted(k for n, k in _KEYS if n == name)
            raise ValueError(f"policy {spec!r}: unknown setting {item!r} (settings of {name}: {', '.join(known) or 'none'})")
        kw, parse = _KEYS[(name, key)]
        try:
            kwargs[kw] = parse(value)
        except (KeyError, ValueError):
            raise ValueError(f"policy {spec!r}: bad value {value!r} for {key}") from None
    return PolicySpec(name, kwargs, spec.strip())


def ablation_policies(num_layers: int) -> list[str]:
    """The paper's ablations of RegVGGT at one total: no anchor, other layer splits (for the 24-layer
    model: all, shallow 0-9, deep 17-23), head-shared retention, query strides 1, 3 and 4."""
    specs = ["regvggt", "regvggt:anchor=off", "regvggt:layers=all"]
    if num_layers == 24:
        specs += ["regvggt:layers=0-9", "regvggt:layers=17-23"]
    return specs + ["regvggt:heads=shared", "regvggt:stride=1", "regvggt:stride=3", "regvggt:stride=4"]

