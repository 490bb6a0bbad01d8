"""The lane encoder's blank-lane packing equals the dense pass: tokens, gradients, running statistics.

In float64, so that "equal" can be checked tightly (float32 differs by summation order only)."""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from helpers_batch import random_batch

from lengthbench.backbones import build_demo
from lengthbench.backbones.layers.lane_encoder import LaneEncoder


def _lanes(filled: int, blank: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(filled + blank, 20, 3, generator=g, dtype=torch.float64)
    points[filled:] = 0.0
    return points[torch.randperm(filled + blank, generator=g)]  # blank rows scattered


def _pass(encoder: LaneEncoder, points: torch.Tensor, pack: bool):
    points = points.clone().requires_grad_(True)
    out = encoder(points, pack_blank=pack)
    (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
    grads = {name: p.grad.clone() for name, p in encoder.named_parameters()}
    stats = {name: b.clone() for name, b in encoder.named_buffers()}
    return out.detach(), grads, stats, points.grad


@pytest.mark.parametrize("momentum", [0.1, None])
@pytest.mark.parametrize("filled,blank", [(7, 5), (9, 0), (2, 6), (1, 1)])
def test_blank_lanes_packed_give_the_dense_tokens_gradients_and_running_stats(filled, blank, momentum) -> None:
    torch.manual_seed(0)
    dense = LaneEncoder(3, 8, hidden=(6, 10)).double().train()
    for module in dense.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.momentum = momentum
            module.num_batches_tracked.fill_(3)
    packed = copy.deepcopy(dense)
    points = _lanes(filled, blank)
    rows: list[int] = []
    encode = packed._encode
    packed._encode = lambda p, *args, **kw: rows.append(p.shape[0]) or encode(p, *args, **kw)
    expected, got = _pass(dense, points, pack=False), _pass(packed, points, pack=True)
    assert rows == [filled + 1 if blank >= 2 else filled + blank]  # the packed pass ran where it can
    assert any(g.abs().max() > 0 for g in expected[1].values())  # the dense pass has gradients to compare
    close = functools.partial(torch.testing.assert_close, rtol=1e-9, atol=1e-9)
    close(got[0], expected[0])  # tokens
    for name in expected[1]:
        close(got[1][name], expected[1][name], msg=name)
    for name in expected[2]:
        close(got[2][name], expected[2][name], msg=name)  # running mean / var, batches tracked
    # the input's gradient: each filled lane's own; the blank lanes' in sum (the packed pass splits it evenly)
    blank = (points.flatten(1) == 0).all(dim=1)
    close(got[3][~blank], expected[3][~blank])
    close(got[3][blank].sum(0), expected[3][blank].sum(0))
    dense.eval(), packed.eval()
    with torch.no_grad():
        torch.testing.assert_close(packed(points, pack_blank=True), dense(points, pack_blank=False))


def test_a_batch_of_blank_lanes_only_gives_the_dense_tokens() -> None:
    """All lanes blank: one row, counted R times (no gradient check: BatchNorm of a constant puts
    the ReLU exactly at 0 in the packed pass, and at rounding noise around it in the dense one)."""
    torch.manual_seed(0)
    dense = LaneEncoder(3, 8, hidden=(6, 10)).double().train()
    packed = copy.deepcopy(dense)
    points = _lanes(0, 4)
    torch.testing.assert_close(packed(points, pack_blank=True), dense(points, pack_blank=False))
    for name, buffer in dense.named_buffers():
        torch.testing.assert_close(dict(packed.named_buffers())[name], buffer, msg=name)


def test_set_blank_packing_reaches_every_lane_encoder() -> None:
    model = build_demo("compact", t_fut=60)
    encoders = [m for m in model.modules() if isinstance(m, LaneEncoder)]
    assert encoders and all(m.pack_blank is None for m in encoders)
    from lengthbench.backbones.layers.lane_encoder import set_blank_packing

    assert set_blank_packing(model, False) is model and all(m.pack_blank is False for m in encoders)


def test_demo_training_step_is_the_same_with_and_without_packing_the_padding_lanes() -> None:
    """In a DeMo forward + backward (train mode) the padding lane slots are blank and get packed:
    the loss and every gradient equal the dense pass's."""
    torch.manual_seed(0)
    batch = random_batch(batch_size=3, agents=5, lanes=9, t_fut=60, seed=2)  # the last 2 lane slots: padding
    batch = {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in batch.items()}
    results = []
    for pack in (False, True):
        torch.manual_seed(1)
        model = build_demo("compact", t_fut=60).double().train()
        calls: list[int] = []
        original = model.encoder.lane_embed.forward

        def forward(points, _pack=pack, _original=original, calls=calls):
            calls.append(int((points.flatten(1) != 0).any(1).logical_not().sum()))
            return _original(points, pack_blank=_pack)

        model.encoder.lane_embed.forward = functools.partial(forward)
        loss = model.loss(batch, model(batch, 30))["total"]
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
        assert calls == [3 * 2]  # 2 blank slots per sample reach the lane encoder
    (dense_loss, dense_grads), (packed_loss, packed_grads) = results
    torch.testing.assert_close(packed_loss, dense_loss, rtol=1e-10, atol=1e-10)
    assert dense_grads.keys() == packed_grads.keys()
    for name in dense_grads:
        torch.testing.assert_close(packed_grads[name], dense_grads[name], rtol=1e-8, atol=1e-10, msg=name)


@pytest.mark.parametrize("affine", [True, False])
def test_the_weighted_batch_norm_matches_its_reference_and_gradcheck(affine) -> None:
    """``_WeightedBatchNorm`` (hand-written backward) against the plain-autograd reference, values
    and gradients in float64, and ``torch.autograd.gradcheck`` on its backward."""
    from lengthbench.backbones.layers.lane_encoder import _WeightedBatchNorm, weighted_batch_norm_reference

    g = torch.Generator().manual_seed(0)
    x = torch.randn(12, 5, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.tensor([1.0] * 9 + [4.0, 1.0, 2.0], dtype=torch.float64)
    gamma = (torch.rand(5, generator=g, dtype=torch.float64) + 0.5).requires_grad_(affine)
    beta = torch.randn(5, generator=g, dtype=torch.float64).requires_grad_(affine)
    params = (gamma, beta) if affine else (None, None)
    total = int(w.sum())
    upstream = torch.randn(12, 5, generator=g, dtype=torch.float64)
    results = []
    for fn in (_WeightedBatchNorm.apply, weighted_batch_norm_reference):
        out, mean, var = fn(x, w, *params, total, 1e-5)
        inputs = [x, *(p for p in params if p is not None)]
        grads = torch.autograd.grad((out * upstream).sum(), inputs)
        results.append((out.detach(), mean.detach(), var.detach(), grads))
    (out, mean, var, grads), (ref_out, ref_mean, ref_var, ref_grads) = results
    close = functools.partial(torch.testing.assert_close, rtol=1e-10, atol=1e-12)
    close(out, ref_out), close(mean, ref_mean), close(var, ref_var)
    for got, expected in zip(grads, ref_grads, strict=True):
        close(got, expected)

    def normed(x_, *affine_params):
        return _WeightedBatchNorm.apply(x_, w, *(affine_params or (None, None)), total, 1e-5)[0]

    assert torch.autograd.gradcheck(normed, (x, *(p for p in params if p is not None)))
