"""The ``Method`` contract every baseline and TaPD implements, and ``Prediction``.

A method is built from a ``MethodContext`` (protocol, backbone name and size, options), may train
one or several models in ``fit``, and answers ``predict(batch, obs_len)`` for any observation
length in ``1..t_obs``. The evaluator truncates the batch before calling ``predict``; a method
must not look at steps its ``obs_len`` hides (the evaluator hands it the truncated history, so it
cannot).

Options are the method's hyperparameters. Each method declares them with their defaults in
``default_options``; ``--set key=value`` may only override a declared key (checked here), and the
resolved options are part of the run's config hash.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, Optional

import torch
from torch import nn

from lengthbench.core.errors import UserError
from lengthbench.core.protocol import TruncationProtocol

__all__ = [
    "Prediction", "MethodContext", "Method", "resolve_options", "parse_set_options",
    "build_backbone", "backbone_prediction", "truncated_loss",
]


@dataclass
class Prediction:
    """A method's answer for one batch.

    Attributes:
        traj: ``[B, K, T_f, 2]`` predicted future positions of the focal agent (agent-centric frame).
        prob: ``[B, K]`` mode probabilities, summing to 1 over K.
        backfill: for methods that reconstruct the hidden past: ``[B, K_b, T_h, 2]`` reconstructed
            focal histories (``K_b`` hypotheses, most probable first) over the whole standard
            history window, observed steps copied through; else None.
        backfill_prob: ``[B, K_b]`` probabilities of the backfill hypotheses, when given.
    """

    traj: torch.Tensor
    prob: torch.Tensor
    backfill: Optional[torch.Tensor] = None
    backfill_prob: Optional[torch.Tensor] = None

    def __post_init__(self) -> None:
        if self.traj.dim() != 4 or self.prob.shape != self.traj.shape[:2]:
            raise ValueError(
                f"Prediction: traj must be [B, K, T, 2] and prob [B, K]; got {tuple(self.traj.shape)} "
                f"and {tuple(self.prob.shape)}"
            )


@dataclass
class MethodContext:
    """What a method is built from.

    Attributes:
        protocol: the dataset's truncation protocol.
        dataset: dataset name (``sim-av2``, ``av1`` …).
        backbone: backbone name in the registry (``demo``, ``hivt``).
        backbone_size: the backbone's size preset (``small``, ``paper`` …).
        options: the method's resolved options (defaults overridden by ``--set``).
        train_lengths: observation lengths the method trains on (defaults to the protocol's).
        seed: the run's seed.
    """

    protocol: TruncationProtocol
    dataset: str = ""
    backbone: str = "demo"
    backbone_size: str = "small"
    options: dict[str, Any] = field(default_factory=dict)
    train_lengths: tuple[int, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.train_lengths:
            self.train_lengths = tuple(self.protocol.lengths)
        self.train_lengths = tuple(self.protocol.check_length(int(x)) for x in self.train_lengths)


class Method(abc.ABC):
    """Base class: subclasses set ``name``, ``default_options``, and implement the hooks.

    Metadata that reporting reads through the registry (never from a list of names): ``label``,
    the name a table prints (``"TaPD"``; the backbone is prefixed there), and ``order``, the
    method's row position in tables (lower first; ties by name).
    """

    name: ClassVar[str] = ""
    label: ClassVar[str] = ""
    order: ClassVar[int] = 100
    needs_training: ClassVar[bool] = True
    default_options: ClassVar[Mapping[str, Any]] = {}

    @classmethod
    def display_name(cls) -> str:
        """``label``, or ``name`` when a method sets none."""
        return cls.label or cls.name

    def __init__(self, context: MethodContext) -> None:
        self.context = context
        self.protocol = context.protocol
        self.options = resolve_options(self.name, self.default_options, context.options)

    @abc.abstractmethod
    def fit(self, data: Any, trainer: Any) -> None:
        """Train every model the method needs (``data`` holds train/val datasets)."""

    @abc.abstractmethod
    def predict(self, batch: dict, obs_len: int) -> Prediction:
        """Predict from a batch whose history is already truncated to ``obs_len`` steps."""

    def state_dict(self) -> dict[str, Any]:
        return {name: module.state_dict() for name, module in self.modules().items()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        modules = self.modules()
        missing = sorted(set(modules) - set(state))
        unexpected = sorted(set(state) - set(modules))
        if missing or unexpected:
            raise UserError(
                f"checkpoint does not fit method {self.name!r}: missing {missing}, unexpected {unexpected}; "
                "use a checkpoint written by this method and config"
            )
        for name, module in modules.items():
            try:
                module.load_state_dict(state[name])
            except RuntimeError as error:
                first = str(error).strip().splitlines()[0]
                raise UserError(f"checkpoint does not fit method {self.name!r} ({name}): {first}") from None

    def modules(self) -> dict[str, nn.Module]:
        """The trainable modules by name (empty for methods without parameters)."""
        return {}

    def inference_module(self, obs_len: int) -> nn.Module:
        """An ``nn.Module`` whose ``forward(batch)`` runs this method's inference path at ``obs_len``.

        Used by the efficiency probes (parameters, FLOPs, latency).
        """
        method = self

        class _Inference(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.parts = nn.ModuleDict(method.modules())

            def forward(self, batch: dict) -> torch.Tensor:
                return method.predict(batch, obs_len).traj

        return _Inference()

    def to(self, device: torch.device | str) -> "Method":
        for module in self.modules().values():
            module.to(device)
        return self

    def train_mode(self, training: bool) -> None:
        for module in self.modules().values():
            module.train(training)

    def record_notes(self) -> dict[str, Any]:
        """Method-specific facts for the run record (e.g. which model serves which length)."""
        return {}


def _coerce(value: str, default: Any, key: str, method: str) -> Any:
    if isinstance(default, bool):
        lowered = value.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise UserError(f"--set {key}={value}: {method} expects true or false")
    try:
        if isinstance(default, int):
            return int(value)
        if isinstance(default, float):
            return float(value)
        if isinstance(default, (tuple, list)):
            return tuple(type(default[0])(v) for v in value.split(",")) if default else tuple(value.split(","))
    except ValueError:
        raise UserError(f"--set {key}={value}: {method} expects a {type(default).__name__}") from None
    return value


def resolve_options(method: str, defaults: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Defaults updated by overrides; an unknown key is a UserError listing the known ones."""
    options = dict(defaults)
    for key, value in overrides.items():
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise UserError(f"--set {key}: method {method!r} has no option {key!r}; its options: {known}")
        options[key] = _coerce(value, defaults[key], key, method) if isinstance(value, str) else value
    return options


def parse_set_options(pairs: list[str] | None) -> dict[str, str]:
    """``["a=1", "b=x"]`` → ``{"a": "1", "b": "x"}``; malformed pairs are UserErrors."""
    options: dict[str, str] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {pair!r}: write it as key=value")
        options[key.strip()] = value.strip()
    return options


def build_backbone(context: MethodContext, norm_lengths: tuple[int, ...] = ()) -> nn.Module:
    """The context's backbone, sized by its preset, with length-specific norms for ``norm_lengths``."""
    from lengthbench.core.registry import BACKBONES

    factory = BACKBONES.get(context.backbone)
    return factory(context.backbone_size, t_fut=context.protocol.t_fut, norm_lengths=tuple(norm_lengths))


def backbone_prediction(backbone: nn.Module, batch: dict, obs_len: "int | torch.Tensor") -> Prediction:
    """Run a backbone and turn its final head into a Prediction (softmax over mode logits)."""
    output = backbone(batch, obs_len)
    return Prediction(traj=output.traj, prob=torch.softmax(output.logits.float(), dim=-1))


def truncated_loss(backbone: nn.Module, batch: dict, obs_len: "int | torch.Tensor",
                   protocol: TruncationProtocol) -> dict[str, torch.Tensor]:
    """The backbone's own training loss on ``batch`` truncated to ``obs_len``."""
    from lengthbench.core.protocol import truncate_batch

    truncated = truncate_batch(batch, obs_len, protocol)
    return backbone.loss(truncated, backbone(truncated, obs_len))
