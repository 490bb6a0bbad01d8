"""Multi-process paths on gloo that the CPU can show (issue 20): a rank without validation samples,
gradients a loss reaches on one rank only, per-rank dropout, exact resume on two ranks, and the
scan and heads under bf16 autocast."""

from __future__ import annotations

import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from lengthbench.core.metrics import MetricAccumulator


def _init(rank: int, world: int, store: str) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)


def _on_two_ranks(worker, tmp_path, *extra) -> list:
    """Run ``worker(rank, world, store, out, *extra)`` on 2 gloo processes; what each rank saved."""
    out = str(tmp_path / "out")
    mp.spawn(worker, args=(2, str(tmp_path / "store"), out, *extra), nprocs=2, join=True)
    return [torch.load(f"{out}.{rank}", weights_only=True) for rank in (0, 1)]


def _reduce_with_an_empty_rank(rank: int, world: int, store: str, out: str) -> None:
    _init(rank, world, store)
    acc = MetricAccumulator()
    if rank == 0:  # rank 1 saw no sample: its local sums are empty
        acc.update({"minFDE_6": torch.tensor([1.0, 3.0])})
    acc.reduce_distributed()
    torch.save({"means": acc.means(), "count": acc.count}, f"{out}.{rank}")
    dist.destroy_process_group()


def test_metric_reduction_with_a_rank_that_saw_no_sample(tmp_path) -> None:
    for result in _on_two_ranks(_reduce_with_an_empty_rank, tmp_path):
        assert result["means"] == {"minFDE_6": 2.0} and result["count"] == 2


def _average_partial_gradients(rank: int, world: int, store: str, out: str) -> None:
    from lengthbench.engine.distributed import ReplicaSync

    _init(rank, world, store)
    used, unused = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2))
    loss = (used * (rank + 1)).sum() + (unused.sum() if rank == 0 else 0.0)  # `unused` only on rank 0
    loss.backward()
    ReplicaSync(True, world).average_gradients([used, unused])
    torch.save({"used": used.grad.clone(), "unused": unused.grad.clone()}, f"{out}.{rank}")
    dist.destroy_process_group()


def test_gradients_reached_on_one_rank_only_are_averaged_on_every_rank(tmp_path) -> None:
    for grads in _on_two_ranks(_average_partial_gradients, tmp_path):
        assert torch.equal(grads["used"], torch.full((3,), 1.5)) and torch.equal(grads["unused"], torch.full((2,), 0.5))


@pytest.mark.parametrize("scan", ["batched", "reference"])
def test_scan_runs_in_fp32_under_bf16_autocast(scan, one_thread) -> None:
    from lengthbench.backbones.layers.mamba import selective_scan_reference
    from lengthbench.backbones.layers.scan import selective_scan_batched

    function = selective_scan_batched if scan == "batched" else selective_scan_reference
    generator = torch.Generator().manual_seed(0)
    u, delta = torch.randn(3, 7, 4, generator=generator), torch.rand(3, 7, 4, generator=generator)
    A = -torch.rand(4, 5, generator=generator)
    B, C = torch.randn(3, 7, 5, generator=generator), torch.randn(3, 7, 5, generator=generator)
    D = torch.randn(4, generator=generator)
    plain = function(u, delta, A, B, C, D)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = function(u, delta, A, B, C, D)
    assert mixed.dtype == torch.float32 and torch.equal(mixed, plain)


def test_predictions_are_fp32_under_bf16_autocast() -> None:
    from types import SimpleNamespace

    from lengthbench.core.method import output_prediction

    output = SimpleNamespace(traj=torch.full((1, 6, 3, 2), 100.3, dtype=torch.bfloat16),
                             logits=torch.zeros(1, 6, dtype=torch.bfloat16))
    prediction = output_prediction(output)
    assert prediction.traj.dtype == torch.float32 and prediction.prob.dtype == torch.float32


def _dropout_draws(rank: int, world: int, store: str, out: str, run_dir: str) -> None:
    from pathlib import Path

    from fake_samples import FakeSamples

    from lengthbench.core.presets import PRESETS
    from lengthbench.engine.trainer import EpochTrainer
    from lengthbench.engine.trainer_protocol import TrainTask

    _init(rank, world, store)
    draws = []
    weight = torch.nn.Linear(2, 1)

    def loss(batch, epoch, step):
        draws.append(float(torch.rand(())))  # what dropout would draw this step
        return {"total": weight(batch["agent_hist_pos"][:, 0, -1]).pow(2).mean()}

    preset = PRESETS["smoke"].with_overrides({"batch_size": "2"})
    trainer = EpochTrainer(preset, Path(run_dir), torch.device("cpu"), seed=3, log=lambda s: None)
    trainer.fit(TrainTask(modules={"w": weight}, loss=loss), FakeSamples(8, seed=1, agents=3, lanes=2), stage="main")
    torch.save({"draws": draws, "weight": weight.weight.detach().clone()}, f"{out}.{rank}")
    dist.destroy_process_group()


def test_every_rank_draws_its_own_dropout_while_weights_stay_equal(tmp_path) -> None:
    first, second = _on_two_ranks(_dropout_draws, tmp_path, str(tmp_path / "run"))
    assert first["draws"] and first["draws"] != second["draws"]  # independent streams per rank
    assert torch.equal(first["weight"], second["weight"])  # replicas stay equal


class _Stopped(Exception):
    pass


def _train_two_ranks(rank: int, world: int, store: str, out: str, run_dir: str) -> None:
    """Each rank trains 3 epochs uninterrupted (``run_dir``/whole) and, separately, stopped before
    epoch 2 then resumed (``run_dir``/resumed); saves both runs' dropout draws and weights."""
    from pathlib import Path

    from fake_samples import FakeSamples

    from lengthbench.core.presets import PRESETS
    from lengthbench.engine.trainer import EpochTrainer
    from lengthbench.engine.trainer_protocol import TrainTask

    _init(rank, world, store)
    preset = PRESETS["smoke"].with_overrides({"batch_size": "2", "epochs": "3"})
    data = FakeSamples(8, seed=1, agents=3, lanes=2)

    def train(folder: str, resume: bool, stop_at: int | None) -> tuple[list, torch.Tensor]:
        torch.manual_seed(11)  # the same initial weights for every run
        weight, draws = torch.nn.Linear(2, 1), []

        def loss(batch, epoch, step):
            draws.append(float(torch.rand(())))  # what dropout would draw this step
            return {"total": weight(batch["agent_hist_pos"][:, 0, -1]).pow(2).mean()}

        def on_epoch_start(epoch: int) -> None:
            if epoch == stop_at:
                raise _Stopped

        trainer = EpochTrainer(preset, Path(run_dir) / folder, torch.device("cpu"), seed=3, resume=resume,
                               log=lambda s: None)
        try:
            trainer.fit(TrainTask(modules={"w": weight}, loss=loss, on_epoch_start=on_epoch_start), data,
                        stage="main")
        except _Stopped:
            pass
        return draws, weight.weight.detach().clone()

    whole_draws, whole = train("whole", False, None)
    first_draws, _ = train("resumed", False, 2)
    dist.barrier()  # as a restart would: rank 0 has written the last checkpoint before any rank reads it
    later_draws, resumed = train("resumed", True, None)
    torch.save({"whole_draws": whole_draws, "whole": whole, "resumed_draws": first_draws + later_draws,
                "resumed": resumed}, f"{out}.{rank}")
    dist.destroy_process_group()


def test_a_stopped_two_rank_run_resumes_exactly(tmp_path) -> None:
    """Under torchrun each rank restores its own RNG state: the resumed run draws the same dropout
    on every rank as the uninterrupted one and ends with the same weights."""
    ranks = _on_two_ranks(_train_two_ranks, tmp_path, str(tmp_path / "runs"))
    for rank in ranks:
        assert rank["resumed_draws"] == rank["whole_draws"]
        assert torch.equal(rank["resumed"], rank["whole"])
    assert ranks[0]["whole_draws"] != ranks[1]["whole_draws"]


def _find_ori_on_two_ranks(rank: int, world: int, store: str, out: str, roots: list) -> None:
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.runner import record_finder

    _init(rank, world, store)
    spec = RunConfig(method="it", dataset="sim-av2", preset="smoke", runs_dir=roots[rank])  # rank 1: an empty folder
    found = record_finder(spec)("ori", train_lengths=spec.train_lengths or (10, 20, 30, 40, 50))
    torch.save({"found": None if found is None else str(found)}, f"{out}.{rank}")
    dist.destroy_process_group()


def test_every_rank_takes_rank_0s_answer_to_a_record_lookup(tmp_path) -> None:
    """IT / DTO look for Ori's record mid-run: the ranks must agree (rank 0 looks, the rest follow),
    even when another rank would see a different folder (a record completing between lookups)."""
    from tests.helpers_ori import write_ori_record

    with_ori, empty = tmp_path / "with_ori", tmp_path / "empty"
    empty.mkdir()
    expected = str(write_ori_record(with_ori))
    assert [r["found"] for r in _on_two_ranks(_find_ori_on_two_ranks, tmp_path, [str(with_ori), str(empty)])] == [
        expected, expected]
