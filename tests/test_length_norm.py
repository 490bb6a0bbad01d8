"""LengthNorm: nearest-length choice, per-sample gather, single-length = ordinary norm, DeMo wiring."""

from __future__ import annotations

import pytest
import torch

from lengthbench.backbones import build_demo
from lengthbench.backbones.layers.norms import LengthNorm, RMSNorm, nearest_length_index

LENGTHS = (10, 20, 30, 40, 50)


@pytest.mark.parametrize("obs_len, expected", [
    (1, 10), (5, 10), (10, 10), (14, 10), (15, 20), (25, 30), (35, 40), (45, 50), (50, 50), (60, 50),
], ids=lambda v: str(v))
def test_nearest_length_ties_go_to_the_longer(obs_len, expected):
    idx = nearest_length_index(torch.tensor([obs_len]), torch.tensor(LENGTHS))
    assert LENGTHS[int(idx)] == expected


@pytest.mark.parametrize("kind", ["layer", "rms"])
def test_each_sample_uses_its_own_lengths_norm(kind):
    torch.manual_seed(0)
    norm = LengthNorm(8, LENGTHS, kind=kind)
    with torch.no_grad():
        norm.weight.copy_(torch.randn(5, 8))
        if norm.bias is not None:
            norm.bias.copy_(torch.randn(5, 8))
    x = torch.randn(4, 3, 8)
    obs_len = torch.tensor([50, 12, 25, 40])
    out = norm(x, obs_len)
    for i, length in enumerate(obs_len.tolist()):
        k = LENGTHS.index(min(LENGTHS, key=lambda v: (abs(v - length), -v)))
        if kind == "layer":
            ref = torch.nn.functional.layer_norm(x[i], (8,), norm.weight[k], norm.bias[k], 1e-5)
        else:
            ref = x[i] * torch.rsqrt(x[i].pow(2).mean(-1, keepdim=True) + 1e-5) * norm.weight[k]
        torch.testing.assert_close(out[i], ref)
        torch.testing.assert_close(norm.select(length)(x[i]), ref)
    torch.testing.assert_close(norm(x, 25), norm(x, torch.full((4,), 25)))


def test_gradient_reaches_only_the_selected_norms():
    norm = LengthNorm(8, LENGTHS)
    norm(torch.randn(2, 8), torch.tensor([10, 30])).pow(2).sum().backward()
    used = norm.weight.grad.abs().sum(-1) > 0
    assert used.tolist() == [True, False, True, False, False]


@pytest.mark.parametrize("lengths", [(), (50,)], ids=["none", "one"])
def test_single_length_is_an_ordinary_norm(lengths):
    torch.manual_seed(0)
    norm, ref = LengthNorm(8, lengths), torch.nn.LayerNorm(8)
    with torch.no_grad():
        ref.weight.normal_(), ref.bias.normal_()
    norm.load_state_dict(ref.state_dict())  # same keys and shapes
    x = torch.randn(3, 8)
    torch.testing.assert_close(norm(x, torch.tensor([1, 10, 50])), ref(x))
    rms, rms_ref = LengthNorm(8, lengths, kind="rms"), RMSNorm(8)
    assert set(rms.state_dict()) == set(rms_ref.state_dict()) == {"weight"}
    torch.testing.assert_close(rms(x), rms_ref(x))


def test_length_norm_rejects_bad_input():
    with pytest.raises(ValueError, match="kind"):
        LengthNorm(8, kind="batch")
    with pytest.raises(ValueError, match="needs obs_len"):
        LengthNorm(8, LENGTHS)(torch.randn(2, 8))
    with pytest.raises(ValueError, match="2 rows"):
        LengthNorm(8, LENGTHS)(torch.randn(2, 8), torch.tensor([10, 20, 30]))


def test_demo_encoder_norms_are_length_specific_and_decoder_is_shared():
    model = build_demo("small", norm_lengths=LENGTHS)
    specific = {name for name, m in model.named_modules() if isinstance(m, LengthNorm) and m.is_length_specific}
    blocks = model.config.scene_blocks
    expected = {"norm_f", "norm"} | {f"blocks.{i}.norm{j}" for i in range(blocks) for j in (1, 2)}
    assert specific == {f"encoder.{name}" for name in expected}
    encoder = model.encoder
    assert encoder.norm_f.weight.shape == (5, 64) and encoder.norm_f.bias is None
    assert encoder.blocks[0].norm1.weight.shape == (5, 64)
    assert model.time_decoder.cross_block_time[0].norm1.weight.shape == (64,)
    assert encoder.hist_embed_mamba[0].norm.weight.shape == (64,)
