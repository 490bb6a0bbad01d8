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
  batch is repeated once per length (length-major, ``lengthbench.backbones.multilength``), each copy truncated by
  ``truncate_batch`` with a per-sample ``obs_len`` LongTensor, and the lane encoding — which does
  not depend on the length — is computed once on the un-repeated batch and shared by all copies.
  Because masking equals truncation in the backbone, this equals separate forwards per length
  (tested in eval mode).
* ``norm_length_override`` lets a full-length (TBM-completed) input be normalised with the
  norms of another length (stage 3's ``finetune_norm=observed``). The backbone has no argument
  for this, so it is done with forward pre-hooks on the ``LengthNorm`` modules that replace the
  ``obs_len`` they receive by one fixed length for the whole call (so one call serves one
  observed length; stage 3 therefore runs one OAF forward per length in that mode).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Sequence

import torch
from torch import Tensor, nn

from lengthbench.backbones.base import DecoderOutput, LaneEncoding, ObsLen, SceneEncoding
from lengthbench.backbones.layers.norms import LengthNorm
from lengthbench.core.method import MethodContext, Prediction, build_backbone
from lengthbench.backbones.multilength import lengths_grid, repeat_lanes, truncated_views
from lengthbench.core.protocol import TruncationProtocol

__all__ = ["OAF", "StackedForward", "norm_length_override"]


@dataclass
class StackedForward:
    """The OAF on L lengths of B windows at once (length-major rows, ``R = L·B``).

    Attributes:
        batch: ``R``-row Batch, each row truncated to its length (loss targets come from it).
        obs_len: ``[R]`` long, each row's observation length.
        encoding: the scene encoding; ``agent_tokens`` ``[R, N, D]``, ``agent_mask`` ``[R, N]``.
        output: the decoder's output for all rows (``traj`` ``[R, K, T_f, 2]`` …).
        lengths: the L lengths, in stacking order (ascending).
    """

    batch: dict
    obs_len: Tensor
    encoding: SceneEncoding
    output: DecoderOutput
    lengths: tuple[int, ...]


@contextlib.contextmanager
def norm_length_override(module: nn.Module, length: int | None) -> Iterator[None]:
    """Within the block, every ``LengthNorm`` inside ``module`` normalises as if ``obs_len`` were
    ``length`` (masking/truncation are unaffected). ``None`` overrides nothing."""
    if length is None:
        yield
        return

    def hook(_module: nn.Module, args: tuple, kwargs: dict):
        if "obs_len" in kwargs:
            kwargs = {**kwargs, "obs_len": int(length)}
        elif len(args) >= 2:
            args = (args[0], int(length), *args[2:])
        else:
            kwargs = {**kwargs, "obs_len": int(length)}
        return args, kwargs

    handles = [m.register_forward_pre_hook(hook, with_kwargs=True)
               for m in module.modules() if isinstance(m, LengthNorm) and m.is_length_specific]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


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

        ``obs_len``: int or ``[B]``; ``norm_len``: normalise with this length's norms instead
        (see ``norm_length_override``). Returns the decoder output and the scene encoding.
        """
        with norm_length_override(self.backbone, norm_len):
            encoding = self.backbone.encode(batch, obs_len, lanes=lanes)
        return self.backbone.decode(encoding), encoding

    def forward_lengths(self, batch: dict, lengths: Sequence[int] | None = None) -> StackedForward:
        """All ``lengths`` (default: the trained ones) of every window in one batched pass.

        ``batch`` holds B full-history windows; the result has ``L·B`` rows, length-major.
        """
        lengths = tuple(sorted(set(lengths))) if lengths is not None else self.lengths
        num = len(lengths)
        size = batch["agent_hist_pos"].shape[0]
        lanes = repeat_lanes(self.backbone.encode_lanes(batch), num)
        stacked, obs_len = truncated_views(batch, lengths_grid(lengths, size, batch["agent_hist_pos"].device),
                                           self.protocol)
        encoding = self.backbone.encode(stacked, obs_len, lanes=lanes)
        return StackedForward(batch=stacked, obs_len=obs_len, encoding=encoding,
                              output=self.backbone.decode(encoding), lengths=lengths)

    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """The backbone's own prediction loss (regression + classification terms)."""
        return self.backbone.loss(batch, output)

    @staticmethod
    def prediction(output: DecoderOutput) -> Prediction:
        """The AOI (focal) prediction: final trajectories and softmax mode probabilities."""
        return Prediction(traj=output.traj, prob=torch.softmax(output.logits.float(), dim=-1))
