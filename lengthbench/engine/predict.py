"""Forecasts of a trained run on scenarios it was not scored on: a dataset split (the test split
included: history only, no future) or a folder of AV2 scenario folders, at any observation length.

The path is the evaluator's: Samples (the full standard history, agent-centric) are truncated to
``obs_len`` by ``core.protocol.truncate_batch`` and the method predicts from the truncated batch.
What differs is the output: the ``k`` most probable modes per scenario, turned back from the
Sample's frame (origin and rotation = the focal agent's state at the last observed step, stored in
the Sample as ``origin``/``theta``) into city coordinates, with their probabilities.

- ``Forecasts``: ``traj [S, K, T_f, 2]`` (city frame, float64) and ``prob [S, K]`` (most probable
  first, summing to 1) with each scenario's id, focal track id and city.
- ``forecast`` runs a method over ``(sample, focal track id)`` pairs, in batches (nothing but the
  current batch and the forecasts is held in memory).
- ``split_inputs`` reads a split through the feature cache; ``folder_inputs`` reads AV2 scenario
  folders directly (``read_av2_scene(expected_steps=None)``: 50-step test files and 110-step
  train/val files alike; the history is always steps ``0..t_obs-1``).
- ``write_forecasts`` (the long parquet table of ``FORECAST_COLUMNS``) and ``write_av2_submission``
  (the Argoverse 2 challenge file, built and validated by av2's own ``ChallengeSubmission``);
  both atomic.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch

from lengthbench.core.errors import DataError, UserError
from lengthbench.core.io import atomic_write_with
from lengthbench.core.method import Method, Prediction
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.data.sample import collate, to_device
from lengthbench.engine.evaluate import pad_modes

__all__ = ["Forecasts", "FORECAST_COLUMNS", "FORMATS", "to_city_frame", "top_modes", "forecast", "check_obs_len",
           "split_inputs", "folder_inputs", "focal_track_id", "write_forecasts", "write_av2_submission",
           "predict_record"]

# The parquet table, one row per scenario × mode × future step (see docs/results.md).
FORECAST_COLUMNS: Final = ("scenario_id", "track_id", "city", "obs_len", "mode", "probability", "step", "x", "y")
FORMATS: Final = ("parquet", "av2-submission")

SampleInput = tuple[dict, str]  # (a Sample, the focal agent's track id)


@dataclass
class Forecasts:
    """The focal agent's forecasts, per scenario, in city coordinates.

    Attributes:
        scenario_id, track_id, city: ``S`` strings each (track_id: the focal agent's).
        traj: ``[S, K, T_f, 2]`` float64, city frame; future step ``s`` is scenario timestep ``t_obs + s``.
        prob: ``[S, K]`` float64, most probable mode first, each row summing to 1.
        obs_len: the observed steps the method saw.
    """

    scenario_id: list[str]
    track_id: list[str]
    city: list[str]
    traj: np.ndarray
    prob: np.ndarray
    obs_len: int

    def __len__(self) -> int:
        return len(self.scenario_id)

    def table(self):
        """The long ``pyarrow.Table`` of ``FORECAST_COLUMNS``: one row per scenario × mode × step."""
        import pyarrow as pa

        scenes, modes, steps = self.traj.shape[:3]
        per_scene = modes * steps
        scene_index = np.repeat(np.arange(scenes), per_scene)

        def strings(values: Sequence[str]) -> "pa.Array":
            # plain strings in memory; the parquet writer dictionary-encodes them on disk
            return pa.array(np.asarray(list(values), dtype=object)[scene_index], pa.string())

        columns = {
            "scenario_id": strings(self.scenario_id),
            "track_id": strings(self.track_id),
            "city": strings(self.city),
            "obs_len": pa.array(np.full(scenes * per_scene, self.obs_len, dtype=np.int16)),
            "mode": pa.array(np.tile(np.repeat(np.arange(modes, dtype=np.int16), steps), scenes)),
            "probability": pa.array(np.repeat(self.prob.reshape(-1), steps)),
            "step": pa.array(np.tile(np.arange(steps, dtype=np.int16), scenes * modes)),
            "x": pa.array(self.traj[..., 0].reshape(-1)),
            "y": pa.array(self.traj[..., 1].reshape(-1)),
        }
        return pa.table(columns)


# ---------------------------------------------------------------------------------------------
# Frames and modes


def to_city_frame(points: np.ndarray, origin: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Undo the Sample's frame: ``p_city = p_frame @ R(theta)ᵀ + origin``.

    The features module maps ``p_frame = (p_city − origin) @ M`` with ``M = [[c, −s], [s, c]]``
    (``c, s = cos θ, sin θ``); ``M`` is a rotation, so its inverse is ``Mᵀ``.

    Args:
        points: ``[B, ..., 2]`` positions in each sample's frame.
        origin: ``[B, 2]`` the frames' origins in city coordinates.
        theta: ``[B]`` the frames' rotations (the focal headings), radians.
    Returns:
        ``[B, ..., 2]`` float64 city coordinates.
    """
    points = np.asarray(points, dtype=np.float64)
    shape = (points.shape[0],) + (1,) * (points.ndim - 2)
    cos = np.cos(np.asarray(theta, dtype=np.float64)).reshape(shape)
    sin = np.sin(np.asarray(theta, dtype=np.float64)).reshape(shape)
    origin = np.asarray(origin, dtype=np.float64).reshape(shape + (2,))
    x, y = points[..., 0], points[..., 1]
    return np.stack([x * cos - y * sin, x * sin + y * cos], axis=-1) + origin


def top_modes(prediction: Prediction, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` most probable modes, most probable first, probabilities renormalised to sum to 1.

    A method with fewer than ``k`` modes (cv has one) gets zero-probability copies of its least
    probable mode (``evaluate.pad_modes``, as the evaluator pads). Returns ``(traj [B, k, T_f, 2],
    prob [B, k])`` in float64.
    """
    padded = pad_modes(prediction, k)
    order = torch.argsort(padded.prob, dim=1, descending=True, stable=True)[:, :k]
    traj = padded.traj.gather(1, order[:, :, None, None].expand(-1, -1, *padded.traj.shape[2:])).double()
    prob = padded.prob.gather(1, order).double().clamp_min(0.0)
    total = prob.sum(dim=1, keepdim=True)
    uniform = torch.full_like(prob, 1.0 / k)
    prob = torch.where(total > 0, prob / total.clamp_min(torch.finfo(prob.dtype).tiny), uniform)
    return traj, prob


def check_obs_len(text: Optional[str], protocol: TruncationProtocol, min_obs_len: int = 1) -> int:
    """``--obs-len`` as a legal observation length (default: the full history, ``t_obs``);
    a ``UserError`` naming the value and the range otherwise."""
    if text is None:
        return protocol.t_obs
    try:
        value = int(str(text).strip())
    except ValueError:
        raise UserError(f"--obs-len {text!r} is not a whole number; "
                        f"give one in {min_obs_len}..{protocol.t_obs}") from None
    if not min_obs_len <= value <= protocol.t_obs:
        raise UserError(f"--obs-len {value} is impossible for the {protocol.name} protocol: give a whole number in "
                        f"{min_obs_len}..{protocol.t_obs}")
    return value


# ---------------------------------------------------------------------------------------------
# Running a method


def _batches(inputs: Iterable[SampleInput], size: int) -> Iterator[list[SampleInput]]:
    chunk: list[SampleInput] = []
    for item in inputs:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


@torch.inference_mode()
def forecast(method: Method, inputs: Iterable[SampleInput], protocol: TruncationProtocol, obs_len: int,
             k: int = 6, batch_size: int = 64, device: torch.device | str = "cpu") -> Forecasts:
    """The ``k`` most probable forecasts of ``method`` for every input, in city coordinates.

    Args:
        inputs: ``(Sample, focal track id)`` pairs (Samples with the full standard history).
        obs_len: the history is truncated to its newest ``obs_len`` steps (``truncate_batch``).
    Raises:
        UserError: there are no inputs, or a scenario id appears twice.
    """
    protocol.check_length(int(obs_len))
    if k < 1:
        raise UserError(f"--k {k}: give at least one mode")
    device = torch.device(device)
    method.train_mode(False)
    ids: list[str] = []
    tracks: list[str] = []
    cities: list[str] = []
    trajs: list[np.ndarray] = []
    probs: list[np.ndarray] = []
    for chunk in _batches(inputs, batch_size):
        batch = to_device(collate([sample for sample, _ in chunk]), device)
        prediction = method.predict(truncate_batch(batch, int(obs_len), protocol), int(obs_len))
        traj, prob = top_modes(prediction, k)
        origin, theta = batch["origin"].double().cpu().numpy(), batch["theta"].double().cpu().numpy()
        trajs.append(to_city_frame(traj.cpu().numpy(), origin, theta))
        probs.append(prob.cpu().numpy())
        ids += [str(s) for s in batch["scenario_id"]]
        cities += [str(c) for c in batch["city"]]
        tracks += [str(track) for _, track in chunk]
    if not ids:
        raise UserError("predict: no scenarios to predict")
    repeated = sorted(s for s, n in Counter(ids).items() if n > 1)
    if repeated:
        raise UserError(f"predict: scenario id(s) {', '.join(repeated[:3])} appear more than once; "
                        "give each scenario once")
    return Forecasts(scenario_id=ids, track_id=tracks, city=cities, traj=np.concatenate(trajs),
                     prob=np.concatenate(probs), obs_len=int(obs_len))


# ---------------------------------------------------------------------------------------------
# Inputs


def focal_track_id(source: Any) -> str:
    """The focal agent's track id of one ``data.datasets.Source``: read from the AV2 parquet's
    ``focal_track_id`` column or the AV1 CSV's AGENT rows (no map is read), generated for sim."""
    if source.reader == "av2":
        from lengthbench.data.av2 import scenario_files

        return _av2_focal_track_id(scenario_files(source.path)[0])
    if source.reader == "av1":
        return _av1_focal_track_id(Path(source.path))
    from lengthbench.data.datasets import load_source

    return str(load_source(source).focal_track_id)


def _av2_focal_track_id(parquet: Path) -> str:
    import pyarrow
    import pyarrow.parquet as pq

    try:
        column = pq.read_table(parquet, columns=["focal_track_id"]).column(0)
    except (pyarrow.ArrowException, OSError, KeyError) as error:
        raise DataError(parquet, f"its focal_track_id cannot be read ({type(error).__name__}); "
                                 "re-download the scenario") from None
    if len(column) == 0:
        raise DataError(parquet, "holds no rows; re-download the scenario")
    return str(column[0].as_py())


def _av1_focal_track_id(csv_path: Path) -> str:
    import pandas as pd

    try:
        table = pd.read_csv(csv_path, usecols=["TRACK_ID", "OBJECT_TYPE"], dtype=str, keep_default_na=False)
    except (ValueError, OSError, pd.errors.ParserError) as error:
        raise DataError(csv_path, f"its AGENT track cannot be read ({type(error).__name__})") from None
    agents = table.loc[table["OBJECT_TYPE"] == "AGENT", "TRACK_ID"].unique()
    if len(agents) != 1:
        raise DataError(csv_path, f"has {len(agents)} AGENT tracks; expected exactly one")
    return str(agents[0])


def split_inputs(dataset: str, split: str, data_root: Optional[str] = None, cache_dir: Optional[str] = None,
                 size: Optional[int] = None, workers: int = 1,
                 feature_config: Optional[Any] = None) -> tuple[int, Iterator[SampleInput]]:
    """``(count, inputs)`` of a split read through the feature cache (prepared if missing).

    Works on the test split, whose files hold the history only: the cache marks every future step
    invalid, and nothing here reads the future. ``size`` keeps the first ``size`` scenarios;
    ``feature_config`` (default: the dataset's) sets the Samples' slots and radius.
    """
    from lengthbench.data.cache import load_split
    from lengthbench.data.datasets import get_dataset

    spec = get_dataset(dataset)
    sources = spec.sources(split, data_root, size)
    data = load_split(dataset, split, data_root=data_root, cache_dir=cache_dir, windows="end", size=size,
                      feature_config=feature_config, workers=workers)

    def inputs() -> Iterator[SampleInput]:
        for index in range(len(data)):
            yield data[index], focal_track_id(sources[int(data.source_index[index])])

    return len(data), inputs()


def _scenario_folders(folder: Path) -> list[Path]:
    from lengthbench.data.av2 import scenario_files

    if not folder.is_dir():
        raise UserError(f"--scenarios {folder}: no such folder; give a folder of AV2 scenario folders "
                        "(<id>/scenario_<id>.parquet + log_map_archive_<id>.json)")
    if scenario_files(folder)[0].is_file():  # one scenario folder itself
        return [folder]
    found = sorted(p for p in folder.iterdir() if p.is_dir() and scenario_files(p)[0].is_file())
    if not found:
        raise UserError(f"--scenarios {folder}: holds no AV2 scenario folders (<id>/scenario_<id>.parquet + "
                        "log_map_archive_<id>.json); give the folder that holds them, e.g. <av2 root>/test")
    return found


def _folder_sample(scenario_dir: Path, protocol: TruncationProtocol, feature_config) -> SampleInput:
    """One scenario folder as ``(Sample, focal track id)``: history = steps ``0..t_obs-1``."""
    from lengthbench.data.av2 import read_av2_scene, scenario_files
    from lengthbench.data.features import extract_sample

    scene = read_av2_scene(scenario_dir, expected_steps=None)  # test files hold only the history
    if scene.num_steps < protocol.t_obs:
        raise DataError(scenario_files(scenario_dir)[0], f"has {scene.num_steps} timestamps; the history needs "
                                                          f"{protocol.t_obs}")
    return extract_sample(scene, protocol, feature_config, end_step=protocol.t_obs), scene.focal_track_id


def _folder_sample_task(task: tuple[str, TruncationProtocol, Any]) -> SampleInput:
    return _folder_sample(Path(task[0]), task[1], task[2])


def folder_inputs(folder: str | os.PathLike, dataset: str, workers: int = 1) -> tuple[int, Iterator[SampleInput]]:
    """``(count, inputs)`` of every AV2 scenario folder under ``folder`` (or ``folder`` itself), read
    with the feature settings of ``dataset`` (the record's: the model was trained on them).

    Raises:
        UserError: the folder does not exist or holds no scenario, or ``dataset`` does not have
            AV2's timing (its protocol is not ``av2``).
        DataError: a scenario file is unreadable (raised when that scenario is reached).
    """
    from lengthbench.data.datasets import get_dataset

    spec = get_dataset(dataset)
    if spec.protocol.name != "av2":
        raise UserError(f"--scenarios reads AV2 scenario folders, but {dataset} has the {spec.protocol.name} protocol "
                        f"({spec.protocol.t_obs} observed steps); use --dataset/--split for its own files")
    folders = _scenario_folders(Path(folder))
    tasks = [(str(path), spec.protocol, spec.feature_config) for path in folders]

    def inputs() -> Iterator[SampleInput]:
        if workers <= 1 or len(tasks) <= 1:
            yield from map(_folder_sample_task, tasks)
            return
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
            yield from pool.imap(_folder_sample_task, tasks, chunksize=8)

    return len(folders), inputs()


# ---------------------------------------------------------------------------------------------
# Writers


def write_forecasts(forecasts: Forecasts, path: str | os.PathLike,
                    metadata: Optional[Mapping[str, Any]] = None) -> Path:
    """The long parquet table (``Forecasts.table``) at ``path``, atomically; ``metadata`` is stored
    as JSON under the schema key ``lengthbench`` (``pyarrow.parquet.read_schema(path).metadata``)."""
    import pyarrow.parquet as pq

    table = forecasts.table()
    if metadata:
        table = table.replace_schema_metadata({"lengthbench": json.dumps(dict(metadata), sort_keys=True)})
    return atomic_write_with(path, lambda tmp: pq.write_table(table, tmp))


def write_av2_submission(forecasts: Forecasts, path: str | os.PathLike, t_fut: int) -> Path:
    """The Argoverse 2 motion-forecasting challenge parquet at ``path``, atomically, built by av2's
    ``ChallengeSubmission`` (which checks the ``[K, 60, 2]`` shapes and that each scenario's
    probabilities sum to 1) and written by its ``to_parquet``.

    Raises:
        UserError: the forecasts do not have the challenge's 60 future steps (an AV1-protocol run).
    """
    from av2.datasets.motion_forecasting.eval.submission import EXPECTED_PREDICTION_SHAPE, ChallengeSubmission

    steps = EXPECTED_PREDICTION_SHAPE[0]
    if t_fut != steps or forecasts.traj.shape[2] != steps:
        raise UserError(f"--format av2-submission needs {steps} future steps (the AV2 protocol); this run predicts "
                        f"{forecasts.traj.shape[2]}; use --format parquet")
    predictions = {
        scenario: (forecasts.prob[i], {track: forecasts.traj[i]})
        for i, (scenario, track) in enumerate(zip(forecasts.scenario_id, forecasts.track_id, strict=True))
    }
    try:
        submission = ChallengeSubmission(predictions=predictions)
    except ValueError as error:  # av2's own validation; our modes always pass it
        raise UserError(f"predict: av2 refused the submission: {error}") from None
    return atomic_write_with(path, lambda tmp: submission.to_parquet(tmp))



# ---------------------------------------------------------------------------------------------
# A record's forecasts, end to end (``lengthbench predict``)


def predict_record(record: Any, out: str | os.PathLike, *, dataset: Optional[str] = None, split: Optional[str] = None,
                   scenarios: Optional[str | os.PathLike] = None, data_root: Optional[str] = None,
                   cache_dir: Optional[str] = None, size: Optional[int] = None, obs_len: Optional[str | int] = None,
                   k: int = 6, fmt: str = "parquet", device: Optional[str] = None, workers: int = 1,
                   checkpoint: Optional[str] = None) -> tuple[Path, Forecasts]:
    """Load a recorded run (weights checked against the record's digest), forecast a split of
    ``dataset`` (default: the record's) or the AV2 scenario folders under ``scenarios`` at
    ``obs_len`` (default: the full history) and write them to ``out`` as ``fmt``. Either way the
    Samples have the feature settings of the record's dataset (slots, radius), the model's inputs.

    Returns ``(out, forecasts)``. Every bad input is a one-line ``UserError`` (``DataError`` for files).
    """
    from lengthbench.core.registry import DATASETS
    from lengthbench.engine.runner import load_trained_method, resolve_device

    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    if (split is None) == (scenarios is None):
        raise UserError("predict: give either --split S (of --dataset, default the record's) or --scenarios DIR")
    if Path(out).is_dir():
        raise UserError(f"--out {out} is a folder; give a file name, e.g. {Path(out) / 'forecasts.parquet'}")
    protocol = DATASETS.get(record.dataset).protocol
    source = dataset or record.dataset
    source_spec = DATASETS.get(source)
    if source_spec.protocol != protocol:
        raise UserError(f"--dataset {source} has the {source_spec.protocol.name} protocol, but the run "
                        f"{record.method}/{record.run_id} was trained on {record.dataset} ({protocol.name}); "
                        "give a dataset with the same timing")
    length = check_obs_len(obs_len, protocol, source_spec.min_obs_len if scenarios is None else 1)
    method, _, preset = load_trained_method(record, record.location or "<record>", checkpoint, data_root, cache_dir)
    target = resolve_device(device)
    method.to(target)
    if scenarios is not None:
        _, inputs = folder_inputs(scenarios, record.dataset, workers)
    else:
        # the Samples the model was trained on: the record's dataset's feature settings, whatever the split's dataset
        _, inputs = split_inputs(source, split, data_root, cache_dir, size, workers,
                                 feature_config=DATASETS.get(record.dataset).feature_config)
    forecasts = forecast(method, inputs, protocol, length, k=k, batch_size=preset.eval_batch_size, device=target)
    if fmt == "av2-submission":
        return write_av2_submission(forecasts, out, protocol.t_fut), forecasts
    metadata = {"record": str(record.location) if record.location else None, "method": record.method,
                "dataset": record.dataset, "config_hash": record.config_hash, "seed": record.seed,
                "inputs": str(scenarios) if scenarios is not None else f"{source}/{split}", "obs_len": length,
                "k": k, "frame": "city", "t_obs": protocol.t_obs, "t_fut": protocol.t_fut, "hz": protocol.hz}
    return write_forecasts(forecasts, out, metadata), forecasts
