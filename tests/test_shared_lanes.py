"""Stacked passes encode the lanes once (``StackedViews.shared_lanes``): FLN, CLLS and DTO's student
give the same losses as when every stacked row encodes its own lanes, and encode B rows, not V·B."""

from __future__ import annotations

import pytest
import torch
from helpers_batch import random_batch

from baselines.clls import CLLS
from baselines.dto import DTO
from baselines.fln import FLN
from lengthbench.backbones.demo import CONFIGS
from lengthbench.backbones.multilength import StackedViews, stack_views
from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import TruncationProtocol
from tests.tiny_models import TINY_DEMO

TINY_PROTOCOL = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY_DEMO)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def _batch() -> dict:
    return random_batch(batch_size=4, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=3)


def _losses(method, batch: dict) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)  # CLLS draws its view lengths
    with torch.no_grad():
        if isinstance(method, DTO):
            return method.distillation_losses(batch)
        return method.training_losses(batch)


@pytest.mark.parametrize("cls", [FLN, CLLS, DTO], ids=["fln", "clls", "dto"])
def test_shared_lanes_equal_per_row_lanes_and_encode_each_window_once(cls, context, monkeypatch) -> None:
    method = cls(context)
    method.train_mode(False)  # no dropout: both passes see the same network
    batch = _batch()
    rows_encoded: list[int] = []
    shared = StackedViews.shared_lanes

    def counting(self, encoder):
        lanes = shared(self, encoder)
        rows_encoded.append(self.size)
        return lanes

    monkeypatch.setattr(StackedViews, "shared_lanes", counting)
    once = _losses(method, batch)
    assert rows_encoded and all(rows == 4 for rows in rows_encoded), "the lanes of the 4 windows, once"
    monkeypatch.setattr(StackedViews, "shared_lanes", lambda self, encoder: None)  # every row its own
    per_row = _losses(method, batch)
    assert set(once) == set(per_row)
    for key in once:
        assert torch.allclose(once[key], per_row[key], rtol=1e-5, atol=1e-6), key


def test_shared_lanes_are_the_windows_encoding_repeated_view_major(context) -> None:
    backbone = FLN(context).net.backbone.eval()
    batch = _batch()
    views = stack_views(batch, (2, 8), TINY_PROTOCOL)
    lanes = views.shared_lanes(backbone)
    alone = backbone.encode_lanes(batch)
    assert torch.equal(lanes.tokens, alone.tokens.repeat(2, 1, 1)) and torch.equal(lanes.mask, alone.mask.repeat(2, 1))
