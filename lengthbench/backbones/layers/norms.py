"""Normalisation layers: ``RMSNorm``, fused add + norm, and ``LengthNorm`` (one norm per length).

``LengthNorm`` is the length-specific normalisation of TaPD's OAF (and FLN's FLA): it holds one
LayerNorm (or RMSNorm) per training observation length and normalises each sample with the norm
of the trained length nearest to that sample's ``obs_len`` (ties go to the longer length). The
parameters are stored stacked (``weight`` ``[K, D]``), so picking a norm per sample is one
gather, with no Python loop over samples. With zero or one length it is an ordinary norm whose
``weight`` (and ``bias``) have shape ``[D]``, so its state-dict keys and shapes equal those of a
plain ``nn.LayerNorm`` / DeMo's ``RMSNorm``.
"""

from __future__ import annotations

from enum import unique
from typing import Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...core.method import Choice

__all__ = ["rms_norm", "RMSNorm", "LengthNorm", "NormKind", "nearest_length_index", "fused_add_norm"]

ObsLen = Union[int, Tensor, None]


@unique
class NormKind(Choice):
    """``LAYER``: LayerNorm (weight and bias); ``RMS``: RMSNorm (weight only, like DeMo's)."""

    LAYER = "layer"
    RMS = "rms"


def rms_norm(x: Tensor, weight: Tensor, eps: float) -> Tensor:
    """``x * rsqrt(mean(x²) + eps) * weight`` over the last dim (computed in fp32)."""
    x32 = x.float()
    out = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + eps)
    return (out * weight.float()).to(x.dtype)


class RMSNorm(nn.Module):
    """RMS normalisation without bias (DeMo's Triton ``RMSNorm``; key ``weight`` ``[D]``)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return rms_norm(x, self.weight, self.eps)

    def extra_repr(self) -> str:
        return f"{self.weight.shape[0]}, eps={self.eps}"


def nearest_length_index(obs_len: Tensor, lengths: Tensor) -> Tensor:
    """Index into ascending ``lengths`` [K] of the length nearest each ``obs_len`` [R].

    Ties go to the longer length: the key ``|L_k - l| * K - k`` is smallest for the nearest
    length and, among equally near ones, for the largest ``k``.
    """
    num = lengths.numel()
    dist = (lengths.view(1, -1) - obs_len.view(-1, 1).to(lengths.device)).abs()
    rank = torch.arange(num, device=lengths.device).view(1, -1)
    return (dist * num - rank).argmin(dim=1)


class LengthNorm(nn.Module):
    """One LayerNorm/RMSNorm per training length, chosen per sample by ``obs_len``.

    Args:
        dim: D, the normalised feature size.
        lengths: the training lengths that get their own norm; empty or one length gives an
            ordinary norm (``obs_len`` is then ignored).
        kind: a ``NormKind`` (or its value, ``"layer"`` or ``"rms"``).
        eps: numerical epsilon.

    ``forward(x, obs_len)``: ``x`` ``[R, ..., D]``; ``obs_len`` an int or a LongTensor ``[R]``
    (one length per leading row; callers that flatten agents into rows repeat the sample's length).
    """

    def __init__(self, dim: int, lengths: Sequence[int] = (), kind: NormKind | str = NormKind.LAYER,
                 eps: float = 1e-5) -> None:
        super().__init__()
        kind = NormKind.parse(kind, "LengthNorm kind")
        lengths = tuple(sorted(set(int(v) for v in lengths)))
        if any(v < 1 for v in lengths):
            raise ValueError(f"LengthNorm lengths must be positive, got {lengths}")
        self.dim, self.kind, self.eps, self.lengths = dim, kind, eps, lengths
        shape = (len(lengths), dim) if len(lengths) > 1 else (dim,)
        self.weight = nn.Parameter(torch.ones(shape))
        self.bias = nn.Parameter(torch.zeros(shape)) if kind == NormKind.LAYER else None
        self.register_buffer("_lengths", torch.tensor(lengths or (0,), dtype=torch.long), persistent=False)

    @property
    def is_length_specific(self) -> bool:
        return len(self.lengths) > 1

    def index(self, obs_len: ObsLen, rows: int) -> Tensor:
        """Norm index per row, ``[rows]``."""
        if obs_len is None:
            raise ValueError("LengthNorm with several lengths needs obs_len")
        if not isinstance(obs_len, Tensor):
            obs_len = torch.full((rows,), int(obs_len), dtype=torch.long, device=self.weight.device)
        if obs_len.numel() != rows:
            raise ValueError(f"LengthNorm: obs_len has {obs_len.numel()} entries for {rows} rows")
        return nearest_length_index(obs_len.reshape(-1), self._lengths)

    def _normalise(self, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        if self.kind == NormKind.RMS:
            return rms_norm(x, weight, self.eps)
        out = F.layer_norm(x, (self.dim,), None, None, self.eps)
        return out * weight + bias

    def forward(self, x: Tensor, obs_len: ObsLen = None) -> Tensor:
        if not self.is_length_specific:
            if self.kind == NormKind.RMS:
                return rms_norm(x, self.weight, self.eps)
            return F.layer_norm(x, (self.dim,), self.weight, self.bias, self.eps)
        idx = self.index(obs_len, x.shape[0])
        view = (x.shape[0],) + (1,) * (x.dim() - 2) + (self.dim,)
        weight = self.weight[idx].view(view)
        bias = self.bias[idx].view(view) if self.bias is not None else None
        return self._normalise(x, weight, bias)

    def select(self, length: int) -> "LengthNorm":
        """An ordinary (single-length) copy of the norm that ``length`` would use."""
        single = LengthNorm(self.dim, (), self.kind, self.eps).to(self.weight.device)
        with torch.no_grad():
            k = int(self.index(length, 1)) if self.is_length_specific else None
            single.weight.copy_(self.weight[k] if k is not None else self.weight)
            if self.bias is not None:
                single.bias.copy_(self.bias[k] if k is not None else self.bias)
        return single

    def extra_repr(self) -> str:
        return f"{self.dim}, kind={self.kind}, lengths={self.lengths or 'shared'}, eps={self.eps}"


def fused_add_norm(hidden: Tensor, residual: Tensor | None, norm: nn.Module,
                   obs_len: ObsLen = None) -> tuple[Tensor, Tensor]:
    """Mamba's add → norm: ``residual += hidden`` (kept in fp32), return ``(norm(residual), residual)``."""
    residual = hidden.float() if residual is None else residual + hidden.float()
    if isinstance(norm, LengthNorm):
        out = norm(residual.to(norm.weight.dtype), obs_len)
    else:
        out = norm(residual.to(norm.weight.dtype))
    return out, residual

