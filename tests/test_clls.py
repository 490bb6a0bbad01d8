"""CLLS: the contrastive loss is minimal when the views agree and negatives matter, the gathered
multi-process loss equals the single-process one, the projection head stays out of inference,
a training run on fake samples, and a CLI smoke run."""

from __future__ import annotations

import importlib.util
import math
import os
import socket

import pytest
import torch
import torch.nn.functional as F
from fake_samples import FakeSamples
from helpers_batch import random_batch

from baselines.clls import CLLS, draw_view_lengths, multi_view_nt_xent, nt_xent_pair
from lengthbench.backbones.demo import CONFIGS
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import AV2, TruncationProtocol
from lengthbench.core.registry import DATASETS
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer
from tests.tiny_models import TINY_DEMO

TINY_PROTOCOL = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
TINY = TINY_DEMO
# The smoke preset, shrunk further so that the CLI smoke test stays within seconds.
SMOKE_SMALLER = ["--set", "preset.train_size=8", "--set", "preset.batch_size=4", "--set", "preset.val_size=4",
                 "--set", "preset.eval_batch_size=4"]
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4"})


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def tiny_batch(seed: int = 0) -> dict:
    return random_batch(batch_size=4, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=seed)


def orthonormal(batch: int, dim: int) -> torch.Tensor:
    return torch.eye(dim)[:batch]


def test_loss_is_minimal_when_views_agree() -> None:
    tau = 0.1
    z = orthonormal(4, 8)
    agreeing = multi_view_nt_xent(torch.stack([z, z]), tau)
    expected = math.log(1 + 6 * math.exp(-1 / tau))  # positive at 1/tau, 2B-2 = 6 negatives at 0
    assert float(agreeing) == pytest.approx(expected, abs=1e-6)
    torch.manual_seed(0)
    for _ in range(5):
        random_views = F.normalize(torch.randn(2, 4, 8), dim=-1)
        assert float(multi_view_nt_xent(random_views, tau)) > float(agreeing) + 1.0


def test_negatives_matter() -> None:
    z = orthonormal(4, 8)
    base = float(nt_xent_pair(z, z, z, z, 0, 0.1))
    hard = z.clone()
    hard[1] = z[0]  # scenario 1 now looks like scenario 0: a hard negative for anchor 0
    # anchors of scenarios 0 and 1 (half of the 2B) now have 3 candidates at the positive's similarity
    assert float(nt_xent_pair(hard, hard, hard, hard, 0, 0.1)) == pytest.approx(0.5 * math.log(3), abs=1e-3)
    assert base < 1e-3
    b = z.clone().requires_grad_(True)
    nt_xent_pair(z, b, z, b, 0, 0.1).backward()
    assert torch.count_nonzero(b.grad[1:]) > 0  # embeddings that are only negatives for anchor 0 get gradient


def test_three_views_average_the_pairs() -> None:
    torch.manual_seed(1)
    z = F.normalize(torch.randn(3, 5, 8), dim=-1)
    pairs = [nt_xent_pair(z[i], z[j], z[i], z[j], 0, 0.2) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert float(multi_view_nt_xent(z, 0.2)) == pytest.approx(float(sum(pairs) / 3), rel=1e-6)


def test_view_lengths_full_first_then_distinct_truncations() -> None:
    torch.manual_seed(0)
    grid = draw_view_lengths(8, (2, 4, 6), 2, batch_size=16)
    assert grid.shape == (3, 16) and bool((grid[0] == 8).all())
    assert bool((grid[1] != grid[2]).all()) and set(grid[1:].unique().tolist()) <= {2, 4, 6}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _gathered_worker(rank: int, world: int, port: int, z: torch.Tensor, out: dict) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    try:
        size = z.shape[1] // world
        local = z[:, rank * size:(rank + 1) * size].clone().requires_grad_(True)
        loss = multi_view_nt_xent(local, 0.1)
        loss.backward()
        out[rank] = (loss.item(), local.grad.clone())
    finally:
        dist.destroy_process_group()


def test_gathered_loss_equals_the_single_process_loss() -> None:
    import torch.multiprocessing as mp

    torch.manual_seed(2)
    z = F.normalize(torch.randn(3, 6, 8), dim=-1)  # 3 views, global batch 6 over 2 ranks
    full = z.clone().requires_grad_(True)
    loss = multi_view_nt_xent(full, 0.1)
    loss.backward()
    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_gathered_worker, args=(2, _free_port(), z, out), nprocs=2, join=True)
        results = dict(out)
    assert (results[0][0] + results[1][0]) / 2 == pytest.approx(loss.item(), rel=1e-5)
    # each rank's gradient, averaged over the 2 ranks as the trainer does, is the global gradient
    gathered = torch.cat([results[0][1], results[1][1]], dim=1) / 2
    assert torch.allclose(gathered, full.grad, atol=1e-6)


def test_fit_then_predict_and_the_head_stays_out_of_inference(context, tmp_path) -> None:
    method = CLLS(context)
    assert method.views == 2 and method.pool == (2, 4, 6)
    run = EpochTrainer(PRESET, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2", log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10), val=None), run)
    assert set(method.state_dict()) == {"backbone", "head"}
    inference = method.inference_module(4)
    head_params = {id(p) for p in method.head.parameters()}
    assert not head_params & {id(p) for p in inference.parameters()}
    assert sum(p.numel() for p in inference.parameters()) == sum(p.numel() for p in method.backbone.parameters())
    method.train_mode(False)
    assert inference(tiny_batch()).shape == (4, 6, 6, 2)


def _sim_missing() -> str:
    if "sim-av2" not in DATASETS:
        return "dataset sim-av2 is not registered yet"
    if importlib.util.find_spec("lengthbench.data.sim.generate") is None:
        return "sim-av2's generator (lengthbench.data.sim.generate) is not written yet"
    return ""


@pytest.mark.skipif(bool(_sim_missing()), reason=_sim_missing() or "sim-av2 ready")
def test_smoke_run_writes_a_record_with_every_length(tmp_path) -> None:
    from lengthbench.cli import main

    code = main(["run", "--method", "clls", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir",
                 str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache"), *SMOKE_SMALLER])
    assert code == 0
    records = ResultStore(tmp_path / "runs").find(method="clls")
    assert len(records) == 1 and set(records[0].metrics) == set(AV2.lengths)
