"""Random Samples with every key of ``lengthbench.data.sample`` (for trainer/evaluator tests)."""

from __future__ import annotations

import torch
from torch.utils.data import Dataset


def random_sample(generator: torch.Generator, agents: int = 4, lanes: int = 6, points: int = 20,
                  t_obs: int = 50, t_fut: int = 60) -> dict:
    steps = torch.arange(-t_obs + 1, t_fut + 1, dtype=torch.float32)
    velocity = torch.randn(agents, 1, 2, generator=generator) * 3
    positions = steps[None, :, None] * velocity * 0.1 + torch.randn(agents, 1, 2, generator=generator) * 5
    positions[0] -= positions[0, t_obs - 1].clone()
    return {
        "agent_hist_pos": positions[:, :t_obs].contiguous(),
        "agent_hist_heading": torch.zeros(agents, t_obs),
        "agent_hist_vel": velocity.expand(agents, t_obs, 2).contiguous(),
        "agent_hist_valid": torch.ones(agents, t_obs, dtype=torch.bool),
        "agent_fut_pos": positions[:, t_obs:].contiguous(),
        "agent_fut_valid": torch.ones(agents, t_fut, dtype=torch.bool),
        "agent_type": torch.zeros(agents, dtype=torch.long),
        "agent_category": torch.tensor([3] + [1] * (agents - 1)),
        "agent_mask": torch.ones(agents, dtype=torch.bool),
        "lane_points": torch.randn(lanes, points, 2, generator=generator) * 20,
        "lane_valid": torch.ones(lanes, points, dtype=torch.bool),
        "lane_mask": torch.ones(lanes, dtype=torch.bool),
        "lane_type": torch.zeros(lanes, dtype=torch.long),
        "lane_intersection": torch.zeros(lanes, dtype=torch.bool),
        "origin": torch.zeros(2, dtype=torch.float64),
        "theta": torch.zeros((), dtype=torch.float64),
        "kinematics_derived": torch.zeros((), dtype=torch.bool),
        "scenario_id": f"fake-{int(torch.randint(0, 10**9, (1,), generator=generator))}",
        "city": "nowhere",
    }


class FakeSamples(Dataset):
    """``size`` random Samples, fixed by ``seed``."""

    def __init__(self, size: int, seed: int = 0, **shape) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.samples = [random_sample(generator, **shape) for _ in range(size)]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        return self.samples[index]
