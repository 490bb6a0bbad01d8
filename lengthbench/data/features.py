"""Scene → Sample: the agent-centric, fixed-size tensors of ``lengthbench.data.sample``.

The extraction follows DeMo's AV2 preprocessing (specs/backbone_data.md §1.2), generalised to any
window end ``e`` (TaPD trains on several):

- **Frame**: origin at the focal agent's position at step ``e − 1``, x-axis along its heading
  there (the source's heading: measured in AV2 and the built-in scenes, derived from steps
  ``e − 2`` and ``e − 1`` in AV1; never from a later step, see ``lengthbench.core.protocol``).
  Positions and lane points are translated and rotated, velocities rotated, headings shifted by
  ``−theta`` and wrapped to (−π, π].
- **Agents**: valid at step ``e − 1`` and within ``radius_m`` (L2) of the origin; agents whose
  nearest in-range lane point is ``drop_agents_far_from_lanes_m`` or more away are dropped (the
  focal agent is always kept; the filter is skipped when no lane point is in range). Slot 0 is the
  focal agent, the rest are sorted by distance; at most ``max_agents``, padding masked.
- **History** = steps ``[e − t_obs, e)`` (steps before 0 are invalid and zero), **future** =
  steps ``[e, e + t_fut)`` (steps past the scenario's end are invalid and zero). The history is
  always the full standard ``t_obs`` steps: truncation to shorter lengths happens on the batch.
- **Lanes**: every lane's centerline resampled to ``lane_points`` points equally spaced by arc
  length; points outside the ``±radius_m`` box (in the frame) are invalid and zeroed; lanes without
  a valid point are dropped; the rest sorted by their nearest valid point, at most ``max_lanes``.

Everything is vectorised numpy over all tracks / lanes of a scene; ``SceneArrays`` holds the
frame-independent part (stacked tracks, resampled lanes) so several windows of one scene share it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Final, Literal, Optional, Sequence

import numpy as np
import torch

from lengthbench.core.errors import DataError
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.data.sample import AGENT_TYPE_IDS, LANE_TYPE_IDS
from lengthbench.data.scene import Kinematics, Scene, TrackCategory

__all__ = [
    "FEATURE_VERSION",
    "ExtractInfo",
    "FeatureConfig",
    "SceneArrays",
    "WINDOW_MODES",
    "extract_sample",
    "extract_with_info",
    "sample_windows",
    "window_ends",
    "wrap_angle",
]

# Bump whenever the meaning or layout of any Sample tensor changes: caches keyed by it rebuild.
# 2: ``kinematics_derived`` added; AV1 kinematics by backward differences; sim velocities measured.
FEATURE_VERSION: Final = 2

WindowMode = Literal["end", "all-ends"]
WINDOW_MODES: Final = ("end", "all-ends")

# Distances are rounded before sorting so that a rigid transform of the scene (which perturbs
# distances by ~1e-10 m) cannot reorder exact ties.
_SORT_DECIMALS: Final = 6


@dataclass(frozen=True)
class FeatureConfig:
    """Settings of the Scene → Sample extraction (all of them are part of the cache key).

    Attributes:
        radius_m: agents within this L2 distance of the origin, lane points within this ±box.
        max_agents: N, agent slots (focal included); further agents are dropped, farthest first.
        max_lanes: M, lane slots; further lanes are dropped, farthest first.
        lane_points: P, points per resampled centerline.
        drop_agents_far_from_lanes_m: drop non-focal agents whose nearest lane point is at least
            this far (DeMo: 5 m); ``None`` keeps every agent.
    """

    radius_m: float = 150.0
    max_agents: int = 64
    max_lanes: int = 256
    lane_points: int = 20
    drop_agents_far_from_lanes_m: Optional[float] = 5.0

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"FeatureConfig.radius_m must be positive, got {self.radius_m}")
        for name in ("max_agents", "max_lanes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FeatureConfig.{name} must be a positive integer, got {value!r}")
        if isinstance(self.lane_points, bool) or not isinstance(self.lane_points, int) or self.lane_points < 2:
            raise ValueError(f"FeatureConfig.lane_points must be an integer >= 2, got {self.lane_points!r}")
        far = self.drop_agents_far_from_lanes_m
        if far is not None and not far > 0:
            raise ValueError(
                f"FeatureConfig.drop_agents_far_from_lanes_m must be positive or None, got {far}"
            )

    def to_dict(self) -> dict:
        """JSON-ready settings (used in cache keys and manifests)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "FeatureConfig":
        return cls(**values)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap radians to (−π, π]."""
    return angle - 2.0 * np.pi * np.ceil((angle - np.pi) / (2.0 * np.pi))


# --------------------------------------------------------------------------------------------
# Frame-independent scene arrays
# --------------------------------------------------------------------------------------------


def _resample_polylines(lines: Sequence[np.ndarray], num_points: int) -> np.ndarray:
    """Resample polylines to ``num_points`` points equally spaced by arc length.

    Args:
        lines: L polylines, each ``[n_i, 2]`` with n_i >= 1 (a 1-point line repeats its point).
    Returns:
        ``[L, num_points, 2]`` float64.
    """
    if not lines:
        return np.zeros((0, num_points, 2))
    counts = np.array([len(line) for line in lines])
    points = np.concatenate(lines, axis=0)  # [Q, 2]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ends = starts + counts  # exclusive
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    seg[ends[:-1] - 1] = 0.0  # no length across lane boundaries
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # [Q], non-decreasing
    lengths = cum[ends - 1] - cum[starts]  # [L]
    fractions = np.linspace(0.0, 1.0, num_points)
    target = cum[starts, None] + fractions[None, :] * lengths[:, None]  # [L, P]
    index = np.searchsorted(cum, target, side="right") - 1
    low = starts[:, None]
    high = np.maximum(starts, ends - 2)[:, None]
    index = np.clip(index, low, high)
    nxt = np.minimum(index + 1, (ends - 1)[:, None])
    span = cum[nxt] - cum[index]
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = np.where(span > 0, (target - cum[index]) / span, 0.0)
    alpha = np.clip(alpha, 0.0, 1.0)[..., None]
    return points[index] * (1.0 - alpha) + points[nxt] * alpha


def _lane_candidates(scene: Scene, focal_box: np.ndarray, radius_m: float) -> list[int]:
    """Indices of lanes that may have a point inside the radius box of any focal position.

    A point on a polyline lies within half a segment of a vertex, and the ±R box around an origin
    lies within R·√2 of it, so a lane none of whose vertices is within ``R·√2 + max_segment / 2``
    (L∞) of the focal track's bounding box can never contribute a point: this only saves time on
    city-wide maps (AV1) and never changes a Sample.
    """
    if not scene.lanes:
        return []
    lines = [lane.centerline for lane in scene.lanes]
    counts = np.array([len(line) for line in lines])
    points = np.concatenate(lines, axis=0)
    lane_of_point = np.repeat(np.arange(len(lines)), counts)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    same_lane = lane_of_point[1:] == lane_of_point[:-1]
    max_seg = np.zeros(len(lines))
    np.maximum.at(max_seg, lane_of_point[1:][same_lane], seg[same_lane])
    margin = radius_m * np.sqrt(2.0) + 0.5 * max_seg[lane_of_point] + 1e-6  # [Q]
    low, high = focal_box
    inside = np.all((points >= low - margin[:, None]) & (points <= high + margin[:, None]), axis=1)
    hit = np.zeros(len(lines), dtype=bool)
    hit[lane_of_point[inside]] = True
    return np.flatnonzero(hit).tolist()


@dataclass(frozen=True, eq=False)
class SceneArrays:
    """The frame-independent arrays of one Scene, computed once and shared by its windows.

    Attributes:
        positions: ``[A, T, 2]`` city frame. headings: ``[A, T]``. velocities: ``[A, T, 2]``.
        valid: ``[A, T]`` bool. agent_type / agent_category: ``[A]`` int64. focal: focal row.
        lane_points: ``[L, P, 2]`` resampled centerlines (city frame) of the candidate lanes.
        lane_type: ``[L]`` int64. lane_intersection: ``[L]`` bool.
        kinematics_derived: the scene's velocities and headings are derived from positions (AV1).
    """

    scenario_id: str
    city: str
    where: str
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    agent_type: np.ndarray
    agent_category: np.ndarray
    focal: int
    lane_points: np.ndarray
    lane_type: np.ndarray
    lane_intersection: np.ndarray
    kinematics_derived: bool = False

    @classmethod
    def from_scene(cls, scene: Scene, config: FeatureConfig) -> "SceneArrays":
        tracks = scene.tracks
        positions = np.stack([t.positions for t in tracks])
        valid = np.stack([t.valid for t in tracks])
        focal = next(i for i, t in enumerate(tracks) if t.category == TrackCategory.FOCAL_TRACK)
        focal_pos = positions[focal][valid[focal]]
        where = scene.source or f"scenario {scene.scenario_id}"
        if focal_pos.shape[0] == 0:
            raise DataError(where, f"focal track {scene.focal_track_id!r} is never observed")
        box = np.stack([focal_pos.min(axis=0), focal_pos.max(axis=0)])
        keep = _lane_candidates(scene, box, config.radius_m)
        lanes = [scene.lanes[i] for i in keep]
        return cls(
            scenario_id=scene.scenario_id,
            city=scene.city,
            where=where,
            positions=positions,
            headings=np.stack([t.headings for t in tracks]),
            velocities=np.stack([t.velocities for t in tracks]),
            valid=valid,
            agent_type=np.array([AGENT_TYPE_IDS[t.object_type] for t in tracks], dtype=np.int64),
            agent_category=np.array([int(t.category) for t in tracks], dtype=np.int64),
            focal=focal,
            lane_points=_resample_polylines([lane.centerline for lane in lanes], config.lane_points),
            lane_type=np.array([LANE_TYPE_IDS[lane.lane_type] for lane in lanes], dtype=np.int64),
            lane_intersection=np.array([bool(lane.is_intersection) for lane in lanes], dtype=bool),
            kinematics_derived=scene.kinematics == Kinematics.DERIVED,
        )

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[1])


# --------------------------------------------------------------------------------------------
# One window
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExtractInfo:
    """What a Sample left out: candidates before the ``max_agents`` / ``max_lanes`` cut."""

    agents_in_range: int
    lanes_in_range: int


def _rotation(theta: float) -> np.ndarray:
    """``[2, 2]`` matrix M with ``p_frame = (p_city − origin) @ M``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _stable_order(distance: np.ndarray) -> np.ndarray:
    return np.argsort(np.round(distance, _SORT_DECIMALS), kind="stable")


def _frame_lanes(arrays: SceneArrays, origin: np.ndarray, rot: np.ndarray, radius: float):
    """Lanes in the frame: points ``[L', P, 2]`` (invalid zeroed), valid ``[L', P]``, kept idx."""
    points = (arrays.lane_points - origin) @ rot  # [L, P, 2]
    valid = np.all(np.abs(points) <= radius, axis=-1)  # [L, P]
    kept = np.flatnonzero(valid.any(axis=1))
    points = np.where(valid[kept, :, None], points[kept], 0.0)
    return points, valid[kept], kept


def _agent_rows(arrays: SceneArrays, t_last: int, frame_pos: np.ndarray, config: FeatureConfig,
                lane_xy: np.ndarray) -> np.ndarray:
    """Rows of the kept agents: focal first, then by distance; not yet cut to ``max_agents``.

    Args:
        frame_pos: ``[A, 2]`` every agent's position at ``t_last``, in the frame.
        lane_xy: ``[Q, 2]`` the valid lane points in the frame.
    """
    distance = np.linalg.norm(frame_pos, axis=1)  # [A]
    keep = arrays.valid[:, t_last] & (distance <= config.radius_m)
    far = config.drop_agents_far_from_lanes_m
    if far is not None and lane_xy.shape[0] > 0:
        rows = np.flatnonzero(keep)
        agents = frame_pos[rows]  # [K, 2]; squared distances via |a|² + |b|² − 2ab: [K, Q], no [K, Q, 2]
        gap_sq = (agents ** 2).sum(1)[:, None] + (lane_xy ** 2).sum(1)[None, :] - 2.0 * agents @ lane_xy.T
        keep[rows[gap_sq.min(axis=1) >= far * far]] = False
    keep[arrays.focal] = True
    others = np.flatnonzero(keep)
    others = others[others != arrays.focal]
    others = others[_stable_order(distance[others])]
    return np.concatenate([[arrays.focal], others]).astype(np.int64)


def _gather_steps(values: np.ndarray, valid: np.ndarray, steps: np.ndarray):
    """Take ``steps`` (may fall outside ``0..T-1``) along axis 1; outside steps are invalid.

    Args:
        values: ``[N, T, ...]``; valid: ``[N, T]``; steps: ``[S]``.
    Returns:
        ``([N, S, ...], [N, S])`` with invalid entries zeroed.
    """
    inside = (steps >= 0) & (steps < values.shape[1])
    clipped = np.clip(steps, 0, values.shape[1] - 1)
    taken_valid = valid[:, clipped] & inside[None, :]
    taken = values[:, clipped]
    mask = taken_valid.reshape(taken_valid.shape + (1,) * (taken.ndim - 2))
    return np.where(mask, taken, 0.0), taken_valid


def _pad(array: np.ndarray, size: int, dtype) -> np.ndarray:
    """Pad (or cut) the leading axis of ``array`` to ``size`` with zeros / False."""
    out = np.zeros((size,) + array.shape[1:], dtype=dtype)
    count = min(size, array.shape[0])
    out[:count] = array[:count]
    return out


def _extract(arrays: SceneArrays, protocol: TruncationProtocol, config: FeatureConfig,
             end_step: int) -> tuple[dict, ExtractInfo]:
    """One window of a scene; see the module docstring for the rules."""
    t_last = end_step - 1
    if not 1 <= end_step <= arrays.num_steps:
        raise ValueError(f"end_step {end_step} is outside 1..{arrays.num_steps} for {arrays.where}")
    if not arrays.valid[arrays.focal, t_last]:
        raise DataError(arrays.where, f"focal track is not observed at step {t_last} (window end {end_step})")
    origin = arrays.positions[arrays.focal, t_last].copy()
    theta = float(arrays.headings[arrays.focal, t_last])
    rot = _rotation(theta)

    lane_pts, lane_valid, lane_idx = _frame_lanes(arrays, origin, rot, config.radius_m)
    lane_dist = np.where(lane_valid, np.linalg.norm(lane_pts, axis=-1), np.inf).min(axis=1)
    lane_order = _stable_order(lane_dist)[: config.max_lanes]

    frame_now = (arrays.positions[:, t_last] - origin) @ rot  # [A, 2]
    rows = _agent_rows(arrays, t_last, frame_now, config, lane_pts[lane_valid])
    info = ExtractInfo(agents_in_range=int(rows.size), lanes_in_range=int(lane_idx.size))
    rows = rows[: config.max_agents]

    hist_steps = np.arange(end_step - protocol.t_obs, end_step)
    fut_steps = np.arange(end_step, end_step + protocol.t_fut)
    sub_valid = arrays.valid[rows]
    hist_pos, hist_valid = _gather_steps(arrays.positions[rows], sub_valid, hist_steps)
    hist_pos = np.where(hist_valid[..., None], (hist_pos - origin) @ rot, 0.0)
    hist_vel, _ = _gather_steps(arrays.velocities[rows], sub_valid, hist_steps)
    hist_vel = hist_vel @ rot
    hist_head, _ = _gather_steps(arrays.headings[rows], sub_valid, hist_steps)
    hist_head = np.where(hist_valid, wrap_angle(hist_head - theta), 0.0)
    fut_pos, fut_valid = _gather_steps(arrays.positions[rows], sub_valid, fut_steps)
    fut_pos = np.where(fut_valid[..., None], (fut_pos - origin) @ rot, 0.0)

    n, m = config.max_agents, config.max_lanes
    agent_mask = np.zeros(n, dtype=bool)
    agent_mask[: rows.size] = True
    lane_mask = np.zeros(m, dtype=bool)
    lane_mask[: lane_order.size] = True
    lane_src = lane_idx[lane_order]
    sample = {
        "agent_hist_pos": torch.from_numpy(_pad(hist_pos, n, np.float32)),
        "agent_hist_heading": torch.from_numpy(_pad(hist_head, n, np.float32)),
        "agent_hist_vel": torch.from_numpy(_pad(hist_vel, n, np.float32)),
        "agent_hist_valid": torch.from_numpy(_pad(hist_valid, n, bool)),
        "agent_fut_pos": torch.from_numpy(_pad(fut_pos, n, np.float32)),
        "agent_fut_valid": torch.from_numpy(_pad(fut_valid, n, bool)),
        "agent_type": torch.from_numpy(_pad(arrays.agent_type[rows], n, np.int64)),
        "agent_category": torch.from_numpy(_pad(arrays.agent_category[rows], n, np.int64)),
        "agent_mask": torch.from_numpy(agent_mask),
        "lane_points": torch.from_numpy(_pad(lane_pts[lane_order], m, np.float32)),
        "lane_valid": torch.from_numpy(_pad(lane_valid[lane_order], m, bool)),
        "lane_mask": torch.from_numpy(lane_mask),
        "lane_type": torch.from_numpy(_pad(arrays.lane_type[lane_src], m, np.int64)),
        "lane_intersection": torch.from_numpy(_pad(arrays.lane_intersection[lane_src], m, bool)),
        "origin": torch.from_numpy(origin.astype(np.float64)),
        "theta": torch.tensor(theta, dtype=torch.float64),
        "kinematics_derived": torch.tensor(bool(arrays.kinematics_derived)),
        "scenario_id": arrays.scenario_id,
        "city": arrays.city,
    }
    return sample, info


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def extract_with_info(scene: Scene | SceneArrays, protocol: TruncationProtocol, config: FeatureConfig,
                      end_step: Optional[int] = None) -> tuple[dict, ExtractInfo]:
    """``extract_sample`` plus how many agents / lanes were in range before the slot cut."""
    arrays = scene if isinstance(scene, SceneArrays) else SceneArrays.from_scene(scene, config)
    return _extract(arrays, protocol, config, protocol.t_obs if end_step is None else int(end_step))


def extract_sample(scene: Scene, protocol: TruncationProtocol, config: FeatureConfig,
                   end_step: Optional[int] = None) -> dict:
    """One Sample (``sample.py``'s keys, plus ``scenario_id``/``city`` strings) of a Scene.

    Args:
        scene: the whole scenario in the city frame.
        protocol: gives ``t_obs`` (history steps, the default ``end_step``) and ``t_fut``.
        config: radius, slot counts, lane points, agent filter.
        end_step: the window end e; history is steps ``[e − t_obs, e)``, future ``[e, e + t_fut)``.
    Returns:
        ``dict[str, Tensor]`` with N = ``config.max_agents``, M = ``config.max_lanes``,
        P = ``config.lane_points``, T_h = ``t_obs``, T_f = ``t_fut``.
    Raises:
        DataError: the focal track is not observed at step ``e − 1``.
    """
    return extract_with_info(scene, protocol, config, end_step)[0]


def window_ends(protocol: TruncationProtocol, windows: str) -> tuple[int, ...]:
    """The window ends of a mode: ``"end"`` → (t_obs,); ``"all-ends"`` → the protocol's lengths."""
    if windows == "end":
        return (protocol.t_obs,)
    if windows == "all-ends":
        return tuple(protocol.lengths)
    raise ValueError(f"unknown windows {windows!r}: choose one of {', '.join(WINDOW_MODES)}")


def sample_windows(scene: Scene, protocol: TruncationProtocol, config: FeatureConfig,
                   windows: str = "end") -> list[dict]:
    """The Samples of one scene: one per window end of ``windows`` (see ``window_ends``).

    ``"all-ends"`` gives the windows ending at the protocol's lengths (AV2: 10, 20, 30, 40, 50;
    AV1: 5, 10, 15, 20), as TaPD's public code trains on; each still holds ``t_obs`` history steps
    (those before step 0 invalid), so any (s, e) window is a truncation of the one ending at e.
    """
    arrays = SceneArrays.from_scene(scene, config)
    return [_extract(arrays, protocol, config, end)[0] for end in window_ends(protocol, windows)]
