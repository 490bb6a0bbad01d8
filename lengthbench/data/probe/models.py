"""The probe's predictors: closed-form ridge, a small MLP, constant velocity; and ADE/FDE.

All of them map a design matrix ``[S, D]`` (``features.design_matrix``) to one future trajectory
``[S, T_f, 2]`` in the agent-centric frame (a single mode). They are deliberately simple: the
probe asks how much the focal agent's own history tells about its future, not how well a
benchmarked method does.

- Ridge: least squares with an unpenalised intercept and penalty ``λ · S · |W|²`` on inputs the
  caller scaled to about unit RMS (``ChannelScale``), so one grid ``RIDGE_LAMBDAS`` suits any
  dataset; λ is chosen by FDE on a held-out part of train, then the model is refit on all of train.
  One eigendecomposition of the Gram matrix serves every λ.
- MLP: ``D → hidden → hidden → 2·T_f`` (ReLU), Adam on the mean displacement error (ADE) of
  full minibatches in a seeded order (``batch_size``, smaller on small training sets so that an
  epoch has at least ``MIN_STEPS_PER_EPOCH`` steps), early stopping on the held-out ADE (the best
  epoch's weights are kept), at most ``max_epochs`` epochs. Outputs are scaled by the targets' RMS.
- Constant velocity: the reference row, as the ``cv`` baseline does it: the displacement between
  the oldest and newest valid position within the newest ``window_steps`` visible steps, per step,
  continued from the newest position (positions only; zero velocity with one valid step).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Final

import torch
from torch import nn

from lengthbench.data.probe.features import FocalHistory

__all__ = ["RIDGE_LAMBDAS", "MLPConfig", "RidgeProbe", "MLPProbe", "fit_ridge", "fit_mlp",
           "constant_velocity", "displacement_errors"]

RIDGE_LAMBDAS: Final = (1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
CV_WINDOW_STEPS: Final = 10  # the cv baseline's default window (1 s at 10 Hz)
MIN_STEPS_PER_EPOCH: Final = 8  # small training sets get smaller minibatches ...
MIN_BATCH: Final = 16  # ... down to this size


def displacement_errors(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample ADE and FDE (metres) of single-mode predictions.

    Args:
        pred, target: ``[S, T_f, 2]``.
    Returns:
        ``(ade [S], fde [S])``.
    """
    dist = torch.hypot(pred[..., 0] - target[..., 0], pred[..., 1] - target[..., 1])  # [S, T_f]
    return dist.mean(dim=1), dist[:, -1]


# --------------------------------------------------------------------------------------------
# Ridge


@dataclass(frozen=True)
class RidgeProbe:
    """A fitted ridge map: ``pred = (x − x_mean) @ weight + y_mean``, reshaped to ``[S, T_f, 2]``.

    Attributes:
        weight: ``[D, 2·T_f]`` f64. x_mean: ``[D]``. y_mean: ``[2·T_f]``. lam: the chosen λ.
        holdout_fde: held-out FDE (m) of each λ tried, ``{λ: FDE}``.
    """

    weight: torch.Tensor
    x_mean: torch.Tensor
    y_mean: torch.Tensor
    lam: float
    holdout_fde: dict

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """``x [S, D]`` → ``[S, T_f, 2]`` f32."""
        out = (x.double() - self.x_mean) @ self.weight + self.y_mean
        return out.view(x.shape[0], -1, 2).float()


def _ridge_solutions(x: torch.Tensor, y: torch.Tensor, lams: tuple[float, ...]):
    """``(x_mean, y_mean, [W_λ for λ in lams])`` of centred ridge on ``x [S, D]``, ``y [S, O]`` (f64)."""
    x_mean, y_mean = x.mean(dim=0), y.mean(dim=0)
    xc, yc = x - x_mean, y - y_mean
    count = x.shape[0]
    gram = xc.T @ xc / count  # [D, D]
    evals, evecs = torch.linalg.eigh(gram)
    projected = evecs.T @ (xc.T @ yc / count)  # [D, O]
    weights = [evecs @ (projected / (evals.clamp_min(0.0) + lam)[:, None]) for lam in lams]
    return x_mean, y_mean, weights


def fit_ridge(x: torch.Tensor, target: torch.Tensor, holdout: torch.Tensor,
              lams: tuple[float, ...] = RIDGE_LAMBDAS) -> RidgeProbe:
    """Choose λ by held-out FDE, then refit on all rows.

    Args:
        x: ``[S, D]`` design matrix (scaled). target: ``[S, T_f, 2]``.
        holdout: ``[S]`` bool, the rows that score each λ (they are left out of that fit).
    """
    x, y = x.double(), target.reshape(target.shape[0], -1).double()
    fit_rows = ~holdout
    if len(lams) > 1 and bool(holdout.any()) and bool(fit_rows.any()):
        x_mean, y_mean, weights = _ridge_solutions(x[fit_rows], y[fit_rows], lams)
        scores = {}
        for lam, weight in zip(lams, weights):
            pred = ((x[holdout] - x_mean) @ weight + y_mean).view(-1, target.shape[1], 2)
            scores[lam] = float(displacement_errors(pred, target[holdout].double())[1].mean())
        best = min(lams, key=lambda lam: (scores[lam], -lam))  # ties: the stronger penalty
    else:
        scores, best = {}, lams[0]
    x_mean, y_mean, (weight,) = _ridge_solutions(x, y, (best,))
    return RidgeProbe(weight=weight, x_mean=x_mean, y_mean=y_mean, lam=best, holdout_fde=scores)


# --------------------------------------------------------------------------------------------
# MLP


@dataclass(frozen=True)
class MLPConfig:
    """The probe MLP and its training (all recorded with the probe's settings)."""

    hidden: int = 128
    lr: float = 1e-3
    batch_size: int = 256
    max_epochs: int = 300
    patience: int = 20  # epochs without a better held-out ADE before stopping

    def __post_init__(self) -> None:
        for name in ("hidden", "batch_size", "max_epochs", "patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MLPConfig.{name} must be a positive integer, got {value!r}")
        if not self.lr > 0:
            raise ValueError(f"MLPConfig.lr must be positive, got {self.lr!r}")

    def to_dict(self) -> dict:
        return {"layers": "2 hidden, ReLU", "optimizer": "Adam", "loss": "ADE", **asdict(self)}


class MLPProbe(nn.Module):
    """``[S, D]`` → ``[S, T_f, 2]``: two hidden ReLU layers; outputs are multiplied by ``target_scale``."""

    def __init__(self, in_features: int, t_fut: int, hidden: int, target_scale: float) -> None:
        super().__init__()
        self.t_fut = t_fut
        self.target_scale = float(target_scale)
        self.net = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * t_fut))
        self.epochs_run = 0
        self.best_epoch = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).view(x.shape[0], self.t_fut, 2) * self.target_scale

    @torch.no_grad()
    def predict(self, x: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
        self.eval()
        return torch.cat([self(x[i:i + chunk]) for i in range(0, x.shape[0], chunk)]) if x.shape[0] else \
            torch.zeros(0, self.t_fut, 2)


def _mean_ade(model: MLPProbe, x: torch.Tensor, target: torch.Tensor) -> float:
    return float(displacement_errors(model.predict(x), target)[0].mean())


def fit_mlp(x: torch.Tensor, target: torch.Tensor, holdout: torch.Tensor, config: MLPConfig, seed: int) -> MLPProbe:
    """Train one probe MLP with early stopping on the ``holdout`` rows; deterministic given ``seed``.

    Args:
        x: ``[S, D]`` design matrix (scaled). target: ``[S, T_f, 2]``. holdout: ``[S]`` bool.
    Returns:
        the model with the best held-out ADE's weights (``epochs_run``, ``best_epoch`` set).
    """
    fit_x, fit_y = x[~holdout], target[~holdout]
    hold_x, hold_y = x[holdout], target[holdout]
    if fit_x.shape[0] == 0:
        raise ValueError("fit_mlp: every row is held out; use more training samples")
    scale = float(fit_y.pow(2).mean().sqrt().clamp_min(1e-3))
    generator = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):  # the init draws from a seeded stream, not the caller's
        torch.manual_seed(int(seed))
        model = MLPProbe(x.shape[1], target.shape[1], config.hidden, scale)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    best_score, best_state, stale = math.inf, None, 0
    count = fit_x.shape[0]
    size = min(config.batch_size, max(MIN_BATCH, count // MIN_STEPS_PER_EPOCH), count)
    for epoch in range(1, config.max_epochs + 1):
        model.train()
        order = torch.randperm(count, generator=generator)
        for start in range(0, count - size + 1, size):  # full minibatches only; the remainder rotates
            index = order[start:start + size]
            pred = model(fit_x[index])
            loss = displacement_errors(pred, fit_y[index])[0].mean() / scale
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        model.epochs_run = epoch
        if hold_x.shape[0] == 0:  # nothing to stop on: train to the cap
            continue
        score = _mean_ade(model, hold_x, hold_y)
        if score < best_score - 1e-6:
            best_score, stale, model.best_epoch = score, 0, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if stale >= config.patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    else:
        model.best_epoch = model.epochs_run
    model.eval()
    return model


# --------------------------------------------------------------------------------------------
# Constant velocity


def constant_velocity(history: FocalHistory, obs_len: int, window_steps: int = CV_WINDOW_STEPS) -> torch.Tensor:
    """The constant-velocity prediction ``[S, T_f, 2]`` from the newest ``obs_len`` positions."""
    seen = history.truncated(obs_len)
    pos, valid = seen.pos, seen.valid
    steps = pos.shape[1]
    index = torch.arange(steps)
    in_window = valid & (index >= steps - min(window_steps, steps))[None]
    newest = torch.where(in_window, index, -1).max(dim=1).values.clamp_min(0)
    oldest = torch.where(in_window, index, steps).min(dim=1).values.clamp_max(steps - 1)
    has_two = newest > oldest

    def take(i: torch.Tensor) -> torch.Tensor:
        return pos.gather(1, i.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)

    span = (newest - oldest).clamp_min(1).to(pos.dtype)[:, None]
    velocity = torch.where(has_two[:, None], (take(newest) - take(oldest)) / span, torch.zeros_like(span))
    horizon = torch.arange(1, history.t_fut + 1, dtype=pos.dtype)
    return take(newest)[:, None, :] + horizon[None, :, None] * velocity[:, None, :]
