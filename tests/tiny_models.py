"""The ``tiny`` DeMo size the tests train in seconds (a few thousand parameters): one definition for all."""

from __future__ import annotations

from lengthbench.backbones import DeMoConfig

__all__ = ["TINY_DEMO"]

TINY_DEMO = DeMoConfig(hidden=16, num_heads=2, agent_blocks=1, scene_blocks=1, state_cross=1, state_mamba=1,
                       mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1, hybrid_mode_self=1, hybrid_mamba=1,
                       d_state=4, embed_hidden=8, lane_hidden=(16, 16), head_hidden=16, dense_hidden=8)
