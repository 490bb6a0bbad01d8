"""Shared fixtures."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def one_thread():
    """Tiny models: one intra-op thread is faster and immune to oversubscription on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def tiny_backbones(monkeypatch, one_thread):
    """Registers the size ``tiny`` of both backbones (a few thousand parameters) for this test."""
    from lengthbench.backbones import CONFIGS as DEMO_CONFIGS
    from lengthbench.backbones import HIVT_CONFIGS, DeMoConfig, HiVTConfig

    demo = DeMoConfig(hidden=16, num_heads=2, agent_blocks=1, scene_blocks=1, state_cross=1, state_mamba=1,
                      mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1, hybrid_mode_self=1, hybrid_mamba=1,
                      d_state=4, embed_hidden=8, lane_hidden=(16, 16), head_hidden=16, dense_hidden=8)
    monkeypatch.setitem(DEMO_CONFIGS, "tiny", demo)
    monkeypatch.setitem(HIVT_CONFIGS, "tiny", HiVTConfig(hidden=16, num_heads=2, num_temporal_layers=1,
                                                         num_global_layers=1))
