"""LaKD: length-agnostic knowledge distillation (Li et al., NeurIPS 2024, "Length-agnostic Knowledge
Distillation for Trajectory Prediction with Any Length Observations"), on the shared backbone.

What follows the paper (Alg. 1, Eqs. 2-9): per batch, M = 3 copies of each sample with different
observed lengths are processed one after the other; per sample the copy that predicts best so far
(Eq. 2: min over modes of the L2 norm of the focal future error) is the "good" one and distils its
latent feature into every worse copy (KL, Eq. 3), so knowledge flows long → short or short → long;
the loss is ``L_reg + α·L_cls + β·L_kl`` with α = β = 1 (Eq. 9); dynamic soft-masking scales the
gradients of units important to the earlier copies by ``1 − Î·ξ`` (Eqs. 4-8: importance from
virtual gates, per-layer tanh normalisation, running element-wise max, ξ = min(γ·L_reg, 1) when
L_reg < 0 else 0); the optimiser steps **inside** the M loop (M updates per batch).

Choices where the paper is silent or does not fit DeMo ([P] in the spec):

* "Masking" is truncation to the newest T steps; the M lengths are distinct draws from the run's
  training lengths (the protocol's, default) or, ``length_pool=uniform``, from 2..t_obs. If the
  pool has fewer than M lengths, all of them are used. The copies are processed in draw order.
* V = the focal agent's token after the scene encoder; KL(softmax(sg V_good) ‖ softmax(V_m)) with
  the softmax over channels (temperature 1), averaged over the samples whose copy is worse than
  their good one; V_good is stored detached (from the parameters of the step that produced it).
* The supervised loss is the backbone's own ``total`` (all eight DeMo terms, weight 1), with α
  weighting its ``*_cls`` terms: ``total + (α − 1)·Σ *_cls + β·L_kl`` (the backbones put their
  ``*_cls`` terms into ``total`` with weight 1; keys outside ``total`` are not trained on).
* **L_reg for ξ (Eq. 8)** is, as in LaKD, the regression loss as a Laplace NLL — only the
  regression, because only an NLL can go negative and switch ξ on. On DeMo that is the key
  ``final_nll``: the Laplace NLL of the final head's best mode, mean over its valid (step,
  coordinate) elements and the batch. DeMo's own ``final_laplace`` term is *not* usable: it adds
  0.5 × a soft cross-entropy over the modes (≥ 0, about 0.5·ln K ≈ 0.9 when the modes are alike), so
  it stays positive long after the NLL has gone negative and ξ would stay 0; DeMo's smooth-L1
  terms are ≥ 0 as well. On HiVT, ``final_laplace`` already is the bare NLL (its cross-entropy is
  ``final_cls``). ``reg_key=auto`` picks ``final_nll`` on DeMo and ``final_laplace`` on HiVT; any
  loss key can be named instead. ``final_nll`` is computed outside ``total`` (no gradient), so
  gating on it changes nothing else. The value used is the current copy's L_reg (averaged over
  ranks under ``torch.distributed``).
* γ per dataset: −1.35 AV2, −1 AV1 (``gamma=auto``), the paper's values (QCNet on AV2, HiVT on
  AV1). Their NLL scales differ: HiVT, like ``final_nll``, averages over the coordinates; QCNet
  sums over its output dimensions per step (x, y, and the heading when predicted), so its L_reg
  is about twice ours for the same fit. γ is not re-tuned here (option ``gamma``); ξ is clamped
  to [0, 1].
* ξ is logged per step (``xi``: mean over the M copies; the first copy has no earlier importance,
  so ξ has nothing to scale there) and the run record holds its per-epoch means
  (``lakd_xi_per_epoch``), the per-epoch mean L_reg (``lakd_l_reg_per_epoch``) and
  ``lakd_mask_activated`` (ξ > 0 at some step); a run whose mask never activated gets a sentence in
  the notes' ``caveats``. The history is read back from the trainer's step log
  (``Trainer.log_rows("main")``), which a resumed run truncates to its checkpoint and then
  extends, so the epochs finished before a resume are kept.
* Units: the output channels of every ``nn.Linear`` whose forward runs inside ``encode`` (agent
  MLP, Mamba ``in_proj``/``x_proj``/``dt_proj``/``out_proj``, lane pose MLP, the scene blocks' FFN)
  and the output channels of every encoder ``nn.MultiheadAttention`` (its ``out_proj``; the fused
  q/k/v projection is not an ``nn.Linear`` and is not gated). A gate's gradient is computed by a
  forward hook as Σ_tokens ∂L/∂y ⊙ y; I_u is its absolute value averaged over the layer's leading
  (batch) dimension — for the agent encoder and lane layers that dimension is the agents / lanes
  the layer processes, for the scene blocks the scenarios. A unit's weight row and bias entry are
  scaled. Î is reset at every batch; the importance of copy m comes from the backward of copy m.
* Under ``torch.distributed`` the importances and L_reg are averaged across ranks before use, so
  every replica applies the same mask (the mask is applied after the gradient average, before
  clipping, via ``StepControl.backward_and_step(grad_hook=...)``). The gates and the mask are in
  ``baselines.lakd_soft_mask``.
* Budget (``lengthbench.core.budget``): one stage (``main``) updating the one deployed forecaster
  (``backbone``), each of the M optimiser steps per batch counted as an update. Under
  ``budget=updates`` LaKD takes U updates like every method (quick: 310 = 103 batches of 3 copies
  and a last batch of 1: 104 batches, a third of the data Ori sees); under
  ``budget=paper`` the paper's schedule: the preset's epochs, M updates per batch (quick: 5 × 62 ×
  3 = 930). Either way the learning rate is set per update, the warm-up and cosine spanning the
  stage's updates. On the last batch of a budget that M does not divide, only the copies the
  budget has updates left for are processed (``StepControl.updates_left``). Val curve at ``t_obs``.
"""

from __future__ import annotations

import contextlib
import random
from enum import unique
from typing import Any, Callable, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from baselines.lakd_soft_mask import SoftMask, VirtualGates, average_across_ranks, normalise_importance
from lengthbench.core.budget import StagePlan
from lengthbench.core.errors import UserError
from lengthbench.core.method import Choice, Method, Prediction, backbone_prediction, build_backbone
from lengthbench.core.protocol import truncate_batch
from lengthbench.core.registry import register_method
from lengthbench.engine.distributed import dist_info
from lengthbench.engine.trainer_protocol import StepControl, Trainer, TrainTask

__all__ = ["LaKD", "LengthPool", "VirtualGates", "SoftMask", "normalise_importance", "soft_mask_xi",
           "focal_min_error", "latent_kl", "dataset_gamma", "regression_key", "per_epoch_means"]

_GAMMA_BY_FAMILY = {"av2": -1.35, "av1": -1.0}
# The backbone loss key holding a pure Laplace NLL of the focal regression (LaKD's L_reg).
_REG_KEY_BY_BACKBONE = {"demo": "final_nll", "hivt": "final_laplace"}


def dataset_gamma(value: Any, protocol_name: str) -> float:
    """γ: ``"auto"`` gives the paper's value for the dataset family (AV2 −1.35, AV1 −1), else a float."""
    if str(value).strip().lower() == "auto":
        family = protocol_name.lower().removeprefix("sim-")
        if family not in _GAMMA_BY_FAMILY:
            raise UserError(f"lakd: no default gamma for {protocol_name!r}; give one with --set gamma=VALUE")
        return _GAMMA_BY_FAMILY[family]
    try:
        return float(value)
    except ValueError:
        raise UserError(f"--set gamma={value}: lakd expects a number or 'auto'") from None


def regression_key(value: Any, backbone: str) -> str:
    """The loss key ξ gates on: ``"auto"`` gives the backbone's pure regression NLL, else the name."""
    key = str(value).strip()
    if key.lower() != "auto":
        return key
    if backbone not in _REG_KEY_BY_BACKBONE:
        raise UserError(f"lakd: no default reg_key for backbone {backbone!r}; name its regression-NLL loss "
                        "term with --set reg_key=KEY")
    return _REG_KEY_BY_BACKBONE[backbone]


@unique
class LengthPool(Choice):
    """The option ``length_pool``: draw the M lengths from the run's training lengths (``protocol``,
    the protocol's by default) or from ``uniform`` 2..t_obs."""

    PROTOCOL = "protocol"
    UNIFORM = "uniform"


def per_epoch_means(rows: Sequence[Mapping[str, Any]], columns: tuple[str, ...]) -> Optional[dict[str, list[float]]]:
    """Per-epoch means of ``columns`` from a trainer's step log rows (``Trainer.log_rows``, each with
    an ``epoch``), epochs in order; None when there are no rows or they lack a column."""
    if not rows or any(c not in rows[0] for c in ("epoch", *columns)):
        return None
    by_epoch: dict[int, list[Mapping[str, Any]]] = {}
    for row in rows:
        by_epoch.setdefault(int(row["epoch"]), []).append(row)
    return {c: [sum(float(r[c]) for r in by_epoch[e]) / len(by_epoch[e]) for e in sorted(by_epoch)]
            for c in columns}


def soft_mask_xi(l_reg: float, gamma: float) -> float:
    """Eq. 8: ξ = min(γ·L_reg, 1) when L_reg < 0, else 0 (clamped at 0 for a positive γ)."""
    if not l_reg < 0:
        return 0.0
    return max(0.0, min(gamma * l_reg, 1.0))


def focal_min_error(traj: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Eq. 2: ``min_k sqrt(Σ_t ‖x̂_t^k − x_t‖²)`` over valid steps. traj ``[B,K,T,2]``, target ``[B,T,2]``,
    valid ``[B,T]`` → ``[B]``."""
    err = (traj.float() - target.float().unsqueeze(1)).pow(2).sum(-1)  # [B, K, T]
    err = (err * valid.unsqueeze(1).to(err.dtype)).sum(-1)
    return err.min(dim=1).values.sqrt()


def latent_kl(good: Tensor, current: Tensor, select: Tensor) -> Tensor:
    """``KL(softmax(sg good) ‖ softmax(current))`` over channels, averaged over the selected samples.

    good, current ``[B, D]``; select ``[B]`` bool. 0 (keeping the graph) when none is selected.
    """
    log_current = F.log_softmax(current.float(), dim=-1)
    log_good = F.log_softmax(good.detach().float(), dim=-1)
    kl = (log_good.exp() * (log_good - log_current)).sum(-1)  # [B]
    weight = select.to(kl.dtype)
    return (kl * weight).sum() / weight.sum().clamp(min=1.0)


@register_method("lakd")
class LaKD(Method):
    """LaKD on the shared backbone; see the module docstring."""

    name = "lakd"
    label = "LaKD"
    order = 50
    resumes_from_step_log = True  # its per-epoch xi / L_reg history (``per_epoch_means``)
    default_options = {"copies": 3, "length_pool": LengthPool.PROTOCOL, "alpha": 1.0, "beta": 1.0, "gamma": "auto",
                       "reg_key": "auto", "soft_mask": True}

    def __init__(self, context) -> None:
        super().__init__(context)
        self.backbone = build_backbone(context)
        self.gamma = dataset_gamma(self.options["gamma"], context.protocol.name)
        self.reg_key = regression_key(self.options["reg_key"], context.backbone)
        if self.options["length_pool"] == LengthPool.PROTOCOL:
            self.pool = tuple(sorted(context.train_lengths))
        else:
            self.pool = tuple(range(min(2, self.protocol.t_obs), self.protocol.t_obs + 1))
        if int(self.options["copies"]) < 1:
            raise UserError(f"--set copies={self.options['copies']}: lakd needs at least 1 copy")
        self.copies = min(int(self.options["copies"]), len(self.pool))
        self.gates: Optional[VirtualGates] = None
        self.mask: Optional[SoftMask] = None
        self.history: Optional[dict[str, list[float]]] = None  # per-epoch means of xi and L_reg, after fit

    def modules(self) -> dict[str, nn.Module]:
        return {"backbone": self.backbone}

    # ------------------------------------------------------------------ one copy
    def copy_losses(self, batch: dict, obs_len: int, good: Optional[tuple[Tensor, Tensor]],
                    record: bool) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """Forward one copy; returns (loss terms with ``kl`` and ``total``, D_m ``[B]``, V_m ``[B, D]``)."""
        truncated = truncate_batch(batch, obs_len, self.protocol)
        recording = self.gates.recording(record) if self.gates is not None else contextlib.nullcontext()
        with recording:
            encoding = self.backbone.encode(truncated, obs_len)
        output = self.backbone.decode(encoding)
        terms = dict(self.backbone.loss(truncated, output))
        key = self.reg_key
        if key not in terms:
            raise UserError(f"--set reg_key={key}: the backbone's loss has no term {key!r}; its terms: "
                            f"{', '.join(k for k in terms if k != 'total')}")
        focal = encoding.focal  # [B, D]
        error = focal_min_error(output.traj.detach(), batch["agent_fut_pos"][:, 0],
                                batch["agent_fut_valid"][:, 0].bool())
        if good is None:
            kl = focal.sum() * 0.0
            worse = torch.zeros_like(error, dtype=torch.bool)
        else:
            worse = error > good[0]
            kl = latent_kl(good[1], focal, worse)
        cls = sum(v for k, v in terms.items() if k.endswith("_cls"))  # each is in the backbone's total with weight 1
        terms["kl"] = kl
        terms["worse_frac"] = worse.float().mean()
        terms["total"] = (terms["total"] + (float(self.options["alpha"]) - 1.0) * cls
                          + float(self.options["beta"]) * kl)
        return terms, error, focal.detach()

    def _grad_hook(self, l_reg: float, update: bool, xi_out: list[float]) -> Callable[[], None]:
        """Runs after the gradient average: average importances/L_reg over ranks, mask with Î^(≤m−1), then
        fold this copy's importance into Î."""
        assert self.gates is not None and self.mask is not None
        gates, mask = self.gates, self.mask

        def hook() -> None:
            raw = gates.take()
            value = l_reg
            _, world = dist_info()
            if world > 1:
                names = sorted(gates.units)
                sizes = {n: int(gates.units[n][0].shape[0]) for n in names}
                raw, value = average_across_ranks(raw, names, l_reg, sizes, gates.units[names[0]][0].device)
                raw = {n: v for n, v in raw.items() if n in gates.seen}
            xi = soft_mask_xi(value, self.gamma) if self.options["soft_mask"] else 0.0
            xi_out.append(xi)
            mask.apply(xi)
            if update:
                mask.update({n: normalise_importance(v) for n, v in raw.items()})

        return hook

    def train_step(self, batch: dict, epoch: int, step: int, control: StepControl) -> dict[str, float]:
        """Alg. 1 for one batch: M copies, each with its own backward and optimiser step (fewer on a last batch
        with fewer updates left in the budget)."""
        assert self.mask is not None
        self.mask.reset()
        lengths = random.sample(self.pool, self.copies)[:control.updates_left]
        good: Optional[tuple[Tensor, Tensor]] = None
        sums: dict[str, float] = {}
        for m, length in enumerate(lengths):
            last = m == len(lengths) - 1
            with control.autocast():
                terms, error, focal = self.copy_losses(batch, length, good, record=not last)
            l_reg = float(terms[self.reg_key].detach())
            xi: list[float] = []
            control.backward_and_step(terms["total"], grad_hook=self._grad_hook(l_reg, not last, xi))
            if good is None:
                good = (error, focal)
            else:
                better = error < good[0]
                good = (torch.where(better, error, good[0]), torch.where(better[:, None], focal, good[1]))
            for key in ("total", "kl", "worse_frac", self.reg_key):
                sums[key] = sums.get(key, 0.0) + float(terms[key].detach())
            sums["xi"] = sums.get("xi", 0.0) + (xi[0] if xi else 0.0)
        return {k: v / len(lengths) for k, v in sums.items()}

    def training_stages(self) -> tuple[StagePlan, ...]:
        return (StagePlan("main", model="backbone", updates_per_batch=self.copies),)

    def fit(self, data: Any, trainer: Trainer) -> None:
        trainer.plan(self.training_stages(), data.train)
        self.gates = VirtualGates(self.backbone)
        self.mask = SoftMask(self.gates)
        try:
            task = TrainTask(modules=self.modules(), custom_step=self.train_step, updates_per_batch=self.copies,
                             val_predict=self.predict, val_length=self.protocol.t_obs)
            trainer.fit(task, data.train, stage="main")
        finally:
            self.gates.remove()
            self.gates = None
            self.mask = None
        # The trainer's step log is the durable record: a resumed run truncates it to its
        # checkpoint and appends, and a stage found already trained leaves it as it was.
        self.history = per_epoch_means(trainer.log_rows("main"), ("xi", self.reg_key))

    def predict(self, batch: dict, obs_len: int) -> Prediction:
        return backbone_prediction(self.backbone, batch, obs_len)

    def record_notes(self) -> dict[str, Any]:
        return {
            "copies_per_batch": self.copies,
            "length_pool": list(self.pool) if len(self.pool) <= 10 else f"{self.pool[0]}..{self.pool[-1]}",
            "gamma": self.gamma,
            "optimizer_steps_per_batch": self.copies,
            "latent": "focal agent token after the scene encoder; KL(softmax(sg V_good) || softmax(V_m))",
            "l_reg": f"backbone loss term {self.reg_key!r} (pure Laplace NLL of the focal regression)",
            "gated_units": "output channels of encoder nn.Linear layers and encoder attention out_proj",
            **self._xi_notes(),
        }

    def _xi_notes(self) -> dict[str, Any]:
        """ξ per epoch, whether the soft mask ever acted, and a caveat when it did not."""
        if self.history is None:
            return {"lakd_xi_per_epoch": None, "lakd_mask_activated": None,
                    "caveats": ["LaKD: the ξ history is unavailable (no training step log), so whether its "
                                "soft gradient mask ever activated is unknown."]}
        xi = [float(v) for v in self.history["xi"]]
        notes: dict[str, Any] = {"lakd_xi_per_epoch": xi,
                                 "lakd_l_reg_per_epoch": [float(v) for v in self.history[self.reg_key]],
                                 "lakd_mask_activated": any(v > 0 for v in xi)}
        if not notes["lakd_mask_activated"]:
            if not self.options["soft_mask"]:
                why = "soft masking was switched off (soft_mask=false)"
            elif self.gamma >= 0:
                why = f"γ = {self.gamma:g} is not negative, so ξ = min(γ·L_reg, 1) is never positive"
            else:
                why = (f"L_reg ({self.reg_key!r}, the regression NLL) never went below 0 in a training step, so "
                       f"ξ = min(γ·L_reg, 1) with γ = {self.gamma:g} stayed 0")
            notes["caveats"] = [f"LaKD's soft gradient mask never activated: {why}; this run is LaKD with "
                                f"the latent KL distillation only, without dynamic soft-masking."]
        return notes
