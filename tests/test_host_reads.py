"""Host reads (device → host synchronisations) per encoder pass and per evaluation, counted on
the CPU by ``lengthbench.engine.host_reads.count_host_reads`` (what a GPU run would wait for;
``.cpu()`` copies are invisible on the CPU, see that module). The models take their GPU path
(``_as_on_a_gpu``): on CPU only, the lane encoder packs the blank lanes at the cost of one read."""

from __future__ import annotations

import pytest
import torch
from fake_samples import random_sample
from helpers_batch import random_batch

from lengthbench.backbones import build_demo, build_hivt
from lengthbench.backbones.layers.lane_encoder import set_blank_packing
from lengthbench.backbones.modules.demo_encoder import _rows_by_group
from lengthbench.core.config import RunConfig
from lengthbench.core.protocol import AV2, truncate_batch
from lengthbench.data.sample import collate
from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.host_reads import count_host_reads
from lengthbench.engine.runner import build_method
from tapd.tbm import TBM, TBMConfig
from tests.tiny_models import TINY_DEMO

MIXED = torch.tensor([10, 50, 30, 10])  # one length per sample: several groups in one pass


def _as_on_a_gpu(*roots: torch.nn.Module):
    """The lane encoders' device path of a GPU (no blank-lane packing, which is CPU-only)."""
    for root in roots:
        set_blank_packing(root, False)
    return roots[0]


def _batch() -> dict:
    return random_batch(batch_size=4, agents=6, lanes=5, points=20, t_hist=50, t_fut=60, seed=3)


@pytest.mark.parametrize("obs_len", [50, 10, MIXED], ids=["int50", "int10", "per-sample"])
def test_a_demo_encoder_pass_reads_the_device_at_most_twice(obs_len, one_thread) -> None:
    model = _as_on_a_gpu(build_demo(TINY_DEMO, t_fut=60).eval())
    batch = truncate_batch(_batch(), 10, AV2) if isinstance(obs_len, int) and obs_len == 10 else _batch()
    with torch.no_grad(), count_host_reads() as reads:
        model.encode(batch, obs_len)
    # an int length: the group sizes only; a tensor: also its values, read once
    assert reads.total == (2 if isinstance(obs_len, torch.Tensor) else 1), dict(reads.counts)


def test_on_cpu_packing_the_blank_lanes_costs_one_read(one_thread) -> None:
    model = build_demo(TINY_DEMO, t_fut=60).eval()
    with torch.no_grad(), count_host_reads() as reads:
        model.encode(_batch(), 50)
    assert reads.total == 2, dict(reads.counts)


def test_the_tbm_pass_reads_the_device_at_most_twice(one_thread) -> None:
    config = TBMConfig.for_backbone(build_demo(TINY_DEMO, t_fut=60), "tiny", t_hist=50, norm_lengths=(10, 30))
    tbm = _as_on_a_gpu(TBM(config).eval())
    with torch.no_grad(), count_host_reads() as reads:
        tbm(_batch(), MIXED)
    assert reads.total <= 2, dict(reads.counts)


def test_a_hivt_encoder_pass_reads_the_sizes_of_all_its_graphs_at_once(one_thread) -> None:
    """HiVT's sparse graphs (observed steps, agent–agent, agent–lane and global edges, real
    agents) have data-dependent sizes: one read for all of them (``nonzero_many``), no length read."""
    from lengthbench.backbones import HiVTConfig

    model = build_hivt(HiVTConfig(hidden=16, num_heads=2, num_temporal_layers=1, num_global_layers=1),
                       t_fut=60).eval()
    with torch.no_grad(), count_host_reads() as reads:
        model.encode(_batch(), 30)
    assert reads.total == 1, dict(reads.counts)
    with torch.no_grad(), count_host_reads() as reads:
        model.encode(_batch(), MIXED)
    assert reads.total == 2, dict(reads.counts)


def test_nonzero_many_equals_one_nonzero_per_mask() -> None:
    from lengthbench.backbones.layers.hivt_attention import nonzero_many

    generator = torch.Generator().manual_seed(1)
    masks = [torch.rand(3, 4, 5, generator=generator) > 0.5, torch.zeros(2, 3, dtype=torch.bool),
             torch.rand(7, generator=generator) > 0.3]
    for got, mask in zip(nonzero_many(masks), masks, strict=True):
        assert all(torch.equal(a, b) for a, b in zip(got, torch.nonzero(mask, as_tuple=True), strict=True))


def test_rows_by_group_equals_a_nonzero_per_group() -> None:
    generator = torch.Generator().manual_seed(0)
    mask = torch.rand(7, 5, generator=generator) > 0.4
    host = (10, 30, 10, 50, 30, 30, 10)
    distinct = sorted(set(host))
    rows = _rows_by_group(mask, host, distinct)
    row_len = torch.tensor(host).repeat_interleave(5)
    for n, got in zip(distinct, rows, strict=True):
        assert torch.equal(got, (mask.reshape(-1) & (row_len == n)).nonzero().squeeze(-1))


def test_evaluation_adds_no_host_read_per_batch(one_thread) -> None:
    """Evaluating reads only what the model's own passes read: the metrics stay on the device
    until the end (then one transfer per length)."""
    method = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset="smoke"))[0]
    method.train_mode(False)
    _as_on_a_gpu(*method.modules().values())
    generator = torch.Generator().manual_seed(0)
    samples = [random_sample(generator) for _ in range(12)]
    lengths = (10, 50)
    with torch.inference_mode(), count_host_reads() as model_reads:
        for start in range(0, len(samples), 4):
            batch = collate(samples[start:start + 4])
            for n in lengths:
                method.predict(truncate_batch(batch, n, AV2), n)
    with count_host_reads() as reads:
        result = evaluate(method, samples, AV2, lengths, batch_size=4, progress=None)
    assert reads.total == model_reads.total == 3 * len(lengths), (dict(reads.counts), dict(model_reads.counts))
    assert set(result.metrics) == set(lengths) and result.metrics[10]["count"] == 12


def test_boolean_indexing_is_counted() -> None:
    x = torch.arange(5.0)
    with count_host_reads() as reads:
        _ = x[x > 2]
        x[x > 3] = 0.0
    assert reads.counts["mask_index"] == 2
