"""Constant velocity (``cv``): the reference row that needs no training.

The focal agent's velocity is estimated from its observed positions only: the displacement
between the oldest and the newest valid step inside the last ``window_steps`` observed steps,
divided by the time between them (a finite-difference estimate that ignores the dataset's own
velocity field, so that cv, like every learned method, sees only what ``obs_len`` leaves it).
With a single valid step the velocity is zero. The prediction is one mode, probability 1, so
its K=6 metrics equal its K=1 metrics.

``window_steps`` defaults to 10 steps (1 s at 10 Hz), a common choice for CV baselines; with a
shorter history the window shrinks to what is observed.

Budget: none — cv trains nothing, so its record's ``training`` is empty and its config (and hash)
holds no preset; in a table it joins the section of every training setup as the reference row.
"""

from __future__ import annotations

import torch

from lengthbench.core.errors import UserError
from lengthbench.core.method import Method, Prediction
from lengthbench.core.registry import register_method


@register_method("cv")
class ConstantVelocity(Method):
    name = "cv"
    label = "CV"
    order = 0
    needs_training = False
    default_options = {"window_steps": 10}

    def __init__(self, context) -> None:
        super().__init__(context)
        if int(self.options["window_steps"]) < 1:  # 0 would extrapolate from the oldest step, not the newest
            raise UserError(f"cv: window_steps must be at least 1 (1: no velocity, the agent stays), got "
                            f"{self.options['window_steps']}")

    def fit(self, data, trainer) -> None:  # nothing to learn
        return None

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        pos = batch["agent_hist_pos"][:, 0]  # [B, T, 2]
        valid = batch["agent_hist_valid"][:, 0]  # [B, T]
        steps = pos.shape[1]
        window = min(int(self.options["window_steps"]), steps)
        index = torch.arange(steps, device=pos.device)
        in_window = valid & (index >= steps - window)[None]
        # Newest and oldest valid step within the window (index -1 when none is valid).
        newest = torch.where(in_window, index, -1).max(dim=1).values
        oldest = torch.where(in_window, index, steps).min(dim=1).values
        has_two = newest > oldest
        newest_c, oldest_c = newest.clamp_min(0), oldest.clamp_max(steps - 1)
        def gather(i: torch.Tensor) -> torch.Tensor:
            return pos.gather(1, i.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)
        span = (newest_c - oldest_c).clamp_min(1).to(pos.dtype)[:, None]
        velocity = torch.where(has_two[:, None], (gather(newest_c) - gather(oldest_c)) / span, torch.zeros_like(span))
        t_fut = self.protocol.t_fut
        horizon = torch.arange(1, t_fut + 1, device=pos.device, dtype=pos.dtype)
        last = gather(newest_c)
        traj = last[:, None, :] + horizon[None, :, None] * velocity[:, None, :]  # [B, T_f, 2]
        prob = torch.ones(pos.shape[0], 1, device=pos.device, dtype=pos.dtype)
        return Prediction(traj=traj[:, None], prob=prob)
