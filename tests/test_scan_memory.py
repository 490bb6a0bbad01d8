"""The batched scan's checkpointing (scan.py): what one forward keeps for backward, and that the
backward's recomputed states are bit-identical to the forward's."""

from __future__ import annotations

import math

import pytest
import torch

from lengthbench.backbones.layers import scan as scan_module
from lengthbench.backbones.layers.scan import BatchedSelectiveScan, selective_scan_batched


def _inputs(rows, length, inner, d_state, masked=0, seed=0):
    gen = torch.Generator().manual_seed(seed)
    u = torch.randn(rows, length, inner, generator=gen)
    delta = torch.rand(rows, length, inner, generator=gen)
    delta[: rows // 2, :masked] = 0  # masked oldest steps on half the rows
    A = -torch.exp(torch.randn(inner, d_state, generator=gen))
    B, C = torch.randn(rows, length, d_state, generator=gen), torch.randn(rows, length, d_state, generator=gen)
    return [x.requires_grad_() for x in (u, delta, A, B, C)]


def _storages(tensors):
    return {t.untyped_storage().data_ptr() for t in tensors}


@pytest.mark.parametrize("rows, length, inner, d_state, chunk, kept", [
    (220, 50, 64, 8, None, 6),  # the quick preset's lane rows: 1-step chunks, K = 8, 7 segments
    (5, 50, 16, 8, 3, 5),  # 3-step chunks: K = 9, 6 segments
    (5, 60, 16, 8, 1, 7),  # K = 8, 8 segments
    (5, 9, 16, 8, 1, 2),  # K = 3
    (5, 50, 16, 8, None, 0),  # one chunk holds all 50 steps: K ≥ L, nothing kept, all recomputed
])
def test_forward_keeps_only_the_segment_end_states(monkeypatch, rows, length, inner, d_state, chunk, kept):
    if chunk is not None:
        monkeypatch.setattr(scan_module, "_chunk_steps", lambda *shape: chunk)
    step = scan_module._chunk_steps(rows, d_state, inner)
    seg = scan_module._segment_steps(length, step)
    assert seg % step == 0 and seg >= math.isqrt(length)
    assert math.ceil(length / seg) - 1 == kept
    args = _inputs(rows, length, inner, d_state)
    packed = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: packed.append(t) or t, lambda t: t):
        y = BatchedSelectiveScan.apply(*args)
    saved = y.grad_fn.saved_tensors
    assert _storages(packed) == _storages(saved)
    # u itself (the layers around the scan keep it anyway), time-major copies of Δ, A, B, C (input-sized)
    # and `kept` states [R, S, E]: not the L states [L, R, S, E]
    u = args[0]
    assert saved[0].untyped_storage().data_ptr() == u.untyped_storage().data_ptr()
    assert [t.numel() for t in saved[1:5]] == [t.numel() for t in args[1:]]
    state_bytes = 4 * rows * d_state * inner
    ends = saved[5]
    assert ends.shape == (kept, rows, d_state, inner) and ends.untyped_storage().nbytes() == kept * state_bytes
    assert kept <= math.ceil(math.sqrt(length))  # ≈ √L states, not L
    input_bytes = sum(t.untyped_storage().nbytes() for t in args)
    assert sum(t.untyped_storage().nbytes() for t in saved) == input_bytes + kept * state_bytes


def test_recomputed_states_are_bit_identical_to_the_forward(monkeypatch):
    """Every chunk's states and decays, as the backward recomputes them, equal the forward's bit for bit."""
    monkeypatch.setattr(scan_module, "_chunk_steps", lambda *shape: 2)
    computed = {"forward": {}, "backward": {}}
    phase = ["forward"]
    run = scan_module._chunk_states

    def recording(delta_t, A_t, B_t, delta_u, t0, t1, h_before, decay, h):
        run(delta_t, A_t, B_t, delta_u, t0, t1, h_before, decay, h)
        computed[phase[0]][t0, t1] = decay.clone(), h.clone()

    monkeypatch.setattr(scan_module, "_chunk_states", recording)
    args = _inputs(6, 23, 8, 4, masked=5)
    y = BatchedSelectiveScan.apply(*args)
    phase[0] = "backward"
    torch.autograd.grad(y, args, torch.randn_like(y))
    assert computed["forward"].keys() == computed["backward"].keys() == {(t, min(23, t + 2)) for t in range(0, 23, 2)}
    for key, (decay, h) in computed["forward"].items():
        assert torch.equal(decay, computed["backward"][key][0]) and torch.equal(h, computed["backward"][key][1])


@pytest.mark.parametrize("chunk", [1, 3])
def test_values_and_gradients_do_not_depend_on_the_segment_length(monkeypatch, chunk):
    """K = one chunk (most kept), a few chunks, or one segment (nothing kept): the same bits."""
    monkeypatch.setattr(scan_module, "_chunk_steps", lambda *shape: chunk)
    args = _inputs(4, 17, 6, 4, masked=6) + [torch.randn(6, requires_grad=True)]
    grad_y = torch.randn(4, 17, 6)
    results = []
    for segment in (chunk, 2 * chunk, 5 * chunk, 18 * chunk):
        monkeypatch.setattr(scan_module, "_segment_steps", lambda length, step, k=segment: k)
        y = selective_scan_batched(*args)
        results.append([y.detach(), *torch.autograd.grad(y, args, grad_y)])
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(results[0], other))


def test_segment_length_is_about_sqrt_length_in_whole_chunks():
    for length in (1, 2, 9, 10, 50, 60, 1000):
        for chunk in (1, 2, 3, 16):
            seg = scan_module._segment_steps(length, chunk)
            assert seg % chunk == 0 and math.sqrt(length) <= seg < math.sqrt(length) + chunk + 1
