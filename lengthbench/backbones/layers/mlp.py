"""Small feed-forward pieces: ``mlp`` (Linear–GELU–Linear stacks), the transformer ``Mlp``, ``DropPath``."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["mlp", "Mlp", "DropPath"]


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """``Linear(in, hidden) → GELU → Linear(hidden, out)``; keys ``0.*`` and ``2.*`` as in DeMo."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


class Mlp(nn.Module):
    """Transformer feed-forward: ``fc1 → GELU → dropout → fc2 → dropout``."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.drop1 = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop2 = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


class DropPath(nn.Module):
    """Stochastic depth: in training, zero a residual branch per sample with probability ``p``."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        shape = (x.shape[0],) + (1,) * (x.dim() - 1)
        return x * x.new_empty(shape).bernoulli_(keep).div_(keep)

    def extra_repr(self) -> str:
        return f"p={self.p}"
