"""The procedural scene generator: built-in data in the AV2 / AV1 formats.

``generate_scene(seed, config) -> Scene`` is a pure function of its arguments; see ``generate``
for the model and its numbers, ``config`` for every setting. Import the public API from here::

    from lengthbench.data.sim import SIM_AV2, generate_scene, write_sim_dataset

The long-range cues are switches named in ``MECHANISMS``; ``SIM_AV2.without("reaction_lag")`` is
the preset with one of them off (``generate_scene(seed, config)`` as usual).
"""

from lengthbench.data.sim.config import (
    AV1_CITIES,
    AV2_CITIES,
    GENERATOR_VERSION,
    LAYOUTS,
    MANEUVERS,
    MECHANISMS,
    SIM_AV1,
    SIM_AV2,
    SIM_CONFIGS,
    SimConfig,
    get_sim_config,
)
from lengthbench.data.sim.generate import (
    SimResult,
    generate_scene,
    generate_scenes,
    scene_seed,
    scene_summary,
    simulate_scene,
    translate_scene,
    write_sim_dataset,
)

__all__ = [
    "GENERATOR_VERSION",
    "AV1_CITIES",
    "AV2_CITIES",
    "LAYOUTS",
    "MANEUVERS",
    "MECHANISMS",
    "SIM_AV1",
    "SIM_AV2",
    "SIM_CONFIGS",
    "SimConfig",
    "SimResult",
    "generate_scene",
    "generate_scenes",
    "get_sim_config",
    "scene_seed",
    "scene_summary",
    "simulate_scene",
    "translate_scene",
    "write_sim_dataset",
]
