"""Stacked passes encode the lanes once (``StackedViews.encode_lanes_once``): FLN, CLLS, DTO's
student and TaPD's OAF and TBM passes encode the B windows' lanes once (not the V·B stacked rows)
and give the same losses, gradients and BatchNorm statistics as when every row encodes its own."""

from __future__ import annotations

import dataclasses
from typing import Callable

import pytest
import torch
from helpers_batch import random_batch
from torch import nn

from baselines.clls import CLLS
from baselines.dto import DTO
from baselines.fln import FLN
from lengthbench.backbones.demo import CONFIGS
from lengthbench.backbones.multilength import StackedViews, stack_views
from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.core.registry import METHODS
from tests.tiny_models import TINY_DEMO

TINY_PROTOCOL = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
# No dropout anywhere, so that training-mode passes are deterministic and comparable.
TINY_DETERMINISTIC = dataclasses.replace(TINY_DEMO, dropout=0.0, attn_dropout=0.0, drop_path=0.0)
WINDOWS = 4

pytestmark = pytest.mark.usefixtures("one_thread")


@dataclasses.dataclass
class Case:
    """What one stacked pass trains: its loss on a batch, the object whose lanes it encodes, and the
    module whose gradients and BatchNorm statistics it changes."""

    loss: Callable[[dict], dict]
    encoder: nn.Module
    trained: nn.Module


def _case(name: str, context: MethodContext) -> Case:
    if name == "fln":
        m = FLN(context)
        return Case(m.training_losses, m.net.backbone, m.net)
    if name == "clls":
        m = CLLS(context)
        return Case(m.training_losses, m.backbone, nn.ModuleList([m.backbone, m.head]))
    if name == "dto":
        m = DTO(context)
        return Case(m.distillation_losses, m.student, m.student)
    m = METHODS.get("tapd")(context)
    m._alpha = lambda epoch: 0.5  # the PKD weight, set by fit()
    if name == "tapd-stage1":
        return Case(lambda b: m.stage1_loss(b, 0, 0), m.oaf.backbone, m.oaf)
    return Case(lambda b: m.stage2_loss(b, 0, 0), m.tbm, m.tbm)


NAMES = ["fln", "clls", "dto", "tapd-stage1", "tapd-stage2"]


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY_DETERMINISTIC)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def _batch() -> dict:
    return random_batch(batch_size=WINDOWS, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=3)


def _built(name: str, context: MethodContext, train: bool) -> Case:
    torch.manual_seed(0)
    case = _case(name, context)
    case.trained.train(train)
    return case


def _run(case: Case, batch: dict, per_row: bool, monkeypatch) -> dict:
    """The case's loss (and, in training mode, its backward), every stacked row encoding its own
    lanes when ``per_row``."""
    with monkeypatch.context() as patch:
        if per_row:
            patch.setattr(StackedViews, "encode_lanes_once", lambda self, encoder: None)
        torch.manual_seed(1)  # CLLS draws its view lengths
        terms = case.loss(batch)
        if case.trained.training:
            terms["total"].backward()
    return {k: v.detach() for k, v in terms.items() if isinstance(v, torch.Tensor)}


@pytest.mark.parametrize("name", NAMES)
def test_the_lanes_of_the_windows_are_encoded_once(name, context, monkeypatch) -> None:
    case = _built(name, context, train=False)
    rows: list[int] = []
    encode = case.encoder.encode_lanes

    def counting(batch):
        rows.append(int(batch["lane_points"].shape[0]))
        return encode(batch)

    monkeypatch.setattr(case.encoder, "encode_lanes", counting)
    with torch.no_grad():
        case.loss(_batch())
    assert rows == [WINDOWS], f"one encoding of the {WINDOWS} windows, not of the stacked rows: {rows}"


@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
@pytest.mark.parametrize("name", NAMES)
def test_shared_lanes_equal_per_row_lanes(name, train, context, monkeypatch) -> None:
    """Same losses either way; in training mode also the same gradients and BatchNorm running
    means (the running variance up to BatchNorm's n/(n−1) factor)."""
    batch = _batch()
    once_case, row_case = _built(name, context, train), _built(name, context, train)
    once = _run(once_case, batch, per_row=False, monkeypatch=monkeypatch)
    per_row = _run(row_case, batch, per_row=True, monkeypatch=monkeypatch)
    assert set(once) == set(per_row)
    for key in once:
        assert torch.allclose(once[key], per_row[key], rtol=1e-5, atol=1e-6), key
    if not train:
        return
    pairs = list(zip(once_case.trained.named_parameters(), row_case.trained.named_parameters(), strict=True))
    grads = [(name_a, a.grad, b.grad) for (name_a, a), (_, b) in pairs if a.grad is not None or b.grad is not None]
    assert grads
    # float32 sums in another order: compare against the largest gradient (a bias in front of a
    # BatchNorm or a softmax has a true gradient of 0 and only rounding noise)
    scale = max(float(a.abs().max()) for _, a, _ in grads)
    for name_a, a, b in grads:
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * scale), name_a
    norms = [(a, b) for a, b in zip(once_case.trained.modules(), row_case.trained.modules(), strict=True)
             if isinstance(a, nn.modules.batchnorm._BatchNorm)]
    for a, b in norms:
        assert torch.allclose(a.running_mean, b.running_mean, rtol=1e-5, atol=1e-6)
        assert torch.allclose(a.running_var, b.running_var, rtol=1e-2, atol=1e-6)


def test_shared_lanes_are_the_windows_encoding_repeated_view_major(context) -> None:
    backbone = FLN(context).net.backbone.eval()
    batch = _batch()
    views = stack_views(batch, (2, 8), TINY_PROTOCOL)
    lanes = views.encode_lanes_once(backbone)
    alone = backbone.encode_lanes(batch)
    assert torch.equal(lanes.tokens, alone.tokens.repeat(2, 1, 1)) and torch.equal(lanes.mask, alone.mask.repeat(2, 1))
