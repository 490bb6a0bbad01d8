"""LaKD's dynamic soft-masking (Li et al., NeurIPS 2024, Eqs. 4-7): virtual gates that measure each
unit's importance, its per-layer normalisation, and the gradient mask ``1 − Î·ξ`` built from the
copies already processed. ``baselines.lakd`` uses them; see its docstring for the choices made.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator, Optional

import torch
from torch import Tensor, nn

__all__ = ["VirtualGates", "SoftMask", "normalise_importance", "average_across_ranks"]


def normalise_importance(importance: Tensor, eps: float = 1e-12) -> Tensor:
    """Eq. 5 per layer: ``(tanh((I − μ)/σ) + 1) / 2`` over the layer's units ``[C]`` → ``[C]`` in (0, 1)."""
    mean = importance.mean()
    std = importance.std(unbiased=False) if importance.numel() > 1 else importance.new_zeros(())
    return (torch.tanh((importance - mean) / (std + eps)) + 1.0) / 2.0


class VirtualGates:
    """Virtual gates (fixed at 1) on the output units of a model's ``nn.Linear`` and
    ``nn.MultiheadAttention`` modules; while ``recording()`` is on, each forward output ``y`` gets a
    gradient hook that adds ``I_u = mean_lead |Σ_tokens ∂L/∂y ⊙ y|`` (``[C]`` per module) to the
    module's importance. Modules that never record are not gated.
    """

    def __init__(self, model: nn.Module) -> None:
        self.units: dict[str, tuple[Tensor, Optional[Tensor]]] = {}
        self._raw: dict[str, Tensor] = {}
        self._active = False
        self._handles = []
        inside_attention = {id(m.out_proj) for m in model.modules() if isinstance(m, nn.MultiheadAttention)}
        for name, module in model.named_modules():
            if isinstance(module, nn.MultiheadAttention):
                params = (module.out_proj.weight, module.out_proj.bias)
            elif isinstance(module, nn.Linear) and id(module) not in inside_attention:
                params = (module.weight, module.bias)
            else:
                continue
            self.units[name] = params
            self._handles.append(module.register_forward_hook(self._hook(name)))
        self.seen: set[str] = set()

    @contextlib.contextmanager
    def recording(self, enabled: bool = True) -> Iterator[None]:
        previous, self._active = self._active, enabled
        try:
            yield
        finally:
            self._active = previous

    def _hook(self, name: str) -> Callable:
        def hook(module: nn.Module, inputs: Any, output: Any) -> None:
            y = output[0] if isinstance(output, tuple) else output
            if not self._active or not isinstance(y, Tensor) or not y.requires_grad:
                return
            y_value = y.detach()
            y.register_hook(lambda grad: self._accumulate(name, grad, y_value))
            self.seen.add(name)

        return hook

    def _accumulate(self, name: str, grad: Tensor, y: Tensor) -> None:
        channels = y.shape[-1]
        gate_grad = (grad.float() * y.float()).reshape(y.shape[0], -1, channels).sum(1)  # [lead, C]
        value = gate_grad.abs().mean(0)
        self._raw[name] = self._raw[name] + value if name in self._raw else value

    def take(self) -> dict[str, Tensor]:
        """The importances accumulated since the last call (``{module name: [C]}``), then cleared."""
        raw, self._raw = self._raw, {}
        return raw

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []


class SoftMask:
    """Eqs. 6-7: keeps ``Î^(≤m−1)`` per gated module and scales gradient rows by ``1 − Î·ξ``."""

    def __init__(self, gates: VirtualGates) -> None:
        self.gates = gates
        self.accumulated: dict[str, Tensor] = {}

    def reset(self) -> None:
        self.accumulated = {}

    def update(self, normalised: dict[str, Tensor]) -> None:
        """Element-wise running max with this copy's normalised importances."""
        for name, value in normalised.items():
            old = self.accumulated.get(name)
            self.accumulated[name] = value.detach() if old is None else torch.maximum(old, value.detach())

    @torch.no_grad()
    def apply(self, xi: float) -> None:
        """Scale the gradient of each gated unit's weight row and bias entry by ``1 − Î_u·ξ``."""
        if xi == 0.0:
            return
        for name, importance in self.accumulated.items():
            weight, bias = self.gates.units[name]
            scale = 1.0 - importance.to(weight.device) * xi  # [C]
            if weight.grad is not None:
                weight.grad.mul_(scale.to(weight.grad.dtype).view(-1, *([1] * (weight.grad.dim() - 1))))
            if bias is not None and bias.grad is not None:
                bias.grad.mul_(scale.to(bias.grad.dtype))


def average_across_ranks(values: dict[str, Tensor], names: list[str], extra: float,
                          sizes: dict[str, int], device: torch.device) -> tuple[dict[str, Tensor], float]:
    """Average the importances (every rank sends every gated module, zeros if unseen) and ``extra``."""
    import torch.distributed as dist

    flat = torch.cat([values[n].float().to(device) if n in values else torch.zeros(sizes[n], device=device)
                      for n in names] + [torch.tensor([extra], device=device)])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    out, offset = {}, 0
    for name in names:
        out[name] = flat[offset:offset + sizes[name]]
        offset += sizes[name]
    return out, float(flat[-1])
