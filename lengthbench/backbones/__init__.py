"""Backbones. Importing this package registers them (``@register_backbone``): ``demo``, ``hivt``."""

from .base import Backbone, DecoderOutput, LaneEncoding, SceneEncoding
from .demo import CONFIGS, DeMo, DeMoConfig, build_demo, load_demo_state_dict
from .hivt import CONFIGS as HIVT_CONFIGS
from .hivt import HiVT, HiVTConfig, build_hivt
from .layers.norms import LengthNorm

__all__ = [
    "Backbone", "DecoderOutput", "LaneEncoding", "SceneEncoding",
    "CONFIGS", "DeMo", "DeMoConfig", "build_demo", "load_demo_state_dict", "LengthNorm",
    "HIVT_CONFIGS", "HiVT", "HiVTConfig", "build_hivt",
]
