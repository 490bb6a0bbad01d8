"""OAF, the Observation-Adaptive Forecaster (TaPD paper, "Observation-Adaptive Forecaster").

What follows the paper exactly:

* **Parameter sharing (PS).** One backbone for every observation length
  (``build_backbone(context, norm_lengths=train_lengths)``): all encoder layers (agent Mamba,
  lane encoder, scene attention) and the whole decoder are shared; the encoder's normalisation
  layers are length-specific ``LengthNorm``s, each sample normalised by the norm of its own
  (nearest trained) length. Which norms are length-specific is the backbone's choice (DeMo:
  ``norm_f`` after the agent Mamba, ``norm1``/``norm2`` of every scene block, the final scene
  norm; see ``lengthbench/backbones/demo.py``).
* **Full-agent features.** ``F_ag^τ`` = every agent's token after the scene encoder
  (``SceneEncoding.agent_tokens`` ``[B, N, D]``), used by PKD (``tapd.pkd``).

Choices where the paper is silent:

* Several lengths of one window run in **one batched forward pass** (``forward_lengths``): the
  batch is stacked once per length (length-major, ``lengthbench.backbones.multilength.stack_views``),
  each copy truncated by ``truncate_batch`` with a per-sample ``obs_len`` LongTensor, and the lane
  encoding — which does not depend on the length — is computed once on the un-repeated batch and
  shared by all copies. Because masking equals truncation in the backbone, this equals separate
  forwards per length (tested in eval mode).
* ``norm_len`` lets a full-length (TBM-completed) input be normalised with the norms of another
  length (stage 3's ``finetune_norm=observed``): the backbone's ``encode(..., norm_len=...)``
  routes its length-specific norms by it, masking by ``obs_len``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from torch import Tensor, nn

from lengthbench.backbones.base import DecoderOutput, LaneEncoding, ObsLen, SceneEncoding
from lengthbench.backbones.multilength import StackedViews, stack_views
from lengthbench.core.method import MethodContext, build_backbone
from lengthbench.core.protocol import TruncationProtocol

__all__ = ["OAF", "StackedForward"]


@dataclass
class StackedForward:
    """The OAF on L lengths of B windows at once (length-major rows, ``R = L·B``).

    Attributes:
        views: the stacked batch (``views.batch``: ``R`` rows, each truncated to its length; loss
            targets come from it; ``views.obs_len`` ``[R]``).
        encoding: the scene encoding; ``agent_tokens`` ``[R, N, D]``, ``agent_mask`` ``[R, N]``.
        output: the decoder's output for all rows (``traj`` ``[R, K, T_f, 2]`` …).
        lengths: the L lengths, in stacking order (ascending).
    """

    views: StackedViews
    encoding: SceneEncoding
    output: DecoderOutput
    lengths: tuple[int, ...]


class OAF(nn.Module):
    """The shared backbone with length-specific encoder norms for ``lengths``.

    Args:
        context: the method context (backbone name and size, protocol).
        lengths: the trained observation lengths (ascending); each gets its own encoder norms.
    """

    def __init__(self, context: MethodContext, lengths: Sequence[int]) -> None:
        super().__init__()
        self.lengths = tuple(sorted(set(int(v) for v in lengths)))
        self.protocol: TruncationProtocol = context.protocol
        self.backbone = build_backbone(context, norm_lengths=self.lengths)

    def forward(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
                norm_len: int | None = None) -> tuple[DecoderOutput, SceneEncoding]:
        """One pass on an already truncated (or completed) batch.

        ``obs_len``: int or ``[B]``; ``norm_len``: normalise with this length's norms instead (None:
        ``obs_len``'s). Returns the decoder output and the scene encoding.
        """
        encoding = self.backbone.encode(batch, obs_len, lanes=lanes, norm_len=norm_len)
        return self.backbone.decode(encoding), encoding

    def forward_lengths(self, batch: dict, lengths: Sequence[int] | None = None) -> StackedForward:
        """All ``lengths`` (default: the trained ones) of every window in one batched pass.

        ``batch`` holds B full-history windows; the result has ``L·B`` rows, length-major.
        """
        lengths = tuple(sorted(set(lengths))) if lengths is not None else self.lengths
        views = stack_views(batch, lengths, self.protocol)
        encoding = self.backbone.encode(views.batch, views.obs_len, lanes=views.encode_lanes_once(self.backbone))
        return StackedForward(views=views, encoding=encoding, output=self.backbone.decode(encoding), lengths=lengths)

    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """The backbone's own prediction loss (regression + classification terms)."""
        return self.backbone.loss(batch, output)
