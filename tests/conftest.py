"""Shared fixtures."""

from __future__ import annotations

import pytest
import torch

from tests.tiny_models import TINY_DEMO


@pytest.fixture
def one_thread():
    """Tiny models: one intra-op thread is faster and immune to oversubscription on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_demo():
    """For a module's in-process runs: the ``tiny`` DeMo size registered, one thread, no progress lines."""
    from lengthbench.backbones import CONFIGS

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(CONFIGS, "tiny", TINY_DEMO)
        patch.setenv("LENGTHBENCH_PROGRESS", "off")
        yield
    torch.set_num_threads(threads)


@pytest.fixture
def tiny_backbones(monkeypatch, one_thread):
    """Registers the size ``tiny`` of both backbones (a few thousand parameters) for this test."""
    from lengthbench.backbones import CONFIGS as DEMO_CONFIGS
    from lengthbench.backbones import HIVT_CONFIGS, HiVTConfig

    demo = TINY_DEMO
    monkeypatch.setitem(DEMO_CONFIGS, "tiny", demo)
    monkeypatch.setitem(HIVT_CONFIGS, "tiny", HiVTConfig(hidden=16, num_heads=2, num_temporal_layers=1,
                                                         num_global_layers=1))
