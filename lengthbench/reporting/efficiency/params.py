"""Parameters of one length's inference path: on it, not on it, and on it but training-only.

``params``: everything in ``Method.inference_module(obs_len)``, each tensor once, i.e. what must be
deployed to serve that length. ``not_on_path``: the method's modules this length does not run
(IT's other models, TaPD's TBM at ``t_obs``). ``training_only``: parameters on the path that do
not influence the prediction at this length, found by one backward pass from the prediction
(DeMo's auxiliary heads that only feed losses, the length-specific norm rows of the other
trained lengths). ``effective`` = ``on_path`` minus those.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["ParamCount", "count_parameters", "parameter_usage"]

def count_parameters(module: nn.Module) -> int:
    """Parameters of ``module``, each tensor once (shared tensors are not double-counted)."""
    return sum(p.numel() for p in {id(p): p for p in module.parameters()}.values())


@dataclass
class ParamCount:
    """Parameters of one length's inference path (see the module docstring)."""

    on_path: int
    effective: int
    on_path_by_module: dict[str, int]
    not_on_path: dict[str, int]
    training_only: dict[str, int]


def _prediction_tensors(prediction: Any) -> list[Tensor]:
    names = ("traj", "prob", "backfill", "backfill_prob")
    return [t for t in (getattr(prediction, n, None) for n in names) if isinstance(t, Tensor) and t.is_floating_point()]


def _group(name: str, depth: int = 4) -> str:
    """The module holding parameter ``name``, cut to ``depth`` levels (``oaf.backbone.time_decoder.predictor``)."""
    return ".".join(name.split(".")[:-1][:depth]) or name


def parameter_usage(method: Any, obs_len: int, batch: dict) -> ParamCount:
    """Which parameters serve ``obs_len``: on the path, not on it, and on it but training-only.

    One forward + backward of ``method.predict`` (eval mode, grad enabled) from a random linear
    function of every prediction tensor; a parameter tensor (a ``LengthNorm`` row, for
    length-specific norms) with no gradient does not influence the prediction.
    """
    from lengthbench.backbones.layers.norms import LengthNorm

    path = method.inference_module(int(obs_len))
    path_params = {id(p) for p in path.parameters()}
    modules = method.modules()
    not_on_path = {}
    for name, module in modules.items():
        rest = {id(p): p for p in module.parameters() if id(p) not in path_params}
        if rest:
            not_on_path[name] = sum(p.numel() for p in rest.values())
    by_module = {name: sum(p.numel() for p in {id(p): p for p in module.parameters()}.values() if id(p) in path_params)
                 for name, module in modules.items()}
    by_module = {k: v for k, v in by_module.items() if v}
    if set(by_module) == set() and path_params:
        by_module = {"inference_module": count_parameters(path)}

    named: dict[int, tuple[str, nn.Parameter]] = {}
    for name, p in path.named_parameters(remove_duplicate=True):
        named.setdefault(id(p), (name, p))
    norm_rows = {id(m.weight) for m in path.modules() if isinstance(m, LengthNorm) and m.is_length_specific}
    norm_rows |= {id(m.bias) for m in path.modules()
                  if isinstance(m, LengthNorm) and m.is_length_specific and m.bias is not None}
    saved = {id(p): p.grad for _, p in named.values()}
    requires = {id(p): p.requires_grad for _, p in named.values()}
    generator = torch.Generator().manual_seed(0)
    try:
        for _, p in named.values():
            p.grad = None
            p.requires_grad_(True)
        with torch.enable_grad():
            outputs = [t for t in _prediction_tensors(method.predict(batch, int(obs_len))) if t.requires_grad]
            if outputs:  # else nothing on the path has a parameter that reaches the prediction
                objective = sum((t.float() * torch.randn(t.shape, generator=generator).to(t.device)).sum()
                                for t in outputs)
                objective.backward()
        training_only: Counter = Counter()
        for pid, (name, p) in named.items():
            grad = p.grad
            if grad is None or not bool(grad.ne(0).any()):
                training_only[_group(name)] += p.numel()
            elif pid in norm_rows:
                unused_rows = int((grad.reshape(grad.shape[0], -1).ne(0).sum(dim=1) == 0).sum())
                if unused_rows:
                    training_only["length-specific norms of other lengths"] += unused_rows * grad[0].numel()
    finally:
        for pid, (_, p) in named.items():
            p.grad = saved[pid]
            p.requires_grad_(requires[pid])
    on_path = count_parameters(path)
    return ParamCount(on_path=on_path, effective=on_path - sum(training_only.values()), on_path_by_module=by_module,
                      not_on_path=not_on_path, training_only=dict(training_only.most_common()))
