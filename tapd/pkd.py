"""PKD, progressive knowledge distillation (TaPD paper, Eq. for ``L_f``).

``L_f = 1/(L−1) Σ_τ ‖F_ag^τ − detach(F_ag^{τ+1})‖₁`` over the trained lengths in ascending order
(AV2 10→20→…→50, AV1 5→10→15→20; the paper's τ = 1…H indexes them): every student length is
aligned with the **next longer** trained length of the **same window** (same end time, hence the
same agent slots), and the teacher side is detached (one-way flow, long → short).

Choices where the paper is silent:

* The L1 "distance" of a pair is the mean absolute difference over the D feature channels of
  each agent (as ``F.l1_loss`` in the public code), averaged over the **real agents** only:
  agents that the student encoding marks valid (``agent_mask``: a real slot with at least one
  observed step in the student's window; that set is contained in the teacher's). Padded slots,
  and agents not observed at all in the student's window, do not contribute — the public code
  also averaged over padding.
* Pairs are averaged with equal weight (the paper's ``1/(H−1)``); a pair with no real agent
  contributes 0. With one trained length there is no pair and ``L_f = 0``.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["pkd_loss"]


def pkd_loss(features: Tensor, mask: Tensor, num_lengths: int) -> Tensor:
    """Adjacent-length feature alignment.

    Args:
        features: ``[L·B, N, D]`` all-agent features, length-major with lengths ascending
            (``lengthbench.backbones.multilength``).
        mask: ``[L·B, N]`` bool, real agents of each row (``SceneEncoding.agent_mask``).
        num_lengths: L.
    Returns:
        scalar ``L_f`` (0 with fewer than two lengths; keeps the graph).
    """
    if num_lengths < 2:
        return features.sum() * 0.0
    feats = features.view(num_lengths, -1, *features.shape[1:])  # [L, B, N, D]
    masks = mask.view(num_lengths, -1, mask.shape[-1])  # [L, B, N]
    student, teacher = feats[:-1], feats[1:].detach()  # [L-1, B, N, D]
    weight = (masks[:-1] & masks[1:]).to(features.dtype)  # [L-1, B, N]
    per_agent = (student - teacher).abs().mean(dim=-1)  # [L-1, B, N]
    per_pair = (per_agent * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp(min=1.0)  # [L-1]
    return per_pair.mean()
