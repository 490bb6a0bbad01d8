"""No method sees a hidden step: perturbing the source outside the visible window changes nothing.

For each source the harness reads — built-in scenes in memory, AV2 files, AV1 files — a scene is
copied with every step outside the visible window of ``obs_len`` changed (the future, and history
older than ``obs_len``: positions, and velocities and headings where the format stores them) and,
for the file formats, written to disk and read back. At every protocol length the truncated model
inputs must be bitwise equal, and so must the predictions of every registered method on both
backbones (tiny, untrained weights: the question is what reaches the network, not how well it
forecasts).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import AV1, AV2, TruncationProtocol, truncate_batch
from lengthbench.core.registry import METHODS
from lengthbench.data.av1 import read_av1_scene, write_av1_scene
from lengthbench.data.av2 import read_av2_scene, write_av2_scene
from lengthbench.data.datasets import get_dataset
from lengthbench.data.features import extract_sample
from lengthbench.data.sample import collate
from lengthbench.data.scene import Scene
from lengthbench.data.sim import generate_scene, get_sim_config

TARGET_KEYS = ("agent_fut_pos", "agent_fut_valid")  # what a method is scored against, never fed



def _perturbed(scene: Scene, protocol: TruncationProtocol, obs_len: int, seed: int) -> Scene:
    """``scene`` with every track's values changed at all steps outside ``[t_obs − obs_len, t_obs)``."""
    rng = np.random.default_rng(seed)
    hidden = np.ones(scene.num_steps, dtype=bool)
    hidden[protocol.t_obs - obs_len:protocol.t_obs] = False
    tracks = []
    for track in scene.tracks:
        change = hidden & track.valid
        positions, velocities, headings = track.positions.copy(), track.velocities.copy(), track.headings.copy()
        positions[change] += rng.normal(0.0, 3.0, (int(change.sum()), 2))
        velocities[change] += rng.normal(0.0, 2.0, (int(change.sum()), 2))
        headings[change] = rng.uniform(-np.pi, np.pi, int(change.sum()))
        tracks.append(dataclasses.replace(track, positions=positions, velocities=velocities, headings=headings))
    return dataclasses.replace(scene, tracks=tuple(tracks))


def _through_av2_files(scene: Scene, folder: Path) -> Scene:
    return read_av2_scene(write_av2_scene(scene, folder))


def _through_av1_files(scene: Scene, folder: Path) -> Scene:
    csv = write_av1_scene(scene, folder / "data", folder / "maps")
    margin = get_dataset("av1").feature_config.radius_m * 2 ** 0.5 + 20.0  # as the av1 dataset reads lanes
    return read_av1_scene(csv, folder / "maps", radius_m=margin)


SOURCES = {  # name -> (protocol, sim preset, reader through files or None, dataset whose features apply)
    "sim-av2": (AV2, "av2", None, "sim-av2"),
    "av2-files": (AV2, "av2", _through_av2_files, "sim-av2"),
    "sim-av1": (AV1, "av1", None, "sim-av1"),
    "av1-files": (AV1, "av1", _through_av1_files, "sim-av1"),
}


def _samples(source: str, obs_len: int, folder: Path) -> tuple[dict, dict]:
    """Samples (original, perturbed outside the window of ``obs_len``) of one scene of ``source``."""
    protocol, preset, through_files, dataset = SOURCES[source]
    scene = generate_scene(11, get_sim_config(preset))
    changed = _perturbed(scene, protocol, obs_len, seed=obs_len)
    if through_files is not None:
        scene, changed = through_files(scene, folder / "a"), through_files(changed, folder / "b")
    config = get_dataset(dataset).feature_config
    samples = [extract_sample(s, protocol, config) for s in (scene, changed)]
    assert not torch.equal(samples[0]["agent_fut_pos"], samples[1]["agent_fut_pos"]), "the perturbation missed"
    return samples[0], samples[1]


def _batches(source: str, obs_len: int, folder: Path) -> tuple[dict, dict]:
    """Truncated batches (original, perturbed) of one scene of ``source`` at ``obs_len``."""
    protocol = SOURCES[source][0]
    return tuple(truncate_batch(collate([s]), obs_len, protocol) for s in _samples(source, obs_len, folder))


def _cases():
    for source, (protocol, *_rest) in SOURCES.items():
        yield source, protocol


@pytest.fixture(scope="module")
def truncated(tmp_path_factory):
    """``{(source, obs_len): (batch, perturbed batch)}`` for every source and protocol length."""
    folder = tmp_path_factory.mktemp("sources")
    return {(source, n): _batches(source, n, folder / f"{source}-{n}")
            for source, protocol in _cases() for n in protocol.lengths}


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_truncated_inputs_do_not_depend_on_hidden_steps(truncated, source: str) -> None:
    protocol = SOURCES[source][0]
    for obs_len in protocol.lengths:
        batch, changed = truncated[(source, obs_len)]
        for key, value in batch.items():
            if key in TARGET_KEYS or not isinstance(value, torch.Tensor):
                continue
            assert torch.equal(value, changed[key]), f"{source} obs_len {obs_len}: {key} depends on a hidden step"


def test_perturbation_reaches_the_visible_window_boundary(tmp_path) -> None:
    """Guard for the test itself: in AV1 files the step before the window is perturbed, so the
    derived velocity at the oldest visible step differs before truncation — only the oldest-step
    rule of ``truncate_batch`` makes it equal."""
    obs_len, t0 = 10, AV1.t_obs - 10
    raw, raw_changed = _samples("av1-files", obs_len, tmp_path)
    focal_valid = raw["agent_hist_valid"][0]
    assert focal_valid[t0 - 1] and focal_valid[t0]
    assert not torch.equal(raw["agent_hist_vel"][0, t0], raw_changed["agent_hist_vel"][0, t0])
    batch, changed = (truncate_batch(collate([s]), obs_len, AV1) for s in (raw, raw_changed))
    assert torch.equal(batch["agent_hist_vel"], changed["agent_hist_vel"])
    assert bool(batch["kinematics_derived"].all())


def test_derived_kinematics_need_two_visible_steps() -> None:
    from fake_samples import random_sample

    sample = random_sample(torch.Generator().manual_seed(0), agents=3, lanes=2)
    sample["kinematics_derived"] = torch.tensor(True)
    with pytest.raises(ValueError, match="obs_len >= 2"):
        truncate_batch(collate([sample]), 1)


@pytest.mark.parametrize("backbone", ["demo", "hivt"])
@pytest.mark.parametrize("name", sorted(METHODS.names()))
def test_predictions_do_not_depend_on_hidden_steps(truncated, tiny_backbones, name: str, backbone: str) -> None:
    for protocol in (AV2, AV1):
        torch.manual_seed(0)
        context = MethodContext(protocol=protocol, dataset=f"sim-{protocol.name}", backbone=backbone,
                                backbone_size="tiny")
        method = METHODS.get(name)(context)
        method.train_mode(False)
        for source in (s for s, p in _cases() if p is protocol):
            for obs_len in protocol.lengths:
                batch, changed = truncated[(source, obs_len)]
                with torch.no_grad():
                    first, second = method.predict(batch, obs_len), method.predict(changed, obs_len)
                where = f"{name}/{backbone} on {source} at obs_len {obs_len}"
                assert torch.equal(first.traj, second.traj), where
                assert torch.equal(first.prob, second.prob), where
                if first.backfill is not None:
                    assert torch.equal(first.backfill, second.backfill), where
