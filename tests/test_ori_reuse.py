"""IT's full-length model and DTO's teacher are Ori's model (``baselines.ori.fit_as_ori``).

Trained in their own run they equal Ori's weights of the same seed bit for bit (Ori's
initialisation, batches and loss); with Ori's record in the runs folder they are taken from it,
its training counts kept (``adopted_from``), and the run's metrics are exactly those of the run
that trained them. Real runs of the tiny DeMo on a tiny built-in split.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lengthbench.core.config import RunConfig
from lengthbench.engine.checkpoint import load_checkpoint
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import run_method

TINY_PRESET = {"backbone_size": "tiny", "train_size": 8, "val_size": 4, "batch_size": 4, "eval_batch_size": 4,
               "epochs": 2, "warmup_epochs": 1}
TRAIN_LENGTHS = (30, 50)


def _spec(method: str, root: Path, cache: Path) -> RunConfig:
    return RunConfig(method=method, dataset="sim-av2", preset="smoke", preset_overrides=TINY_PRESET,
                     train_lengths=TRAIN_LENGTHS, lengths=(10, 30, 50), runs_dir=str(root), cache_dir=str(cache),
                     device="cpu")


@pytest.fixture(scope="module")
def runs(tiny_demo, tmp_path_factory):
    """Ori, then IT and DTO beside it (``with_ori``) and in a folder without it (``alone``)."""
    base = tmp_path_factory.mktemp("ori_reuse")
    cache, with_ori, alone = base / "cache", base / "with_ori", base / "alone"
    quiet = {"log": lambda line: None}
    records = {"ori": run_method(_spec("ori", with_ori, cache), **quiet)}
    for method in ("it", "dto"):
        records[method, "alone"] = run_method(_spec(method, alone, cache), **quiet)
        records[method, "with_ori"] = run_method(_spec(method, with_ori, cache), **quiet)
    return {"with_ori": ResultStore(with_ori), "alone": ResultStore(alone)}, records


def _run_dir(store: ResultStore, record) -> Path:
    return store.run_dir(record.dataset, record.method, record.config_hash, record.seed)


def _assert_equal_weights(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    assert all(torch.equal(a[key], b[key]) for key in a)


def test_trained_in_their_own_run_they_are_oris_model_bit_for_bit(runs) -> None:
    stores, records = runs
    ori = load_checkpoint(_run_dir(stores["with_ori"], records["ori"]) / "model.pt")["modules"]["backbone"]
    it = load_checkpoint(_run_dir(stores["alone"], records["it", "alone"]) / "model.pt")["modules"]
    _assert_equal_weights(it["len50"], ori)
    teacher = _run_dir(stores["alone"], records["dto", "alone"]) / "checkpoints" / "teacher" / "final.pt"
    _assert_equal_weights(load_checkpoint(teacher)["modules"]["teacher"], ori)
    assert records["it", "alone"].notes["full_length_model"].startswith("trained here as stage 'len50' exactly as Ori")
    assert "exactly as Ori" in records["dto", "alone"].notes["teacher"]


@pytest.mark.parametrize("method, stage, model", [("it", "len50", "len50"), ("dto", "teacher", "teacher")])
def test_beside_oris_record_they_are_taken_from_it_with_the_same_result(runs, method, stage, model) -> None:
    stores, records = runs
    taken, trained, ori = records[method, "with_ori"], records[method, "alone"], records["ori"]
    assert taken.config_hash == trained.config_hash, "where the model came from is not part of the config"
    assert taken.metrics == trained.metrics
    ori_path = f"sim-av2/ori/{ori.config_hash}-s0/record.json"  # relative to the runs folder
    entry = taken.training["models"][model]
    (adopted,) = [s for s in entry["stages"] if s["stage"] == stage]
    ori_stage = ori.training["models"]["backbone"]["stages"][0]
    assert adopted["adopted_from"] == ori_path and adopted["loaded"]
    assert {k: adopted[k] for k in ("updates", "batches", "samples", "planned_updates")} == {
        k: ori_stage[k] for k in ("updates", "batches", "samples", "planned_updates")}
    assert [p["minFDE_6"] for p in entry["val_curve"]] == [
        p["minFDE_6"] for p in ori.training["models"]["backbone"]["val_curve"]]
    assert not (_run_dir(stores["with_ori"], taken) / "checkpoints" / stage).exists(), "it was not trained again"
    assert "adopted_from" not in trained.training["models"][model]["stages"][0]


def test_only_a_planned_stage_can_be_adopted(tmp_path) -> None:
    from lengthbench.core.presets import PRESETS
    from lengthbench.engine.trainer import EpochTrainer

    trainer = EpochTrainer(PRESETS["smoke"], tmp_path, torch.device("cpu"), log=lambda line: None)
    with pytest.raises(ValueError, match="only a stage of the method's training plan"):
        trainer.adopt("len50", {"updates": 4}, "elsewhere/record.json")


def test_a_record_whose_training_differs_from_the_plan_is_not_taken() -> None:
    from types import SimpleNamespace

    from baselines.ori import _adoption_mismatch
    from lengthbench.core.budget import StagePlan, plan_budget

    plan = plan_budget([StagePlan("len50", model="len50")], "updates", epochs=2, steps_per_epoch=2, updates=4)
    record = SimpleNamespace(training={"protocol": "updates", "steps_per_epoch": 2})
    assert _adoption_mismatch(record, {"updates": 4}, plan, "len50") is None
    halved = SimpleNamespace(training={"protocol": "updates", "steps_per_epoch": 1})  # e.g. two processes
    assert "4 updates of 1 batches per epoch" in _adoption_mismatch(halved, {"updates": 4}, plan, "len50")
    assert _adoption_mismatch(record, {}, plan, "len50") == "it holds no training counts"


def test_the_recipe_version_is_in_the_config_of_it_and_dto_only(runs) -> None:
    _, records = runs
    assert records["it", "alone"].config["recipe_version"] == records["dto", "alone"].config["recipe_version"] == 1
    assert "recipe_version" not in records["ori"].config, "Ori's hash (and its committed records) unchanged"


@pytest.mark.parametrize("damage", ["model", "record"])
def test_a_record_that_cannot_be_read_or_verified_is_not_found(tmp_path, damage) -> None:
    """``auto`` then trains the model as Ori instead of failing the run late (IT looks at its last stage)."""
    from lengthbench.engine.runner import record_finder
    from tests.helpers_ori import write_ori_record

    path = write_ori_record(tmp_path)
    find = record_finder(RunConfig(method="it", dataset="sim-av2", preset="smoke", runs_dir=str(tmp_path)))
    assert find("ori", train_lengths=(10, 20, 30, 40, 50)) == path
    (path.parent / "model.pt" if damage == "model" else path).write_bytes(b"not what was written")
    assert find("ori", train_lengths=(10, 20, 30, 40, 50)) is None
