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
- the backward is hand-written: only the states are kept, the decays ``a_t`` are recomputed chunk
  by chunk (cheaper than storing and re-reading them), buffers are reused across chunks.

Masked steps (Δ = 0) stay exact no-ops: ``a_t = exp(0) = 1`` and ``b_t = 0`` exactly, so
``h_t = 0 + 1·h_{t-1}`` bit for bit, and the chunk boundaries use the same fused op as the steps
inside a chunk, so results do not depend on where the chunks fall.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["selective_scan_batched", "BatchedSelectiveScan"]


CHUNK_BYTES = 1 << 19  # time chunks of about this many bytes per [T, R, S, E] tensor (stay in L2)


def _chunk_steps(rows: int, d_state: int, inner: int) -> int:
    return max(1, CHUNK_BYTES // (4 * rows * d_state * inner))


class BatchedSelectiveScan(torch.autograd.Function):
    """``y_t = C_t · h_t`` (without the ``D`` term) for ``u, delta [R, L, E]``, ``A [E, S]``,
    ``B, C [R, L, S]``; hand-written backward.

    The states are laid out ``[L, R, S, E]`` (E innermost): the broadcasts ``Δ_t ⊗ A`` and
    ``B_t ⊗ Δ_t u_t`` then run on contiguous E-long rows, ~4× faster on CPU than with S
    innermost. Time is processed in chunks of a few steps whose temporaries stay in cache; only the
    states are kept for the backward pass (the decays are recomputed chunk by chunk).
    """

    @staticmethod
    def forward(ctx, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor) -> Tensor:
        rows, length, inner = u.shape
        d_state = A.shape[1]
        u_t = u.transpose(0, 1).contiguous()          # [L, R, E]
        delta_t = delta.transpose(0, 1).contiguous()  # [L, R, E]
        B_t = B.transpose(0, 1).contiguous()          # [L, R, S]
        C_t = C.transpose(0, 1).contiguous()          # [L, R, S]
        A_t = A.t().contiguous()                      # [S, E]
        delta_u = delta_t * u_t
        states = u.new_empty(length, rows, d_state, inner)
        y = u.new_empty(length, rows, inner)
        step = _chunk_steps(rows, d_state, inner)
        decay_buf = u.new_empty(min(step, length), rows, d_state, inner)
        for t0 in range(0, length, step):
            t1 = min(length, t0 + step)
            n = t1 - t0
            decay = torch.mul(delta_t[t0:t1].unsqueeze(2), A_t, out=decay_buf[:n]).exp_()  # a_t, [n, R, S, E]
            h = states[t0:t1]
            torch.mul(B_t[t0:t1].unsqueeze(-1), delta_u[t0:t1].unsqueeze(2), out=h)  # b_t
            if t0 > 0:
                h[0].addcmul_(decay[0], states[t0 - 1])
            for t in range(1, n):
                h[t].addcmul_(decay[t], h[t - 1])
            torch.bmm(C_t[t0:t1].reshape(n * rows, 1, d_state), h.view(n * rows, d_state, inner),
                      out=y[t0:t1].view(n * rows, 1, inner))
        ctx.save_for_backward(u_t, delta_t, A_t, B_t, C_t, states)
        return y.transpose(0, 1)

    @staticmethod
    def backward(ctx, grad_y: Tensor):
        u_t, delta_t, A_t, B_t, C_t, states = ctx.saved_tensors
        length, rows, inner = u_t.shape
        d_state = A_t.shape[0]
        g = grad_y.transpose(0, 1).contiguous()  # [L, R, E]
        delta_u = delta_t * u_t
        dB = u_t.new_empty(length, rows, d_state)
        dC = u_t.new_empty(length, rows, d_state)
        d_delta_u = torch.empty_like(u_t)
        ddelta_decay = torch.zeros_like(u_t)  # Σ_s dL/d(Δ_t A)_{s,e} A_{s,e}
        step = _chunk_steps(rows, d_state, inner)
        chunk = min(step, length)
        # two sets of chunk buffers, alternating: the later chunk's a_{t1} and dL/dh_{t1} stay readable
        decay_bufs = [u_t.new_empty(chunk, rows, d_state, inner) for _ in range(2)]
        dH_bufs = [torch.empty_like(decay_bufs[0]) for _ in range(2)]
        tmp_buf = torch.empty_like(decay_bufs[0])
        dA_acc = torch.zeros_like(tmp_buf)  # Σ over chunks of dL/d(Δ_t A) ⊙ Δ_t, summed over (t, R) at the end
        later_decay = later_dH = None
        for i, t0 in enumerate(reversed(range(0, length, step))):
            t1 = min(length, t0 + step)
            n, nr = t1 - t0, (t1 - t0) * rows
            h = states[t0:t1]
            # dC_t = Σ_e h_t g_t and dB_t = Σ_e dH_t Δ_t u_t: multiply + sum over the contiguous E beats bmm here
            torch.sum(torch.mul(h, g[t0:t1].unsqueeze(2), out=tmp_buf[:n]), -1, out=dC[t0:t1])
            decay = torch.mul(delta_t[t0:t1].unsqueeze(2), A_t, out=decay_bufs[i % 2][:n]).exp_()
            dH = torch.mul(C_t[t0:t1].unsqueeze(-1), g[t0:t1].unsqueeze(2), out=dH_bufs[i % 2][:n])  # g_t C_t → dL/dh_t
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
                g_decay = torch.mul(dH[first:], states[t0 + first - 1:t1 - 1], out=tmp_buf[first:n]).mul_(decay[first:])
                dA_acc[first:n].addcmul_(g_decay, delta_t[t0 + first:t1].unsqueeze(2))
                ddelta_decay[t0 + first:t1] = g_decay.mul_(A_t).sum(2)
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
