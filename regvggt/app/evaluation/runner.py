"""``run_evaluation``: stream every sequence of a dataset through every policy at equal budget, score, tabulate.

For each sequence, policy and sequence length: the policy is built at
RegVGGT's total for that length (``regvggt.memory.budget``), the first
``length`` frames stream through the model, the task's metrics are computed
(:mod:`.tasks`) and one row is appended to ``out/results.jsonl``
(:mod:`.results`); a row already there is not run again, and rows of other
settings (weights, retention, dtype, ...) stop the run. A sequence shorter
than a length has no row at that length. A policy whose
memory does not depend on the length (RegVGGT, FullCache) streams once, to
the longest length asked, and every shorter length is scored on its prefix.
A run out of GPU memory records ``oom`` for the lengths it did not reach.
At the end the tables and plots are rewritten (:mod:`.tables`). With a process group
(``torchrun``), the ranks share the (sequence, policy) items (:mod:`.distributed`).
"""

from __future__ import annotations

import functools
import os
import time
import warnings
from dataclasses import dataclass
from typing import Callable, Iterable, Optional, Union

import numpy as np
import torch
import torch.distributed as dist

from ...memory.budget import budget_caveat, budget_shortfall, equal_budget, policy_total
from ...memory.policy import least_retention, regulated_layers_for, retained_per_frame
from ..cli.progress import Progress
from ..errors import InputError, info, warn
from ..inputs import Preprocessor, load_image
from .datasets import EvalDataset, Sequence
from .preprocess import PREPROCESSING, dust3r_eval_resize, recon_grid
from .protocol import DEFAULT_POLICIES, PolicySpec, parse_policy
from .distributed import assign
from .results import RESULTS_FILE, ResultStore, merge_results, part_file, part_paths, read_results, weights_digest
from .tables import write_tables
from .tasks import collector_for

__all__ = ["run_evaluation"]

_NEEDED = {"pose": ("extrinsic",), "recon": ("world_points",), "depth": ("depth",)}


class _Frames:
    """The model inputs of one sequence as its task's reference harness makes them (:mod:`.preprocess`),
    decoded on demand (``(3, H, W)`` float32 in [0, 1])."""

    def __init__(self, seq: Sequence, task: str, target: int, patch: int):
        self.seq, self.task, self.target, self.patch = seq, task, target, patch
        self.pre = Preprocessor(target, patch)
        self.grid = recon_grid(seq, target, patch) if task == "recon" else None

    def image(self, i: int) -> torch.Tensor:
        frame = self.seq.frames[i]
        try:
            rgb = load_image(frame.image)
        except FileNotFoundError:
            raise InputError(f"{self.seq.dataset} sequence {self.seq.name}: missing file {frame.image}") from None
        if self.task == "depth":
            rgb = dust3r_eval_resize(rgb, self.target, self.patch)
        elif self.task == "recon":  # the GT lives on the depth grid: the colour image is resized onto it first
            from PIL import Image

            h, w = self.seq.depth(i).shape
            if rgb.shape[:2] != (h, w):
                rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.Resampling.BILINEAR))
            rgb = self.grid.image(rgb)
        else:
            return self.pre(rgb, frame.image)
        return torch.from_numpy(np.asarray(rgb, dtype=np.float32) / 255.0).permute(2, 0, 1).contiguous()


def _specs(policies) -> list[PolicySpec]:
    out = []
    for p in policies:
        try:
            out.append(parse_policy(p) if isinstance(p, str) else p)
        except ValueError as e:
            raise InputError(str(e)) from None
    return out


def run_evaluation(
    model,
    dataset: EvalDataset,
    out: str,
    policies: Optional[Iterable[Union[str, PolicySpec]]] = None,
    lengths: Optional[Iterable[Union[int, str]]] = None,
    retention: float = 0.01,
    device=None,
    dtype: Optional[torch.dtype] = None,
    image_size: Optional[int] = None,
    cuda_graphs: Optional[bool] = None,
    crop: Optional[int] = 224,
    icp_threshold: float = 0.1,
    voxel_size: float = 0.0,
    progress: bool = True,
    checkpoint: Optional[str] = None,
    group=None,
) -> list[dict]:
    """Evaluate ``model`` on ``dataset`` for every policy at equal budget; results, tables and plots in ``out``.

    Args:
        model: a ``StreamVGGT``. dataset: an :class:`~.datasets.EvalDataset` (``open_dataset``).
        policies: specs (see :mod:`.protocol`), default :data:`~.protocol.DEFAULT_POLICIES`.
        lengths: frames per sequence (after the stride), ``"all"`` for the whole sequence;
            default the dataset's. A sequence shorter than a length has no row at that length.
        retention: RegVGGT's γ, which sets everyone's total.
        image_size: preprocessed width (default the model's ``img_size``).
        crop, icp_threshold, voxel_size: the 3D-reconstruction protocol's settings.
        checkpoint: what the weights are called in the rows and tables (their digest is what is compared).
        group: a ``torch.distributed`` (gloo) process group whose ranks share the items (:mod:`.distributed`):
            each rank appends its rows to its own file, rank 0 merges them into ``results.jsonl`` at the end.
    Returns:
        The rows of this dataset in ``out/results.jsonl`` (earlier ones included).
    Raises:
        InputError: bad arguments; ``SettingsMismatch`` when ``out`` holds rows of other settings.
    """
    specs = _specs(DEFAULT_POLICIES if policies is None else policies)
    lengths = list(dataset.lengths if lengths is None else lengths)
    if not specs or not lengths:
        raise InputError("nothing to evaluate: no policy or no sequence length")
    bad = [x for x in lengths if x != "all" and (isinstance(x, bool) or not isinstance(x, int) or x < 1)]
    if bad:
        raise InputError(f"sequence lengths must be positive ints or 'all', got {bad}")
    cfg = model.config
    target, patch = image_size or cfg.img_size, cfg.patch_size
    if device is None:
        device = next(model.parameters()).device
    device = torch.device(device)
    options = dict(target=target, patch=patch, crop=crop, icp_threshold=icp_threshold, voxel_size=voxel_size)
    settings = _settings(model, retention, device, dtype, options, checkpoint)
    rank, world = (dist.get_rank(group), dist.get_world_size(group)) if group is not None else (0, 1)
    if world == 1:
        if part_paths(out):  # the rows of a job that was cut short
            merge_results(out, settings)
        store = ResultStore(out, settings)
        done = store.rows
    else:
        done = read_results(out, settings, quiet=True)  # every rank sees the same rows: none is written yet
        dist.barrier(group)
        if rank == 0:
            merge_results(out, settings)  # so that each rank's file starts empty (rank 0 warns of what it drops)
        dist.barrier(group)
        store = ResultStore(out, settings, part_file(rank))
    if done and rank == 0:
        info(f"{len(done)} results already in {os.path.join(out, RESULTS_FILE)} (same settings): not run again")
    plan, order = _plan(dataset, specs, lengths, done, cfg, retention, target, patch, loud=rank == 0)
    mine = assign([it.cost for it in plan], [it.key for it in plan], world)[rank] if world > 1 else range(len(plan))
    for i in mine:
        _run_item(model, dataset, plan[i], store, device, dtype, cuda_graphs, options, progress and rank == 0)
        if world > 1 and rank == 0:
            _say_job(out, plan)
    if world > 1:
        dist.barrier(group)  # every rank's rows on disk
        if rank == 0:
            _say_job(out, plan)
            rows = merge_results(out, settings, order=order)
            write_tables(out, rows)
        dist.barrier(group)  # the merged results and tables written
        rows = list(read_results(out).values())
    else:
        rows = store.all()
        write_tables(out, rows)
    return [r for r in rows if r["dataset"] == dataset.name]


def _say_job(out: str, plan: list) -> None:
    have = read_results(out, quiet=True)  # every rank's rows so far
    info(f"job: {sum(all(k in have for k in it.keys) for it in plan)}/{len(plan)} items done")


@dataclass
class _Item:
    """The unit of work: one sequence through one policy, at the lengths not done yet."""

    seq: Sequence
    spec: PolicySpec
    source: _Frames
    frames_for: dict[str, int]  # length asked -> frames
    groups: list[tuple[int, list]]  # (frames streamed, the lengths scored on that stream)
    budget_of: Callable[[int], object]
    keys: list[tuple]  # of its rows, in the order they are written

    @property
    def cost(self) -> int:
        return sum(n for n, _ in self.groups)

    @property
    def key(self) -> tuple:
        return (self.seq.name, self.spec.label)


def _plan(dataset, specs, lengths, done, cfg, retention, target, patch, loud) -> tuple[list[_Item], list[tuple]]:
    """-> every (sequence, policy) with a row to compute, in sequence then policy order (the same on every rank),
    and the keys of all the dataset's rows in the order one process computes them from scratch (when the
    lengths are ascending; the tables depend only on the sequence and policy order). ``loud``: say what is
    left out (once per job, not per rank)."""
    say = info if loud else (lambda msg: None)
    items, order, warned_tokens = [], [], set()
    for seq in dataset.sequences():
        if len(seq) == 0:
            raise InputError(f"{dataset.name} sequence {seq.name}: no frame at stride {dataset.stride}")
        frames_for = {str(x): len(seq) if x == "all" else x for x in lengths if x == "all" or x <= len(seq)}
        short = [str(x) for x in lengths if str(x) not in frames_for]
        if short:
            say(f"{dataset.name} {seq.name}: {len(seq)} frames: no result at length{'s' * (len(short) > 1)} "
                f"{', '.join(short)} (longer than the sequence)")
        if not frames_for:
            continue
        seq.check(max(frames_for.values()), depth=dataset.task != "pose")
        try:
            source = _Frames(seq, dataset.task, target, patch)
        except ValueError as e:
            raise InputError(f"{dataset.name} sequence {seq.name}: {e}") from None
        n_tok = None
        by_frames = sorted(frames_for, key=lambda x: (frames_for[x], [str(y) for y in lengths].index(x)))
        for spec in specs:
            order += [(dataset.name, seq.name, int(dataset.stride), x, spec.label) for x in by_frames]
            todo = [x for x in lengths if str(x) in frames_for
                    and (dataset.name, seq.name, int(dataset.stride), str(x), spec.label) not in done]
            if not todo:
                continue
            if n_tok is None:
                first = source.image(0)
                n_tok = cfg.num_special_tokens + (first.shape[1] // patch) * (first.shape[2] // patch)
            if spec.name != "full" and retained_per_frame(retention, n_tok) == 0 and n_tok not in warned_tokens:
                warned_tokens.add(n_tok)
                if loud:
                    warn(f"retention {retention} keeps floor({retention} x {n_tok}) = 0 tokens per frame: RegVGGT "
                         f"holds the first frame only, and so does every policy's total; retention "
                         f"{least_retention(n_tok)} or more keeps one token per frame")
            budget_of = functools.partial(_budget, n_tok, retention, cfg.depth)
            longest = max(frames_for[str(x)] for x in todo)
            if spec.length_independent(budget_of(longest)):
                groups = [(longest, todo)]
            else:
                by_n: dict[int, list] = {}
                for x in todo:
                    by_n.setdefault(frames_for[str(x)], []).append(x)
                groups = sorted(by_n.items())
            keys = [(dataset.name, seq.name, int(dataset.stride), str(x), spec.label) for _, xs in groups for x in xs]
            items.append(_Item(seq, spec, source, frames_for, groups, budget_of, keys))
    return items, order


def _budget(n_tok: int, retention: float, depth: int, n: int):
    return equal_budget(n_tok, n, retention, depth, regulated_layers_for(depth))


def _run_item(model, dataset, item: _Item, store: ResultStore, device, dtype, cuda_graphs, options, progress) -> None:
    for n_run, xs in item.groups:
        with warnings.catch_warnings():  # the policy's own zero-retention warning: said in the plan, once
            warnings.filterwarnings("ignore", message=r"RegVGGT: floor\(retention")
            run = _Run(model, dataset, item.seq, item.spec, item.source, item.budget_of(n_run), device, dtype,
                       cuda_graphs, options, progress)
        for x in xs:
            n = item.frames_for[str(x)]
            store.add(run.row(x, n, item.budget_of(n)))


def _settings(model, retention: float, device: torch.device, dtype, options: dict,
              checkpoint: Optional[str]) -> dict:
    """Everything besides the row's key that changes its numbers (the fingerprint of :mod:`.results`)."""
    import regvggt

    weights_dtype = next(model.parameters()).dtype
    # the 3D-reconstruction settings count for every task, so that datasets of any task can share an --out
    recon = {k: options[k] for k in ("crop", "icp_threshold", "voxel_size")}
    return {"checkpoint": checkpoint or "(a model object)", "weights": weights_digest(model),
            "config": model.config.to_dict(), "retention": float(retention), "image_size": options["target"],
            "dtype": str(dtype or weights_dtype).replace("torch.", ""), "device": device.type,
            "preprocessing": PREPROCESSING, **recon,
            "regvggt": regvggt.__version__, "torch": torch.__version__.split("+")[0]}


class _Run:
    """One stream of one sequence through one policy, and its rows."""

    def __init__(self, model, dataset, seq, spec, source, budget, device, dtype, cuda_graphs, options, progress):
        self.dataset, self.seq, self.spec = dataset, seq, spec
        self.policy, self.error, self.note = None, None, budget_caveat(spec.name, budget)
        self.kv_tokens: list[int] = []
        self.elapsed, self.peak_mib, self.oom_at = 0.0, None, None
        short = budget_shortfall(spec.name, budget)
        if short is not None:
            self.error = f"infeasible: {short}"
            return
        try:
            self.policy = spec.build(budget)
        except (TypeError, ValueError) as e:
            raise InputError(f"policy {spec.label}: {e}") from None
        self.collector = collector_for(dataset.task, seq, **options)
        self._stream(model, source, budget.num_frames, device, dtype, cuda_graphs, progress)

    def _stream(self, model, source, n, device, dtype, cuda_graphs, progress) -> None:
        session = model.stream(policy=self.policy, device=device, dtype=dtype, outputs_to_cpu=True,
                               cuda_graphs=cuda_graphs, expected_frames=n)
        bar = Progress(n, f"{self.dataset.name} {self.seq.name} {self.spec.label}") if progress else None
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        needed = _NEEDED[self.dataset.task]
        try:
            for i in range(n):
                image = source.image(i)
                t0 = time.perf_counter()
                pred = session.step(image)
                self.elapsed += time.perf_counter() - t0
                self.collector.add(i, {k: pred[k][0].float().numpy() for k in needed})
                self.kv_tokens.append(sum(session.memory().tokens_per_layer))
                if bar is not None:
                    bar.update(f"KV {self.kv_tokens[-1]} rows/head")
        except torch.cuda.OutOfMemoryError:
            self.oom_at = len(self.kv_tokens)
            warn(f"{self.seq.name} {self.spec.label}: out of GPU memory at frame {self.oom_at + 1}")
        finally:
            if bar is not None:
                bar.close()
            if device.type == "cuda":
                self.peak_mib = torch.cuda.max_memory_allocated(device) / 2**20
            del session
            if device.type == "cuda":
                torch.cuda.empty_cache()

    def row(self, length, n: int, budget) -> dict:
        """The result of the first ``n`` frames (requested ``length``)."""
        row = {"dataset": self.dataset.name, "task": self.dataset.task, "sequence": self.seq.name,
               "stride": self.dataset.stride, "length": length, "frames": n, "policy": self.spec.label,
               "budget_total": budget.total, "retention": budget.retention, "tokens_per_frame": budget.num_tokens}
        if self.note:
            row["note"] = self.note
        if self.error is not None:
            return {**row, "status": "infeasible", "error": self.error}
        row["policy_repr"] = repr(self.policy)
        row["policy_total"] = policy_total(self.spec.name, budget, self.spec.build(budget))
        done = len(self.kv_tokens)
        if n > done:
            return {**row, "status": "oom", "frames_done": done}
        row.update(kv_tokens=self.kv_tokens[n - 1], kv_tokens_max=int(max(self.kv_tokens[:n])),
                   fps=done / self.elapsed if self.elapsed else None, peak_gpu_mib=self.peak_mib)
        try:
            row.update(self.collector.metrics(n))
        except ValueError as e:
            return {**row, "status": "failed", "error": str(e)}
        row["status"] = "ok"
        return row


def describe(rows: list[dict]) -> str:
    """One line: how many rows ended how."""
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "nothing"

