"""Truncation protocols: how much history a predictor sees, and the one function that hides the rest.

A protocol fixes the dataset's timing (``hz``, ``t_obs`` observed steps, ``t_fut`` predicted steps)
and the observation lengths the paper evaluates (multiples of ``step``, i.e. ΔT in frames).
``truncate`` is the single place in the harness where history is hidden: it keeps the newest
``obs_len`` steps of every agent and masks the older ones (positions zeroed, valid False).
Any ``obs_len`` in ``1..t_obs`` is legal; the protocol's ``lengths`` are only the defaults.

**No value depends on a hidden step.** At ``obs_len = L`` a method may see the newest L history
steps and nothing derived from any other step:

- Positions are per-step measurements. Velocities and headings are per-step measurements where
  the source has them (AV2's columns; the generator's state plus its observation noise), so
  masking alone hides everything.
- AV1 has positions only; its reader derives velocity and heading by *backward* differences
  (step t uses steps t − 1 and t: causal, never the future) and leaves them zero where step
  t − 1 is not observed. For samples whose ``kinematics_derived`` is set, ``truncate_batch``
  then gives every visible step **without a visible predecessor** — the oldest step of the
  window, t0 = T − L, whose predecessor is hidden, and any step after a gap or at a track's
  start — the velocity and heading of the step after it, i.e. the forward difference over
  (t, t + 1), when that step is visible too; otherwise (the newest step, an isolated step) zero.
  So no value uses a hidden neighbour, and a masked history equals a physically truncated
  file. Derived samples need ``L >= 2``: the frame's rotation (the focal heading at the last
  step) is the direction of the last displacement.
- The frame (origin and rotation) is the focal agent's position and heading at the last observed
  step, which every ``L >= 1`` keeps (``L >= 2`` for derived kinematics, see above).
- Futures are targets only; no method input is computed from them.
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
    "MIN_DERIVED_OBS_LEN",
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
             protocol: TruncationProtocol | None = None, *,
             checked: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Hide all but the newest ``obs_len`` history steps of every agent.

    Args:
        history: ``[B, N, T, C]`` per-step agent states (positions, or any per-step features).
        valid: ``[B, N, T]`` bool validity of each step.
        obs_len: int, or LongTensor ``[B]`` giving each sample its own length.
        protocol: when given, ``obs_len`` is checked against ``1..protocol.t_obs`` and T must equal
            ``t_obs``; otherwise against ``1..T``.
        checked: the caller has checked a tensor ``obs_len`` already (skips the check's host read).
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
    if not checked:
        _check_tensor_lengths(obs_len, num_steps)
    keep = keep_mask(obs_len, num_steps, batch, history.device)  # [B, T]
    keep = keep[:, None, :]  # [B, 1, T]
    new_valid = valid & keep
    new_history = history * keep[..., None].to(history.dtype)
    return new_history, new_valid


# Batch keys holding per-step history (see lengthbench.data.sample); truncate_batch hides their old steps.
_HISTORY_KEYS = ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading")
# Per-step values that a derived-kinematics reader (AV1) computes from the step before.
_DERIVED_KEYS = ("agent_hist_vel", "agent_hist_heading")
# Derived headings need two visible positions (see the module docstring).
MIN_DERIVED_OBS_LEN: Final = 2


def _orphans_from_next(value: torch.Tensor, valid: torch.Tensor, orphan: torch.Tensor) -> torch.Tensor:
    """``value`` ``[B, N, T(, C)]`` with each ``orphan`` step ``[B, N, T]`` set to the next step's
    value where that step is visible (``valid``, truncated), else zero."""
    steps = valid.shape[-1]
    has_next = torch.roll(valid, shifts=-1, dims=2)
    has_next[..., steps - 1] = False  # the newest step has no visible successor
    newer = torch.roll(value, shifts=-1, dims=2)
    fill = has_next if value.dim() == 3 else has_next.unsqueeze(-1)
    at = orphan if value.dim() == 3 else orphan.unsqueeze(-1)
    return torch.where(at, torch.where(fill, newer, torch.zeros_like(newer)), value)


def truncate_batch(batch: dict, obs_len: ObsLen, protocol: TruncationProtocol | None = None) -> dict:
    """A shallow copy of a Batch whose history is truncated to ``obs_len`` by ``truncate``.

    Every per-step history tensor (positions, velocities, headings) is masked with the same
    ``agent_hist_valid``; futures, lanes and metadata are shared with the input batch.
    ``obs_len`` may be an int or a LongTensor ``[B]``. For samples with ``kinematics_derived``
    (AV1) a visible step without a visible predecessor takes the velocity and heading of the step
    after it (module docstring), and ``obs_len`` must be at least ``MIN_DERIVED_OBS_LEN``.
    """
    valid = batch["agent_hist_valid"]
    out = dict(batch)
    for key in _HISTORY_KEYS:
        value = batch[key]
        history = value.unsqueeze(-1) if value.dim() == 3 else value
        truncated, new_valid = truncate(history, valid, obs_len, protocol)
        out[key] = truncated.squeeze(-1) if value.dim() == 3 else truncated
    out["agent_hist_valid"] = new_valid
    derived = batch.get("kinematics_derived")
    if derived is not None and bool(derived.any()):
        size = valid.shape[0]
        lengths = (obs_len.to(valid.device).long().view(-1) if isinstance(obs_len, torch.Tensor)
                   else torch.full((size,), int(obs_len), device=valid.device))
        if bool((derived.bool() & (lengths < MIN_DERIVED_OBS_LEN)).any()):
            raise ValueError(
                f"observation length {int(lengths.min())} is impossible on data whose velocities and headings "
                f"are derived from positions (AV1): the frame's heading needs two visible steps; "
                f"choose obs_len >= {MIN_DERIVED_OBS_LEN}"
            )
        has_previous = torch.zeros_like(new_valid)
        has_previous[..., 1:] = new_valid[..., :-1]
        orphan = new_valid & ~has_previous & derived.bool().view(-1, 1, 1)  # [B, N, T]
        for key in _DERIVED_KEYS:
            out[key] = _orphans_from_next(out[key], new_valid, orphan)
    return out
