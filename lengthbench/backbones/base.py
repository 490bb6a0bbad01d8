"""The backbone contract: ``encode_lanes`` → ``encode`` → ``decode``, plus the training ``loss``.

A backbone maps a Batch (see ``lengthbench.data.sample``) and an observation length to
multi-modal trajectories of the focal agent. ``obs_len`` is an int or a LongTensor ``[B]`` (one
length per sample, so several lengths share one forward pass). **Masking equals truncation:** the
output on the full history with ``obs_len`` equals the output on the history physically cut to its
newest ``obs_len`` steps.

The lane encoding does not depend on ``obs_len``; a method that evaluates several lengths on one
batch computes it once with ``encode_lanes`` and passes it to every ``encode``.

``encode``'s ``norm_len`` (int or ``[B]``, default ``obs_len``) routes the length-specific norms
(``LengthNorm``) separately from what is seen: TaPD normalises a TBM-completed full history with
the norms of the length that was observed. It changes no masking.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Final, Mapping, Union

import torch
from torch import Tensor, nn

__all__ = ["ObsLen", "LaneEncoding", "SceneEncoding", "DecoderOutput", "Backbone", "obs_len_tensor", "resolve_lengths",
           "shared_lanes", "LANE_MEMO_KEY",
           "norm_len_tensor", "sized_config",
           "init_linear_and_norms_"]

ObsLen = Union[int, Tensor]


def resolve_lengths(obs_len: ObsLen, batch_size: int, num_steps: int,
                    device: torch.device) -> tuple[Tensor, tuple[int, ...]]:
    """``obs_len`` as a LongTensor ``[B]`` on ``device`` and as host ints (one per sample), checked
    to lie in ``1..num_steps``.

    An int costs no host read; a tensor exactly one (its values, read once here so that the
    encoders' length checks, trimming and grouping need none of their own)."""
    if isinstance(obs_len, Tensor):
        lengths = obs_len.to(device=device, dtype=torch.long).reshape(-1)
        if lengths.numel() != batch_size:
            raise ValueError(f"obs_len has {lengths.numel()} entries for a batch of {batch_size}; give one per sample")
        host = tuple(obs_len.reshape(-1).long().tolist())  # the one host read
    elif isinstance(obs_len, bool) or not isinstance(obs_len, int):
        raise ValueError(f"obs_len must be an int or a LongTensor [B], got {type(obs_len).__name__}")
    else:
        lengths = torch.full((batch_size,), obs_len, dtype=torch.long, device=device)
        host = (obs_len,) * batch_size
    if host and (min(host) < 1 or max(host) > num_steps):
        raise ValueError(f"observation lengths {sorted(set(host))} are impossible for a history of "
                         f"{num_steps} steps: each must be in 1..{num_steps}")
    return lengths, host


def obs_len_tensor(obs_len: ObsLen, batch_size: int, num_steps: int, device: torch.device) -> Tensor:
    """``obs_len`` as a LongTensor ``[B]``, checked to lie in ``1..num_steps`` (``resolve_lengths``)."""
    return resolve_lengths(obs_len, batch_size, num_steps, device)[0]


def norm_len_tensor(norm_len: ObsLen, batch_size: int, device: torch.device) -> Tensor:
    """The lengths whose norms a pass uses, as a LongTensor ``[B]``, without a host read: the
    length-specific norms take the nearest trained length of any value, so nothing to check."""
    if isinstance(norm_len, Tensor):
        if norm_len.numel() != batch_size:
            raise ValueError(f"norm_len has {norm_len.numel()} entries for a batch of {batch_size}; "
                             "give one per sample")
        return norm_len.to(device=device, dtype=torch.long).reshape(-1)
    return torch.full((batch_size,), int(norm_len), dtype=torch.long, device=device)


LANE_MEMO_KEY: Final = "lane_memo"


def shared_lanes(module: nn.Module, batch: dict, encode: Callable[[dict], "LaneEncoding"]) -> "LaneEncoding":
    """``encode(batch)``, computed once per module for all the lengths of an evaluation batch.

    The lanes do not depend on the observation length, so ``evaluate`` puts an empty dict under
    ``LANE_MEMO_KEY`` in each batch and every truncated copy of it (truncation keeps the lane
    tensors) finds the encoding there. An entry counts only for the very ``lane_points`` tensor it
    was computed from (a stacked or sliced batch has its own) and only without autograd, so
    training never sees a memo."""
    memo = batch.get(LANE_MEMO_KEY)
    if memo is None or torch.is_grad_enabled():
        return encode(batch)
    points = batch["lane_points"]
    hit = memo.get(id(module))
    if hit is not None and hit[0] is points:
        return hit[1]
    lanes = encode(batch)
    memo[id(module)] = (points, lanes)
    return lanes


@dataclass
class LaneEncoding:
    """Lane tokens, independent of the observation length.

    Attributes:
        tokens: ``[B, M, D]`` lane features with type and position embeddings added.
        mask: ``[B, M]`` bool, True for a real lane with at least one valid point.
    """

    tokens: Tensor
    mask: Tensor


@dataclass
class SceneEncoding:
    """The scene after the encoder, for one observation length per sample.

    Attributes:
        agent_tokens: ``[B, N, D]`` all agents after the scene encoder (focal at 0).
        lane_tokens: ``[B, M, D]`` lanes after the scene encoder.
        agent_mask: ``[B, N]`` bool, real agents with at least one valid kept step (attention keys).
        lane_mask: ``[B, M]`` bool, real lanes with a valid point.
        obs_len: ``[B]`` long, the observation length of each sample.
        agent_history: ``[B, N, D]`` per-agent history features before the scene encoder
            (the agent encoder's last-step token, zero for masked agents), for feature distillation.
    """

    agent_tokens: Tensor
    lane_tokens: Tensor
    agent_mask: Tensor
    lane_mask: Tensor
    obs_len: Tensor
    agent_history: Tensor | None = None

    @property
    def focal(self) -> Tensor:
        """``[B, D]`` the focal agent's token."""
        return self.agent_tokens[:, 0]

    @property
    def tokens(self) -> Tensor:
        """``[B, N + M, D]`` agents then lanes."""
        return torch.cat([self.agent_tokens, self.lane_tokens], dim=1)

    @property
    def key_mask(self) -> Tensor:
        """``[B, N + M]`` bool, True for tokens that may be attended to."""
        return torch.cat([self.agent_mask, self.lane_mask], dim=1)


@dataclass
class DecoderOutput:
    """Everything the decoder predicts. K modes, T_f future steps, N agents.

    Attributes:
        traj: ``[B, K, T_f, 2]`` final (hybrid-head) trajectories of the focal agent.
        logits: ``[B, K]`` final mode logits (softmax gives probabilities).
        scale: ``[B, K, T_f, 2]`` final Laplace scales.
        mode_traj, mode_logits, mode_scale: the mode-query head's outputs (same shapes).
        dense_traj: ``[B, T_f, 2]`` the state-query head's single trajectory.
        others_traj: ``[B, N-1, T_f, 2]`` other agents' trajectories, relative to their own position
            at the last observed step.
        mode_tokens: ``[B, K, D]`` mode queries before the mode head.
        attention: when asked, the decoder's cross-attention weights, each ``[B, heads, Q, S]``
            with S = N + M scene tokens; order: state-query blocks, mode-query blocks, hybrid blocks.
    """

    traj: Tensor
    logits: Tensor
    scale: Tensor
    mode_traj: Tensor
    mode_logits: Tensor
    mode_scale: Tensor
    dense_traj: Tensor
    others_traj: Tensor
    mode_tokens: Tensor | None = None
    attention: list[Tensor] | None = field(default=None)

    @property
    def prob(self) -> Tensor:
        """``[B, K]`` final mode probabilities."""
        return self.logits.softmax(dim=-1)


class Backbone(nn.Module, ABC):
    """Base class of every backbone. Subclasses set ``hidden_dim``, ``num_modes`` and ``t_fut``."""

    hidden_dim: int
    num_modes: int
    t_fut: int

    @abstractmethod
    def encode_lanes(self, batch: dict) -> LaneEncoding:
        """Lane tokens ``[B, M, D]`` and mask; independent of the observation length."""

    @abstractmethod
    def encode(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
               norm_len: ObsLen | None = None) -> SceneEncoding:
        """Encode the scene seeing only the newest ``obs_len`` history steps (int or ``[B]``),
        normalised with the length-specific norms of ``norm_len`` (default: ``obs_len``)."""

    @abstractmethod
    def decode(self, encoding: SceneEncoding, return_attention: bool = False) -> DecoderOutput:
        """Decode trajectories from a scene encoding."""

    @abstractmethod
    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """Training loss terms, with their sum under ``"total"``."""

    def forward(self, batch: dict, obs_len: ObsLen, return_attention: bool = False) -> DecoderOutput:
        return self.decode(self.encode(batch, obs_len), return_attention=return_attention)


def sized_config(config: Any, configs: Mapping[str, Any], family: str, **changes: Any) -> Any:
    """``config`` (a size name in ``configs`` or a config dataclass) with the non-None ``changes``
    applied (e.g. ``t_fut``, ``norm_lengths``); an unknown name is a ``ValueError`` listing the sizes."""
    if isinstance(config, str):
        if config not in configs:
            raise ValueError(f"unknown {family} size {config!r}: choose one of {', '.join(sorted(configs))}")
        config = configs[config]
    changes = {key: value for key, value in changes.items() if value is not None}
    return dataclasses.replace(config, **changes) if changes else config


@torch.no_grad()
def init_linear_and_norms_(module: nn.Module) -> None:
    """The Xavier initialisation DeMo, HiVT and the TBM share: every ``nn.Linear`` Xavier-uniform
    with zero bias, every LayerNorm/``LengthNorm`` unit weight and zero bias (in module order)."""
    from .layers.norms import LengthNorm

    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            nn.init.xavier_uniform_(sub.weight)
            if sub.bias is not None:
                nn.init.zeros_(sub.bias)
        elif isinstance(sub, (nn.LayerNorm, LengthNorm)):
            nn.init.ones_(sub.weight)
            if sub.bias is not None:
                nn.init.zeros_(sub.bias)

