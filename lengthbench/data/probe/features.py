"""The focal agent's own history as the probe's inputs: ``FocalHistory`` and its design matrices.

Everything is in the frame the cached Samples use (origin at the focal agent's last observed
position, x along its heading there; ``lengthbench.data.sample``), so a position at an older
step is already its displacement from the current position. One history step gives
``STEP_CHANNELS`` numbers: position x, y (m), velocity vx, vy (m/s), sin and cos of the heading
(relative to the frame) and the step's validity (1/0). Hidden or unobserved steps are all zero,
the same "padding" a Sample stores, so a model fit on full histories sees a truncated one as
padded.

Truncation goes through ``lengthbench.core.protocol.truncate_batch`` (the one place history is
hidden, with AV1's rule for steps whose predecessor is hidden), never a slice of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Iterable, Optional

import torch

from lengthbench.core.protocol import truncate_batch

__all__ = ["STEP_CHANNELS", "FocalHistory", "ChannelScale", "design_matrix"]

STEP_CHANNELS: Final = ("x", "y", "vx", "vy", "sin_heading", "cos_heading", "valid")
_FOCAL: Final = 0  # the focal agent's slot in a Sample


@dataclass(frozen=True)
class FocalHistory:
    """The focal agent of S samples: its full standard history and its future.

    Attributes:
        pos: ``[S, T_h, 2]`` f32 positions (zero where invalid). vel: ``[S, T_h, 2]`` f32 m/s.
        heading: ``[S, T_h]`` f32 radians. valid: ``[S, T_h]`` bool.
        derived: ``[S]`` bool, velocities/headings derived from positions (AV1).
        fut: ``[S, T_f, 2]`` f32 future positions. fut_valid: ``[S, T_f]`` bool.
    """

    pos: torch.Tensor
    vel: torch.Tensor
    heading: torch.Tensor
    valid: torch.Tensor
    derived: torch.Tensor
    fut: torch.Tensor
    fut_valid: torch.Tensor

    def __post_init__(self) -> None:
        size, steps = self.valid.shape
        expected = {"pos": (size, steps, 2), "vel": (size, steps, 2), "heading": (size, steps), "derived": (size,)}
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"FocalHistory.{name}: expected shape {shape}, got {tuple(getattr(self, name).shape)}")
        if self.fut.shape[0] != size or self.fut.shape[-1] != 2 or self.fut_valid.shape != self.fut.shape[:2]:
            raise ValueError(f"FocalHistory: fut {tuple(self.fut.shape)} / fut_valid {tuple(self.fut_valid.shape)} "
                             f"do not match {size} samples")

    @classmethod
    def from_samples(cls, samples: Iterable[dict]) -> "FocalHistory":
        """Slot 0 (the focal agent) of each Sample dict (``lengthbench.data.sample`` keys)."""
        rows = [{key: sample[key][_FOCAL] for key in ("agent_hist_pos", "agent_hist_vel", "agent_hist_heading",
                                                      "agent_hist_valid", "agent_fut_pos", "agent_fut_valid")}
                | {"kinematics_derived": torch.as_tensor(sample["kinematics_derived"])} for sample in samples]
        if not rows:
            raise ValueError("FocalHistory.from_samples: no samples")
        stack = {key: torch.stack([row[key] for row in rows]) for key in rows[0]}
        return cls(pos=stack["agent_hist_pos"].float(), vel=stack["agent_hist_vel"].float(),
                   heading=stack["agent_hist_heading"].float(), valid=stack["agent_hist_valid"].bool(),
                   derived=stack["kinematics_derived"].bool(), fut=stack["agent_fut_pos"].float(),
                   fut_valid=stack["agent_fut_valid"].bool())

    @classmethod
    def concat(cls, parts: Iterable["FocalHistory"]) -> "FocalHistory":
        parts = list(parts)
        return cls(**{name: torch.cat([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__})

    def __len__(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])

    @property
    def t_fut(self) -> int:
        return int(self.fut.shape[1])

    def subset(self, index: torch.Tensor) -> "FocalHistory":
        """The samples at ``index`` (``[K]`` long or ``[S]`` bool)."""
        return FocalHistory(**{name: getattr(self, name)[index] for name in self.__dataclass_fields__})

    def with_complete_future(self) -> "FocalHistory":
        """The samples whose whole future is observed (FDE needs the last step; AV2's and the built-in
        focal tracks always are)."""
        return self.subset(self.fut_valid.all(dim=1))

    def truncated(self, obs_len: int) -> "FocalHistory":
        """The history with all but the newest ``obs_len`` steps hidden (``truncate_batch``)."""
        batch = {"agent_hist_pos": self.pos[:, None], "agent_hist_vel": self.vel[:, None],
                 "agent_hist_heading": self.heading[:, None], "agent_hist_valid": self.valid[:, None],
                 "kinematics_derived": self.derived}
        out = truncate_batch(batch, obs_len)
        return FocalHistory(pos=out["agent_hist_pos"][:, 0], vel=out["agent_hist_vel"][:, 0],
                            heading=out["agent_hist_heading"][:, 0], valid=out["agent_hist_valid"][:, 0],
                            derived=self.derived, fut=self.fut, fut_valid=self.fut_valid)


def _step_features(history: FocalHistory) -> torch.Tensor:
    """``[S, T, C]`` raw per-step channels (``STEP_CHANNELS``), zero at invalid steps."""
    valid = history.valid.float()
    heading = history.heading
    channels = torch.cat([history.pos, history.vel, torch.sin(heading)[..., None], torch.cos(heading)[..., None],
                          valid[..., None]], dim=-1)
    return channels * valid[..., None]


@dataclass(frozen=True)
class ChannelScale:
    """One divisor per channel (``[C]``), from the training histories: the RMS of positions and of
    velocities over valid steps; headings and validity stay as they are. Dividing (no centring)
    keeps a hidden step exactly zero."""

    divisor: torch.Tensor

    @classmethod
    def fit(cls, history: FocalHistory) -> "ChannelScale":
        valid = history.valid
        def rms(values: torch.Tensor) -> float:
            picked = values[valid]  # [V, 2]
            return float(picked.pow(2).mean().sqrt().clamp_min(1e-6)) if picked.numel() else 1.0
        divisor = torch.tensor([rms(history.pos)] * 2 + [rms(history.vel)] * 2 + [1.0, 1.0, 1.0])
        return cls(divisor=divisor)


def design_matrix(history: FocalHistory, obs_len: int, width: Optional[int] = None,
                  scale: Optional[ChannelScale] = None) -> torch.Tensor:
    """The probe's inputs: the history truncated to ``obs_len``, its newest ``width`` steps flattened.

    Args:
        history: S focal histories of T steps.
        obs_len: steps left visible (``truncate_batch``); in 1..T.
        width: newest steps in the matrix (default ``obs_len``: a per-length probe sees only its
            window; ``T``: a fixed width, the hidden steps zero as at padding).
        scale: per-channel divisors (default: none).
    Returns:
        ``[S, width * C]`` f32, steps oldest first, ``C = len(STEP_CHANNELS)`` channels per step.
    """
    width = obs_len if width is None else width
    if not obs_len <= width <= history.num_steps:
        raise ValueError(f"design_matrix: need obs_len <= width <= {history.num_steps}, got {obs_len} and {width}")
    steps = _step_features(history.truncated(obs_len))[:, history.num_steps - width:]  # [S, width, C]
    if scale is not None:
        steps = steps / scale.divisor.to(steps.dtype)
    return steps.reshape(len(history), -1)
