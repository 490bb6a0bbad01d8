"""The fixed, versioned scene set the probes run on (``SCENES_VERSION``).

The first ``count`` samples (windows ending at ``t_obs``) of the dataset's ``val`` split, in
batches of ``batch_size`` consecutive scenes cropped to their own largest scene (``collate``).
Built-in datasets fix them by their seeds and the generator's source digest, real ones by the
reader's sorted order; ``SceneSet.info`` holds that identity and every scene's id and agent and
lane counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Optional

from lengthbench.core.errors import UserError

__all__ = ["SCENES_VERSION", "DEFAULT_SCENES", "SceneSet", "load_scene_set"]

SCENES_VERSION: Final = "val-head-v1"  # the first N windows (ending at t_obs) of the val split
DEFAULT_SCENES: Final = 8

@dataclass
class SceneSet:
    """The fixed scene set: batches (on CPU) and what identifies them."""

    batches: list[dict]
    info: dict[str, Any]


def load_scene_set(dataset: str, count: int = DEFAULT_SCENES, batch_size: int = 1, data_root: Optional[str] = None,
                   cache_dir: Optional[str] = None) -> SceneSet:
    """The first ``count`` val windows of ``dataset`` in batches of ``batch_size`` (``SCENES_VERSION``)."""
    from lengthbench.core.registry import DATASETS
    from lengthbench.data.cache import load_split
    from lengthbench.data.sample import collate

    if count < 1 or batch_size < 1:
        raise UserError("efficiency: --scenes and --batch-size must be at least 1")
    if count < batch_size:
        raise UserError(f"efficiency: --scenes {count} is fewer than --batch-size {batch_size}; "
                        "give at least one batch")
    spec = DATASETS.get(dataset)
    data = load_split(dataset, "val", data_root=data_root, cache_dir=cache_dir, windows="end", size=count, log=None)
    if len(data) < count:
        raise UserError(f"efficiency: the {dataset} val split has {len(data)} windows, fewer than --scenes {count}")
    used = (count // batch_size) * batch_size
    samples = [data[i] for i in range(used)]
    batches = [collate(samples[i:i + batch_size]) for i in range(0, used, batch_size)]
    identity = spec.source_identity("val", spec.sources("val", data_root=data_root, size=count))
    info = {
        "version": SCENES_VERSION, "dataset": dataset, "split": "val", "count": used,
        "identity": identity,
        "scenario_ids": [str(s.get("scenario_id", "")) for s in samples],
        "agents": [int(s["agent_mask"].sum()) for s in samples],
        "lanes": [int(s["lane_mask"].sum()) for s in samples],
    }
    return SceneSet(batches=batches, info=info)
