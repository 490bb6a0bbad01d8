"""A faster CPU selective scan: batched per time chunk, one fused op per step for the recurrence.

Same semantics as ``mamba.selective_scan_reference`` (the per-step loop, kept as the reference):
``h_t = exp(Δ_t A) ⊙ h_{t-1} + Δ_t u_t B_t``, ``y_t = C_t · h_t + D ⊙ u_t``, computed in fp32 and
returned in ``u``'s dtype; values and gradients equal the reference's within fp32 rounding
(``tests/test_mamba.py``), speed in ``benchmarks/bench_scan.py``.

What makes it faster on CPU:

- the states are laid out ``[L, R, S, E]`` (E innermost), so the broadcasts ``Δ_t ⊗ A`` and
  ``B_t ⊗ Δ_t u_t`` run on contiguous E-long rows (the reference's ``[R, E, S]`` tiles with S = 8 or
  16 innermost make them ~4× slower);
- time is processed in chunks of ``_chunk_steps`` steps (≈ ``CHUNK_BYTES`` per ``[T, R, S, E]``
  tensor, so the chunk stays in cache); within a chunk everything that does not depend on the
  previous state is one call for all its steps, and the recurrence is one fused ``addcmul_`` per
  step (``h_t = b_t + a_t ⊙ h_{t-1}`` forward, ``dH_t = g_t C_t + a_{t+1} ⊙ dH_{t+1}`` backward);
- the backward is hand-written and reuses its buffers across chunks.

Memory (gradient checkpointing inside the op): the states ``h_t`` are ``S`` times larger than the
inputs (``[L, R, S, E]`` against ``[L, R, E]``), so the forward does not keep them. Time is cut
into segments of ``K = _segment_steps(L, chunk)`` steps (≈ √L, a whole number of chunks). Kept
between forward and backward: ``u`` itself (the layers around the scan keep it anyway), Δ, A, B, C
in the time-major layout (Δ's copy instead of Δ; B, C are ``E`` times smaller than the states) and
the state at the end of every segment but the last: ``ceil(L / K) - 1 ≈ √L`` states instead of
``L``. Recomputed: the backward walks the segments from the last to the first, recomputes each
segment's decays and states from the previous segment's end state into ``K``-step buffers, then
runs that segment's chunks backwards, reading the decays from that buffer. The cost: the
recurrence runs once more, one multiply (``b_t``) and one ``addcmul_`` per state element (the
decays were recomputed in the backward before too; about what the forward saves by not writing
all ``L`` states out), and ``≈ 2K`` transient states in the backward of one call at a time. The
recomputation runs the function the forward runs (``_chunk_states``) on the same chunks (same ops,
shapes and order), so the recomputed states are bit-identical to the forward's and values and
gradients do not depend on ``K`` (``tests/test_scan_memory.py``).

Masked steps (Δ = 0) stay exact no-ops: ``a_t = exp(0) = 1`` and ``b_t = 0`` exactly, so
``h_t = 0 + 1·h_{t-1}`` bit for bit, and the chunk (and segment) boundaries use the same fused op as
the steps inside a chunk, so results do not depend on where the chunks fall.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["selective_scan_batched", "BatchedSelectiveScan"]


CHUNK_BYTES = 1 << 19  # time chunks of about this many bytes per [T, R, S, E] tensor (stay in L2)


def _chunk_steps(rows: int, d_state: int, inner: int) -> int:
    return max(1, CHUNK_BYTES // (4 * rows * d_state * inner))


def _segment_steps(length: int, chunk: int) -> int:
    """Checkpoint segment length: ≈ √L steps (≈ √L states kept, ≈ √L recomputed at a time), rounded up
    to a whole number of ``chunk``-step chunks so that the recomputation runs the forward's chunks."""
    return chunk * math.ceil(math.ceil(math.sqrt(max(length, 1))) / chunk)


def _chunk_states(delta_t: Tensor, A_t: Tensor, B_t: Tensor, delta_u: Tensor, t0: int, t1: int,
                  h_before: Tensor | None, decay: Tensor, h: Tensor) -> None:
    """The decays ``a_t`` into ``decay`` and the states ``h_t`` into ``h`` (both ``[t1 - t0, R, S, E]``)
    for the steps ``t0 ≤ t < t1``, from ``h_before = h_{t0-1}`` (None: ``h_{-1} = 0``).

    The forward and the backward's recomputation both call this on the same chunks: same ops, same
    shapes, same order, hence bit-identical states."""
    torch.mul(delta_t[t0:t1].unsqueeze(2), A_t, out=decay).exp_()
    torch.mul(B_t[t0:t1].unsqueeze(-1), delta_u[t0:t1].unsqueeze(2), out=h)  # b_t
    if h_before is not None:
        h[0].addcmul_(decay[0], h_before)
    for t in range(1, t1 - t0):
        h[t].addcmul_(decay[t], h[t - 1])


class BatchedSelectiveScan(torch.autograd.Function):
    """``y_t = C_t · h_t`` (without the ``D`` term) for ``u, delta [R, L, E]``, ``A [E, S]``,
    ``B, C [R, L, S]``; hand-written, checkpointed backward.

    The states are laid out ``[L, R, S, E]`` (E innermost): the broadcasts ``Δ_t ⊗ A`` and
    ``B_t ⊗ Δ_t u_t`` then run on contiguous E-long rows, ~4× faster on CPU than with S
    innermost. Time is processed in chunks of a few steps whose temporaries stay in cache. Saved for
    the backward pass: the inputs (time-major) and the states at the ends of the checkpoint segments
    (``_segment_steps``, ≈ √L of them); the backward recomputes each segment's states from the previous
    segment's end (see the module docstring).
    """

    @staticmethod
    def forward(ctx, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        rows, length, inner = u.shape
        d_state = A.shape[1]
        delta_t = delta.transpose(0, 1).contiguous()  # [L, R, E]
        B_t = B.transpose(0, 1).contiguous()          # [L, R, S]
        C_t = C.transpose(0, 1).contiguous()          # [L, R, S]
        A_t = A.t().contiguous()                      # [S, E]
        delta_u = delta_t * u.transpose(0, 1)
        step = _chunk_steps(rows, d_state, inner)
        seg = _segment_steps(length, step)
        chunk = min(step, length)
        # ends[j] = h_{(j+1)K-1}, the state before segment j + 1 starts (the last segment's end is not needed)
        ends = u.new_empty(max(0, math.ceil(length / seg) - 1), rows, d_state, inner)
        y = u.new_empty(length, rows, inner)
        decay_buf = u.new_empty(chunk, rows, d_state, inner)
        state_bufs = [u.new_empty(chunk, rows, d_state, inner) for _ in range(2)]  # alternating: h_{t0-1} readable
        h_before = None
        for i, t0 in enumerate(range(0, length, step)):
            t1 = min(length, t0 + step)
            n = t1 - t0
            h = state_bufs[i % 2][:n]
            _chunk_states(delta_t, A_t, B_t, delta_u, t0, t1, h_before, decay_buf[:n], h)
            torch.bmm(C_t[t0:t1].reshape(n * rows, 1, d_state), h.view(n * rows, d_state, inner),
                      out=y[t0:t1].view(n * rows, 1, inner))
            h_before = h[n - 1]
            if t1 % seg == 0 and t1 < length:
                ends[t1 // seg - 1].copy_(h_before)
        # u itself (the layers around keep it anyway), the time-major rest (Δ's copy replaces Δ; B, C are small)
        ctx.save_for_backward(u, delta_t, A_t, B_t, C_t, ends)
        ctx.steps = step, seg
        return y.transpose(0, 1)

    @staticmethod
    def backward(ctx, grad_y: Tensor):
        u, delta_t, A_t, B_t, C_t, ends = ctx.saved_tensors
        step, seg = ctx.steps
        u_t = u.transpose(0, 1).contiguous()  # [L, R, E]
        delta_u = delta_t * u_t
        length, rows, inner = u_t.shape
        d_state = A_t.shape[0]
        g = grad_y.transpose(0, 1).contiguous()  # [L, R, E]
        dB = u_t.new_empty(length, rows, d_state)
        dC = u_t.new_empty(length, rows, d_state)
        d_delta_u = torch.empty_like(u_t)
        ddelta_decay = torch.empty_like(u_t)  # Σ_s dL/d(Δ_t A)_{s,e} A_{s,e}, set below for t ≥ 1
        ddelta_decay[:1].zero_()  # t = 0: h_{-1} = 0, the first decay does not matter
        chunk, seg_len = min(step, length), min(seg, length)
        # one segment at a time: seg_states[0] = h_{s0-1} (0 before the first), seg_states[1 + k] = h_{s0+k}
        seg_states = u_t.new_empty(seg_len + 1, rows, d_state, inner)
        seg_decay = u_t.new_empty(seg_len, rows, d_state, inner)
        later_decay_buf = u_t.new_empty(rows, d_state, inner)  # a_{s1}, kept while the earlier segment is recomputed
        # two dL/dh chunk buffers, alternating: the later chunk's dL/dh_{t1} stays readable
        dH_bufs = [u_t.new_empty(chunk, rows, d_state, inner) for _ in range(2)]
        tmp_buf = torch.empty_like(dH_bufs[0])
        dA_acc = torch.zeros_like(tmp_buf)  # Σ over chunks of dL/d(Δ_t A) ⊙ Δ_t, summed over (t, R) at the end
        later_decay = later_dH = None
        i = 0
        for j, s0 in reversed(list(enumerate(range(0, length, seg)))):
            s1 = min(length, s0 + seg)
            # recompute the segment's states and decays (the forward's chunks and ops: bit-identical)
            h_before = None
            if j > 0:
                h_before = seg_states[0]
                h_before.copy_(ends[j - 1])
            for t0 in range(s0, s1, step):
                t1 = min(s1, t0 + step)
                _chunk_states(delta_t, A_t, B_t, delta_u, t0, t1, h_before,
                              seg_decay[t0 - s0:t1 - s0], seg_states[1 + t0 - s0:1 + t1 - s0])
                h_before = seg_states[t1 - s0]
            for t0 in reversed(range(s0, s1, step)):
                t1 = min(s1, t0 + step)
                n, nr, k0, k1 = t1 - t0, (t1 - t0) * rows, t0 - s0, t1 - s0
                h = seg_states[1 + k0:1 + k1]
                decay = seg_decay[k0:k1]
                # dC_t = Σ_e h_t g_t and dB_t = Σ_e dH_t Δ_t u_t: multiply + sum over the contiguous E beats bmm here
                torch.sum(torch.mul(h, g[t0:t1].unsqueeze(2), out=tmp_buf[:n]), -1, out=dC[t0:t1])
                dH = torch.mul(C_t[t0:t1].unsqueeze(-1), g[t0:t1].unsqueeze(2), out=dH_bufs[i % 2][:n])  # g_t C_t
                if later_dH is not None:  # the same fused op as within a chunk: results do not depend on the chunking
                    dH[n - 1].addcmul_(later_decay, later_dH)
                for t in range(n - 2, -1, -1):
                    dH[t].addcmul_(decay[t + 1], dH[t + 1])
                later_decay, later_dH = decay[0], dH[0]
                torch.sum(torch.mul(dH, delta_u[t0:t1].unsqueeze(2), out=tmp_buf[:n]), -1, out=dB[t0:t1])
                torch.bmm(B_t[t0:t1].reshape(nr, 1, d_state), dH.view(nr, d_state, inner),
                          out=d_delta_u[t0:t1].view(nr, 1, inner))
                # dL/d(Δ_t A) = dH_t ⊙ h_{t-1} ⊙ a_t for t ≥ 1 (h_{-1} = 0: the first decay does not matter)
                first = 1 if t0 == 0 else 0
                if first < n:
                    g_decay = torch.mul(dH[first:], seg_states[k0 + first:k1], out=tmp_buf[first:n]).mul_(decay[first:])
                    dA_acc[first:n].addcmul_(g_decay, delta_t[t0 + first:t1].unsqueeze(2))
                    ddelta_decay[t0 + first:t1] = g_decay.mul_(A_t).sum(2)
                i += 1
            later_decay = later_decay_buf.copy_(later_decay)  # seg_decay is overwritten next
        dA_t = dA_acc.sum((0, 1))
        du = d_delta_u * delta_t
        ddelta = d_delta_u * u_t + ddelta_decay
        return du.transpose(0, 1), ddelta.transpose(0, 1), dA_t.t(), dB.transpose(0, 1), dC.transpose(0, 1)


def selective_scan_batched(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Tensor) -> Tensor:
    """Drop-in for ``selective_scan_reference`` (same arguments, fp32 arithmetic, ``u``'s dtype out)."""
    dtype = u.dtype
    with torch.autocast(device_type=u.device.type, enabled=False):  # fp32 forward and backward under AMP
        y = BatchedSelectiveScan.apply(u.float(), delta.float(), A.float(), B.float(), C.float())
        return (y + u.float() * D.float()).to(dtype)
