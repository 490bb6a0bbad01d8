"""Truncation protocols: how much history a predictor sees, and the one function that hides the rest.

A protocol fixes the dataset's timing (``hz``, ``t_obs`` observed steps, ``t_fut`` predicted steps)
and the observation lengths the paper evaluates (multiples of ``step``, i.e. ΔT in frames).
``truncate`` is the single place in the harness where history is hidden: it keeps the newest
``obs_len`` steps of every agent and masks the older ones (positions zeroed, valid False).
Any ``obs_len`` in ``1..t_obs`` is legal; the protocol's ``lengths`` are only the defaults.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Sequence, Union

import torch

__all__ = [
    "TruncationProtocol",
    "AV1",
    "AV2",
    "PROTOCOLS",
    "get_protocol",
    "parse_lengths",
    "keep_mask",
    "truncate",
    "truncate_batch",
]


@dataclass(frozen=True)
class TruncationProtocol:
    """Timing and evaluation lengths of one dataset.

    Attributes:
        name: dataset family, ``"av1"`` or ``"av2"``.
        hz: sampling rate in frames per second.
        step: ΔT, the spacing of the evaluated observation lengths, in frames.
        t_obs: number of observed (history) steps in the standard setting.
        t_fut: number of predicted (future) steps.
        lengths: observation lengths evaluated by default, ascending, each in 1..t_obs.
    """

    name: str
    hz: int
    step: int
    t_obs: int
    t_fut: int
    lengths: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.hz <= 0 or self.step <= 0 or self.t_obs <= 0 or self.t_fut <= 0:
            raise ValueError(
                f"protocol {self.name!r}: hz, step, t_obs and t_fut must be positive, got "
                f"hz={self.hz}, step={self.step}, t_obs={self.t_obs}, t_fut={self.t_fut}"
            )
        if not self.lengths:
            raise ValueError(f"protocol {self.name!r}: lengths must not be empty")
        if tuple(sorted(set(self.lengths))) != tuple(self.lengths):
            raise ValueError(
                f"protocol {self.name!r}: lengths must be strictly ascending, got {self.lengths}"
            )
        for length in self.lengths:
            self.check_length(length)

    @property
    def t_total(self) -> int:
        """Steps in one scenario (history + future)."""
        return self.t_obs + self.t_fut

    def check_length(self, obs_len: int) -> int:
        """Return ``obs_len`` if it is a legal observation length, else raise ``ValueError``."""
        if isinstance(obs_len, bool) or not isinstance(obs_len, int) or not 1 <= obs_len <= self.t_obs:
            raise ValueError(
                f"observation length {obs_len!r} is impossible for {self.name}: "
                f"choose an integer in 1..{self.t_obs}"
            )
        return obs_len

    def nearest_length(self, obs_len: int, candidates: Sequence[int] | None = None) -> int:
        """The candidate length closest to ``obs_len`` (ties go to the longer one)."""
        pool = tuple(candidates) if candidates is not None else self.lengths
        return min(pool, key=lambda length: (abs(length - obs_len), -length))


AV2: Final = TruncationProtocol(name="av2", hz=10, step=10, t_obs=50, t_fut=60, lengths=(10, 20, 30, 40, 50))
AV1: Final = TruncationProtocol(name="av1", hz=10, step=5, t_obs=20, t_fut=30, lengths=(5, 10, 15, 20))
PROTOCOLS: Final = {"av1": AV1, "av2": AV2}


def get_protocol(name: str) -> TruncationProtocol:
    """The protocol of a dataset family; ``sim-av2`` and ``av2`` share one, as do the AV1 pair."""
    family = name.lower().removeprefix("sim-")
    if family not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}: choose one of {', '.join(sorted(PROTOCOLS))}")
    return PROTOCOLS[family]


def parse_lengths(text: str, protocol: TruncationProtocol) -> tuple[int, ...]:
    """Parse ``"10,20,30"`` or ranges ``"1-50"`` into validated, sorted, unique lengths."""
    lengths: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        bounds = part.split("-") if "-" in part.lstrip("-") else [part]
        try:
            values = [int(b) for b in bounds]
        except ValueError:
            raise ValueError(
                f"--lengths: {part!r} is not an integer or a range like 10-20; "
                f"give integers in 1..{protocol.t_obs}"
            ) from None
        if len(values) == 2:
            if values[0] > values[1]:
                raise ValueError(f"--lengths: range {part!r} is empty; write it low-high")
            values = list(range(values[0], values[1] + 1))
        for value in values:
            lengths.add(protocol.check_length(value))
    if not lengths:
        raise ValueError(f"--lengths: no length given; give integers in 1..{protocol.t_obs}")
    return tuple(sorted(lengths))


ObsLen = Union[int, torch.Tensor]


def keep_mask(obs_len: ObsLen, num_steps: int, batch_size: int | None = None,
              device: torch.device | None = None) -> torch.Tensor:
    """Boolean mask of the history steps that ``obs_len`` keeps.

    Args:
        obs_len: an int, or a per-sample LongTensor ``[B]`` (several lengths in one batch).
        num_steps: T, the number of history steps in the tensor.
        batch_size: B, needed when ``obs_len`` is an int.
    Returns:
        ``[B, T]`` bool, True for the newest ``obs_len`` steps of each sample.
    """
    steps = torch.arange(num_steps, device=device)
    if isinstance(obs_len, torch.Tensor):
        lengths = obs_len.to(device=device if device is not None else obs_len.device).long().view(-1, 1)
        return steps.to(lengths.device).view(1, -1) >= (num_steps - lengths)
    if batch_size is None:
        raise ValueError("keep_mask: batch_size is required when obs_len is an int")
    return (steps >= num_steps - obs_len).view(1, -1).expand(batch_size, num_steps)


def _check_tensor_lengths(obs_len: ObsLen, num_steps: int) -> None:
    if isinstance(obs_len, torch.Tensor):
        if obs_len.numel() and (int(obs_len.min()) < 1 or int(obs_len.max()) > num_steps):
            raise ValueError(
                f"observation lengths {obs_len.tolist()} are impossible: each must be in 1..{num_steps}"
            )
    elif isinstance(obs_len, bool) or not isinstance(obs_len, int) or not 1 <= obs_len <= num_steps:
        raise ValueError(f"observation length {obs_len!r} is impossible: choose an integer in 1..{num_steps}")


def truncate(history: torch.Tensor, valid: torch.Tensor, obs_len: ObsLen,
             protocol: TruncationProtocol | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Hide all but the newest ``obs_len`` history steps of every agent.

    Args:
        history: ``[B, N, T, C]`` per-step agent states (positions, or any per-step features).
        valid: ``[B, N, T]`` bool validity of each step.
        obs_len: int, or LongTensor ``[B]`` giving each sample its own length.
        protocol: when given, ``obs_len`` is checked against ``1..protocol.t_obs`` and T must equal
            ``t_obs``; otherwise against ``1..T``.
    Returns:
        ``(history, valid)`` of the same shapes, with hidden steps zeroed and marked invalid.
    """
    if history.dim() != 4 or valid.shape != history.shape[:3]:
        raise ValueError(
            f"truncate expects history [B, N, T, C] and valid [B, N, T]; got {tuple(history.shape)} "
            f"and {tuple(valid.shape)}"
        )
    batch, _, num_steps, _ = history.shape
    if protocol is not None:
        if num_steps != protocol.t_obs:
            raise ValueError(
                f"truncate: history has {num_steps} steps but protocol {protocol.name} observes {protocol.t_obs}"
            )
        if isinstance(obs_len, int):
            protocol.check_length(obs_len)
    _check_tensor_lengths(obs_len, num_steps)
    keep = keep_mask(obs_len, num_steps, batch, history.device)  # [B, T]
    keep = keep[:, None, :]  # [B, 1, T]
    new_valid = valid & keep
    new_history = history * keep[..., None].to(history.dtype)
    return new_history, new_valid


# Batch keys holding per-step history (see lengthbench.data.sample); truncate_batch hides their old steps.
_HISTORY_KEYS = ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading")


def truncate_batch(batch: dict, obs_len: ObsLen, protocol: TruncationProtocol | None = None) -> dict:
    """A shallow copy of a Batch whose history is truncated to ``obs_len`` by ``truncate``.

    Every per-step history tensor (positions, velocities, headings) is masked with the same
    ``agent_hist_valid``; futures, lanes and metadata are shared with the input batch.
    ``obs_len`` may be an int or a LongTensor ``[B]``.
    """
    valid = batch["agent_hist_valid"]
    out = dict(batch)
    for key in _HISTORY_KEYS:
        value = batch[key]
        history = value.unsqueeze(-1) if value.dim() == 3 else value
        truncated, new_valid = truncate(history, valid, obs_len, protocol)
        out[key] = truncated.squeeze(-1) if value.dim() == 3 else truncated
    out["agent_hist_valid"] = new_valid
    return out
