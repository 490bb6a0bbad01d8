"""The ``Method`` contract every baseline and TaPD implements, ``Prediction``, and ``MethodContext``.

A method is built from a ``MethodContext`` (protocol, backbone name and size, options, and a way
to find another run's record), may train one or several models in ``fit`` through the engine's
``Trainer`` protocol (``lengthbench.engine.trainer_protocol``: it declares its stages with
``training_stages()`` — which model each updates, deployed forecaster or auxiliary, its paper
epochs, its updates per batch (``core.budget.StagePlan``) — lets the trainer plan their budgets,
calls the trainer with a task per stage, and never reads the trainer's internals), and answers
``predict(batch, obs_len)`` for any observation length in ``1..t_obs``. The evaluator truncates the
batch before calling ``predict``; a method must not look at steps its ``obs_len`` hides (the
evaluator hands it the truncated history, so it cannot).

Options are the method's hyperparameters. Each method declares them with their defaults in
``default_options``; ``--set key=value`` may only override a declared key (checked here), values
are coerced strictly to the default's type (``lengthbench.core.options.coerce``; a ``Choice``
default makes the option a choice among its enum's values), and the resolved options are part of the
run's config hash (an enum option hashes as its string value).
"""

from __future__ import annotations

import abc
import enum
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping, Optional, Protocol, TypeVar

import torch
from torch import nn

from lengthbench.core.errors import UserError
from lengthbench.core.options import coerce, parse_set_options
from lengthbench.core.protocol import TruncationProtocol

__all__ = [
    "Prediction", "MethodContext", "RecordFinder", "Method", "Choice", "resolve_options", "parse_set_options",
    "build_backbone", "output_prediction", "backbone_prediction", "truncated_loss",
]

C = TypeVar("C", bound="Choice")


class Choice(str, enum.Enum):
    """Base of the modes that options and model configs choose among (``@unique`` subclasses).

    A member is a ``str`` equal to its value and prints as it (``f"{x}"``, ``str(x)``, JSON), so
    records, config hashes and ``--set key=value`` see the plain strings; ``parse`` turns a string
    into a member with an error that lists the choices.
    """

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)

    @classmethod
    def parse(cls: type[C], value: Any, what: str) -> C:
        """``value`` (a member or its string value) as a member; else a ``UserError`` (a
        ``ValueError``) naming ``what``: ``--set alpha_schedule=linear: choose one of paper, code``."""
        try:
            return cls(value)
        except ValueError:
            allowed = ", ".join(str(member.value) for member in cls)
            raise UserError(f"{what}={value}: choose one of {allowed}") from None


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


class RecordFinder(Protocol):
    """Answers "where is the record of run X" for a method (the runner supplies it; methods never
    import the runner or look through the runs folder themselves).

    ``find_record(method, train_lengths=..., windows=None)`` returns the ``record.json`` path of a
    **complete** run (with a checkpoint) of ``method`` with its default options, on the same
    dataset, backbone, preset (with the same preset overrides) and seed as the current run, trained
    on ``train_lengths`` and on ``windows`` (None: the current run's windows), in the current
    run's runs folder; None when there is none, or when that run's config cannot be built here.
    """

    def __call__(self, method: str, *, train_lengths: tuple[int, ...],
                 windows: Optional[str] = None) -> Optional[Path]: ...


@dataclass
class MethodContext:
    """What a method is built from.

    Attributes:
        protocol: the dataset's truncation protocol.
        dataset: dataset name (``sim-av2``, ``av1`` …).
        backbone: backbone name in the registry (``demo``, ``hivt``).
        backbone_size: the backbone's size preset (``small``, ``paper`` …).
        options: the method's options (defaults overridden by ``--set``), resolved by the method.
        train_lengths: observation lengths the method trains on (defaults to the protocol's).
        seed: the run's seed.
        find_record: a ``RecordFinder`` for other runs of this dataset, or None where there is no
            runs folder to look in (a method then does without, e.g. DTO trains its own teacher).
    """

    protocol: TruncationProtocol
    dataset: str = ""
    backbone: str = "demo"
    backbone_size: str = "small"
    options: dict[str, Any] = field(default_factory=dict)
    train_lengths: tuple[int, ...] = ()
    seed: int = 0
    find_record: Optional[RecordFinder] = field(default=None, repr=False, compare=False)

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
    # True where ``fit`` reads the run's step log back on resume (``Trainer.log_rows``; LaKD rebuilds
    # its per-epoch history from it): a partial run's step log must then be kept to continue it.
    resumes_from_step_log: ClassVar[bool] = False
    # Bumped when a change to how the method trains makes its earlier records and checkpoints
    # stale under the same options (hashed into the run's config when non-zero, so they are
    # neither reused nor resumed): IT 1 and DTO 1, their full-length model / teacher trained as Ori.
    recipe_version: ClassVar[int] = 0
    default_options: ClassVar[Mapping[str, Any]] = {}
    # Options added after records of the method were trained, each with the value those records
    # trained with: at that value an option is left out of the run's config (so of its hash), and
    # the records stay the runs they are; any other value is hashed like every option.
    unhashed_defaults: ClassVar[Mapping[str, Any]] = {}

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
        """Train every model the method needs (``data`` holds train/val datasets).

        ``trainer`` is a ``lengthbench.engine.trainer_protocol.Trainer``: the method calls
        ``trainer.plan(self.training_stages(), data.train)`` (each stage's budget, by the preset's
        protocol), then ``trainer.fit(task, data.train, stage=...)`` (or ``trainer.adopt``, for a
        stage whose model another run trained) per planned stage, and may use ``trainer.log``,
        ``trainer.log_rows`` and ``trainer.default_epochs``, nothing else.
        """

    def training_stages(self) -> tuple[Any, ...]:
        """The stages ``fit`` trains, in order, as ``core.budget.StagePlan``s (empty: it trains nothing)."""
        return ()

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


def _resolve_value(value: Any, default: Any, key: str) -> Any:
    if isinstance(default, Choice):
        return type(default).parse(value, f"--set {key}")
    return coerce(value, default, f"--set {key}") if isinstance(value, str) else value


def resolve_options(method: str, defaults: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Defaults updated by overrides, each coerced to its default's type; an unknown key is a
    UserError listing the known ones."""
    options = dict(defaults)
    for key, value in overrides.items():
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise UserError(f"--set {key}: method {method!r} has no option {key!r}; its options: {known}")
        options[key] = _resolve_value(value, defaults[key], key)
    return options


def build_backbone(context: MethodContext, norm_lengths: tuple[int, ...] = (),
                   length_positions: bool = False) -> nn.Module:
    """The context's backbone, sized by its preset, with length-specific norms for ``norm_lengths``
    and, with ``length_positions``, a positional table per length where the backbone has one
    (HiVT; DeMo has none, and ignores it); backbones whose size depends on the history length
    (HiVT's positional table) get the protocol's ``t_obs``, so no parameter is built that no
    input can reach."""
    from lengthbench.core.registry import BACKBONES

    factory = BACKBONES.get(context.backbone)
    parameters = inspect.signature(factory).parameters
    sizes = {"t_fut": context.protocol.t_fut, "norm_lengths": tuple(norm_lengths)}
    if "t_hist" in parameters:  # a history-sized table (HiVT's positions)
        sizes["t_hist"] = context.protocol.t_obs
    if length_positions and "length_positions" in parameters:
        sizes["length_positions"] = True
    return factory(context.backbone_size, **sizes)


def output_prediction(output: Any) -> Prediction:
    """A backbone's decoder output (``traj`` ``[B, K, T_f, 2]``, ``logits`` ``[B, K]``) as a
    Prediction of the focal agent: the final trajectories and softmax mode probabilities, in fp32
    (under bf16 autocast a head's bf16 output has 0.5 m steps between 64 and 128 m)."""
    return Prediction(traj=output.traj.float(), prob=torch.softmax(output.logits.float(), dim=-1))


def backbone_prediction(backbone: nn.Module, batch: dict, obs_len: "int | torch.Tensor") -> Prediction:
    """Run a backbone and turn its final head into a Prediction (``output_prediction``)."""
    return output_prediction(backbone(batch, obs_len))


def truncated_loss(backbone: nn.Module, batch: dict, obs_len: "int | torch.Tensor",
                   protocol: TruncationProtocol) -> dict[str, torch.Tensor]:
    """The backbone's own training loss on ``batch`` truncated to ``obs_len``."""
    from lengthbench.core.protocol import truncate_batch

    truncated = truncate_batch(batch, obs_len, protocol)
    return backbone.loss(truncated, backbone(truncated, obs_len))
