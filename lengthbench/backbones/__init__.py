"""Backbones. Importing this package registers them (``@register_backbone``): ``demo``."""

from .base import Backbone, DecoderOutput, LaneEncoding, SceneEncoding
from .demo import CONFIGS, DeMo, DeMoConfig, build_demo, load_demo_state_dict
from .layers.norms import LengthNorm

__all__ = [
    "Backbone", "DecoderOutput", "LaneEncoding", "SceneEncoding",
    "CONFIGS", "DeMo", "DeMoConfig", "build_demo", "load_demo_state_dict", "LengthNorm",
]
