"""The stacked-batch helper (``lengthbench.backbones.multilength``): stack views, split rows back,
slice a view's batch and decoder output, concatenate, per-view losses."""

from __future__ import annotations

import torch
from helpers_batch import random_batch

from lengthbench.backbones.base import DecoderOutput
from lengthbench.backbones.multilength import (
    concat_batches,
    lengths_grid,
    per_view_losses,
    slice_batch,
    slice_output,
    stack_views,
    sum_terms,
    unstack,
)
from lengthbench.core.protocol import TruncationProtocol, truncate_batch

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))


def _batch(size: int = 3) -> dict:
    return random_batch(batch_size=size, agents=4, lanes=3, points=6, t_hist=8, t_fut=6, seed=2)


def _output(rows: int) -> DecoderOutput:
    z = torch.zeros(rows, 1, 1, 1)
    return DecoderOutput(traj=torch.arange(float(rows)).view(rows, 1, 1, 1), logits=z[..., 0, 0], scale=z,
                         mode_traj=z, mode_logits=z[..., 0, 0], mode_scale=z, dense_traj=z[:, 0], others_traj=z,
                         attention=[torch.arange(float(rows))])


def test_views_are_view_major_and_each_row_is_the_truncated_window() -> None:
    batch = _batch()
    views = stack_views(batch, (2, 8), TINY)
    assert views.num_views == 2 and views.size == 3 and views.obs_len.tolist() == [2] * 3 + [8] * 3
    for v, length in enumerate((2, 8)):
        alone = truncate_batch(batch, length, TINY)
        for key in ("agent_hist_pos", "agent_hist_valid", "lane_points"):
            assert torch.equal(views.view_batch(v)[key], alone[key]), key
            assert torch.equal(views.split(views.batch[key])[v], alone[key]), key
        assert torch.equal(slice_batch(views.full, views.rows(v))["agent_hist_pos"], batch["agent_hist_pos"])
    assert views.batch["scenario_id"] == batch["scenario_id"] * 2


def test_a_grid_gives_each_copy_its_own_length() -> None:
    batch = _batch()
    grid = torch.tensor([[8, 8, 8], [2, 4, 6]])
    views = stack_views(batch, grid, TINY)
    assert views.obs_len.tolist() == [8, 8, 8, 2, 4, 6]
    assert torch.equal(lengths_grid((2, 4), 3), torch.tensor([[2, 2, 2], [4, 4, 4]]))
    assert torch.equal(unstack(torch.arange(6), 2), torch.tensor([[0, 1, 2], [3, 4, 5]]))


def test_slices_and_concatenation_invert_each_other() -> None:
    batch = _batch(4)
    parts = [slice_batch(batch, slice(0, 1)), slice_batch(batch, slice(1, 4))]
    joined = concat_batches(parts)
    assert all(torch.equal(joined[k], v) for k, v in batch.items() if isinstance(v, torch.Tensor))
    assert joined["scenario_id"] == batch["scenario_id"]
    output = slice_output(_output(6), slice(2, 4))
    assert output.traj.flatten().tolist() == [2.0, 3.0] and output.attention[0].tolist() == [2.0, 3.0]


def test_per_view_losses_run_the_loss_on_each_view() -> None:
    def loss(batch, output):
        return {"total": batch["x"].sum() * output.traj.sum(), "rows": torch.tensor(float(batch["x"].shape[0]))}

    batch = {"agent_hist_pos": torch.zeros(6, 1, 1, 2), "x": torch.ones(6), "ids": list("abcdef"),
             "scalar": torch.tensor(1.0)}
    terms = per_view_losses(loss, batch, _output(6), views=3)
    assert [float(t["total"]) for t in terms] == [2.0, 10.0, 18.0]  # views of 2 rows: (0+1)·2, (2+3)·2, (4+5)·2
    summed = sum_terms(terms)
    assert float(summed["total"]) == 30.0 and float(summed["rows"]) == 6.0
