"""History completion: ``X̂^H = Concat(X̃_C^τ, X^τ)`` (TaPD paper, TBM, "Decoder and temporal backfilling").

Given a batch truncated to τ and the TBM's hypotheses, the completed batch has the full
``T_h``-step window again:

* **Which agents are backfilled ("exists").** An agent is taken to exist in the hidden past when
  it is a real agent observed at the **oldest kept step** ``s = T_h − τ`` (it was already there
  when observation began). Agents that appear later inside the observed window are left as they
  are (their earlier steps stay invalid), and so are padded slots.
* **Which hypothesis.** For the OAF's input every backfilled agent (focal and others) takes its
  most probable hypothesis (as the public code does for the focal agent).
* **Continuity.** Hypotheses are offsets relative to the agent's position at ``s`` (its anchor),
  so the completed trajectory meets the observed one exactly at the junction; observed steps
  ``t ≥ s`` are copied through unchanged (positions, velocities, headings, validity).
* **Validity.** Completed steps ``t < s`` of backfilled agents are marked valid.
* **Velocities and headings** of completed steps come from finite differences of the completed
  positions (central differences, one-sided at the window's first step; step ``s − 1`` uses the
  observed position at ``s``), ``hz`` frames per second. The heading is the direction of that
  velocity, or the observed heading at the junction where the speed is below
  ``HEADING_MIN_SPEED`` (direction undefined when nearly static).
* **Derived kinematics** (samples with ``kinematics_derived``, AV1: velocities and headings are
  backward differences of positions, ``lengthbench.core.protocol``): completed steps follow the
  data's own convention instead, so that a completed input is featurised as a native full one:
  step ``t`` gets ``(p_t − p_{t−1})·hz`` and its direction (``atan2``, 0 where it is zero), the
  window's first step the values of the step after it (as ``truncate_batch`` gives a step without
  a visible predecessor), and the junction step ``s`` — which truncation had given the forward
  difference, its predecessor being hidden — its backward difference from the completed ``s − 1``.
  With the true past as the hypothesis, the completed batch then equals the untruncated one.
"""

from __future__ import annotations

from typing import Final

import torch
from torch import Tensor

from .tbm import TBMOutput, offsets_to_window

__all__ = ["complete_history", "focal_backfill", "finite_difference_velocity", "backward_difference_kinematics",
           "HEADING_MIN_SPEED"]

HEADING_MIN_SPEED: Final = 0.5  # m/s


def finite_difference_velocity(pos: Tensor, hz: float) -> Tensor:
    """``[..., T, 2] → [..., T, 2]``: central differences inside, one-sided at both ends (m/s)."""
    vel = torch.empty_like(pos)
    vel[..., 1:-1, :] = (pos[..., 2:, :] - pos[..., :-2, :]) * (hz / 2.0)
    vel[..., :1, :] = (pos[..., 1:2, :] - pos[..., :1, :]) * hz
    vel[..., -1:, :] = (pos[..., -1:, :] - pos[..., -2:-1, :]) * hz
    return vel


def backward_difference_kinematics(pos: Tensor, hz: float) -> tuple[Tensor, Tensor]:
    """``[..., T, 2]`` → velocities ``[..., T, 2]`` and headings ``[..., T]`` as a derived-kinematics
    reader gives them (AV1): ``(p_t − p_{t−1})·hz`` and its direction, step 0 taking step 1's."""
    vel = torch.empty_like(pos)
    vel[..., 1:, :] = (pos[..., 1:, :] - pos[..., :-1, :]) * hz
    vel[..., :1, :] = vel[..., 1:2, :]
    still = (vel == 0).all(dim=-1)  # 0, not atan2's ±π of a signed zero, as the reader gives it
    return vel, torch.where(still, torch.zeros((), dtype=vel.dtype), torch.atan2(vel[..., 1], vel[..., 0]))


def _gather_mode(offsets: Tensor, mode: Tensor) -> Tensor:
    """``[B, N, K, S, 2]``, ``[B, N]`` → ``[B, N, 1, S, 2]``."""
    return offsets.gather(2, mode[:, :, None, None, None].expand(-1, -1, 1, *offsets.shape[3:]))


def _backfilled(batch: dict, output: TBMOutput) -> Tensor:
    """``[B, N]`` bool: real agents observed at the oldest kept step ``s = T_h − τ`` (see above)."""
    valid = batch["agent_hist_valid"].bool()
    size, agents, steps = valid.shape
    start = (steps - output.obs_len).view(size, 1, 1).expand(-1, agents, 1)
    return valid.gather(2, start).squeeze(-1) & batch["agent_mask"].bool()


def complete_history(batch: dict, output: TBMOutput, hz: float) -> dict:
    """The batch with every backfilled agent's hidden prefix filled by its top hypothesis.

    Args:
        batch: truncated to ``output.obs_len`` (``[B]``); history tensors ``[B, N, T_h, …]``.
        output: the TBM's output on that batch.
        hz: frames per second (for velocities).
    Returns:
        a shallow copy of ``batch`` with ``agent_hist_pos/vel/heading/valid`` completed.
    """
    pos, vel = batch["agent_hist_pos"], batch["agent_hist_vel"]
    heading, valid = batch["agent_hist_heading"], batch["agent_hist_valid"].bool()
    size, agents, steps, _ = pos.shape
    start = (steps - output.obs_len).view(size, 1)  # s, [B, 1]
    exists = _backfilled(batch, output)
    top = output.logits.argmax(dim=-1)  # [B, N]
    # For existing agents the anchor is s; others are not filled, so any anchor is harmless there.
    prefix, in_prefix = offsets_to_window(_gather_mode(output.offsets, top), output.anchor,
                                          output.anchor_pos, steps)
    prefix = prefix.squeeze(2)  # [B, N, T, 2]
    fill = in_prefix & exists.unsqueeze(-1)  # [B, N, T]
    new_pos = torch.where(fill.unsqueeze(-1), prefix.to(pos.dtype), pos)
    fd_vel = finite_difference_velocity(new_pos, hz)
    new_vel = torch.where(fill.unsqueeze(-1), fd_vel, vel)
    junction_heading = heading.gather(2, start.unsqueeze(-1).expand(-1, agents, 1))  # [B, N, 1]
    speed = torch.linalg.vector_norm(fd_vel, dim=-1)
    fd_heading = torch.where(speed >= HEADING_MIN_SPEED, torch.atan2(fd_vel[..., 1], fd_vel[..., 0]),
                             junction_heading.expand_as(speed))
    new_heading = torch.where(fill, fd_heading.to(heading.dtype), heading)
    derived = batch.get("kinematics_derived")
    if derived is not None and bool(derived.any()):  # AV1: the data's own backward differences (docstring)
        bd_vel, bd_heading = backward_difference_kinematics(new_pos, hz)
        t = torch.arange(steps, device=pos.device).view(1, 1, steps)
        junction = (t == start.unsqueeze(-1)) & (start.unsqueeze(-1) >= 1) & exists.unsqueeze(-1)
        refill = (fill | junction) & derived.bool().view(size, 1, 1)  # [B, N, T]
        new_vel = torch.where(refill.unsqueeze(-1), bd_vel.to(vel.dtype), new_vel)
        new_heading = torch.where(refill, bd_heading.to(heading.dtype), new_heading)
    out = dict(batch)
    out["agent_hist_pos"] = new_pos
    out["agent_hist_vel"] = new_vel
    out["agent_hist_heading"] = new_heading
    out["agent_hist_valid"] = valid | fill
    return out


def focal_backfill(batch: dict, output: TBMOutput) -> tuple[Tensor, Tensor]:
    """All K completed focal histories, most probable first, observed steps copied through.

    Returns:
        ``[B, K, T_h, 2]`` histories (steps before the focal's oldest observed step from each
        hypothesis when the focal is backfilled, as in ``complete_history``; the observed positions
        elsewhere) and ``[B, K]`` probabilities (descending).
    """
    pos = batch["agent_hist_pos"][:, :1]  # [B, 1, T, 2]
    steps = pos.shape[2]
    prefix, in_prefix = offsets_to_window(output.offsets[:, :1], output.anchor[:, :1], output.anchor_pos[:, :1], steps)
    in_prefix = in_prefix & _backfilled(batch, output)[:, :1, None]  # exactly what the OAF is given
    hyps = torch.where(in_prefix[:, :, None, :, None], prefix, pos[:, :, None]).squeeze(1)  # [B, K, T, 2]
    prob = output.prob[:, 0]  # [B, K]
    order = prob.argsort(dim=-1, descending=True, stable=True)
    hyps = hyps.gather(1, order[:, :, None, None].expand(-1, -1, *hyps.shape[2:]))
    return hyps, prob.gather(1, order)
