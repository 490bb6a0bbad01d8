"""Every learned method's training loss, on every backbone: each term reaches the total, every
trainable parameter gets a gradient from it, nothing else does, and the weights shape the predictions.

One test over the registry (every learned method × every backbone, ``tiny`` sizes, fake samples).
The method's own ``fit`` runs against ``StageProbe``, a trainer with nothing but the ``Trainer``
protocol: for each stage it is handed (``trainer.fit(task, ...)``) it takes one batch, runs the
task's loss (or its ``custom_step`` with a fake ``StepControl`` that records every loss passed to
``backward_and_step``), and backpropagates each total. It optimises nothing: the checks are on the
gradients of the stage as the method defines it.

For each stage (and each optimiser update of a ``custom_step``):

* every loss term that carries a gradient reaches the total: the total's autograd graph contains
  the term's node, or the term is a sum of nodes of that graph (FLN re-sums its per-length
  backbone terms for the log; ``reaches_total`` follows additions only). A term computed but not
  added to the total (CLLS's contrastive term, or any distillation term) fails here. Terms logged
  detached (TaPD's stage-1 ``pred``/``pkd``, DeMo's ``final_nll``) carry no graph and are not
  checked here (``test_tapd.py`` checks TaPD's stage-1 total against them numerically);
* every parameter of the stage's trainable modules (``task.modules``) that requires grad gets a
  non-None, finite gradient from the total, and every trainable module a nonzero one;
* no parameter outside them gets a gradient: frozen modules (DTO's teacher, TaPD's TBM in stage 3)
  and the other stages' models (IT's other lengths). The probe, unlike ``EpochTrainer``, does not
  set ``requires_grad=False`` on frozen modules, so this checks the method's own isolation.

After ``fit``: every parameter the method saves (``modules()``) was trainable in some stage, and
perturbing any saved module changes the predictions at some protocol length (perturbing all of
them changes them at every length).

Allowed exceptions (precise, with the reason):

* ``NO_GRADIENT_ALLOWED`` — none today. Length-specific norms (``LengthNorm``) hold all lengths in
  one ``Parameter`` ``[lengths, D]``, and every stage's batch holds every length it trains on, so
  no parameter is left without a gradient. A parameter may have an exactly zero gradient
  legitimately (DeMo's ``time_decoder.predictor.score.2.bias`` shifts every mode's logit equally,
  and the losses are softmax-shift invariant), so only non-None and finite is required per
  parameter, and a nonzero gradient per trainable module.
* ``NOT_ON_INFERENCE_PATH`` — CLLS's ``head``: the projection head shapes the contrastive
  embedding in training only; inference uses the backbone (``baselines/clls.py``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Callable, Optional

import pytest
import torch
from fake_samples import FakeSamples
from fake_trainer import QuietTrainer
from helpers_batch import random_batch
from torch import nn

from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.core.registry import BACKBONES, METHODS
from lengthbench.data.sample import collate
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer_protocol import Trainer, TrainTask

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
SHAPE = dict(agents=4, lanes=6, t_obs=TINY.t_obs, t_fut=TINY.t_fut)
LEARNED = tuple(sorted(name for name in METHODS.names() if METHODS.get(name).needs_training))

NO_GRADIENT_ALLOWED: dict[tuple[str, str], str] = {}  # (method, "module.parameter") -> reason; see the docstring
NOT_ON_INFERENCE_PATH: dict[tuple[str, str], str] = {
    ("clls", "head"): "the projection head is used in training only; inference runs the backbone alone",
}


@pytest.fixture(autouse=True)
def tiny_sizes(tiny_backbones):
    """Every test here builds the ``tiny`` backbones on one thread (``conftest.tiny_backbones``)."""


# ----------------------------------------------------------------------------- graph helpers
def graph_nodes(tensor: torch.Tensor) -> set:
    """Every autograd node ``tensor`` depends on (its ``grad_fn`` and everything below it)."""
    seen, stack = set(), [tensor.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        stack.extend(child for child, _ in node.next_functions)
    return seen


def reaches_total(term: torch.Tensor, total_nodes: set) -> bool:
    """Whether ``term`` is a node of the total's graph, or a sum of such nodes (a per-length term
    re-summed for the log, as FLN's ``sum_terms`` makes). Only additions are followed: a term
    computed from the total's inputs but never added to it (its own node is outside the graph)
    does not count."""

    def reaches(node) -> bool:
        if node in total_nodes:
            return True
        if not type(node).__name__.startswith("AddBackward"):
            return False
        children = [child for child, _ in node.next_functions if child is not None]
        return bool(children) and all(reaches(child) for child in children)

    return reaches(term.grad_fn)


# ----------------------------------------------------------------------------- the probe
@dataclass
class Update:
    """One backward of one stage: the gradients it left, the loss terms it came from."""

    stage: str
    trainable: dict[str, nn.Module]
    frozen: dict[str, nn.Module]
    grads: dict[int, Optional[torch.Tensor]]
    checked_terms: list[str]
    unreached_terms: list[str]
    total: float


@dataclass
class StageProbe(QuietTrainer):
    """A ``Trainer`` (the protocol only) that backpropagates one batch of every stage it is given.

    ``known`` are modules whose parameters are checked for leaked gradients in every stage (the
    method's saved modules; the tasks' modules and frozen modules are added as they come).
    ``terms_of`` (optional) returns the loss terms of the latest ``custom_step`` update.
    """

    batch: dict
    known: dict[str, nn.Module]
    terms_of: Optional[Callable[[], dict]] = None
    updates: list[Update] = field(default_factory=list)
    tasks: list[tuple[str, TrainTask]] = field(default_factory=list)

    def parameters(self) -> dict[int, nn.Parameter]:
        return {id(p): p for module in self.known.values() for p in module.parameters()}

    def fit(self, task: TrainTask, data, stage: str = "main", epochs: Optional[int] = None) -> None:
        self.tasks.append((stage, task))
        for name, module in {**task.modules, **task.frozen}.items():
            self.known.setdefault(f"{stage}:{name}", module)
        for module in task.modules.values():
            module.train()
        for module in task.frozen.values():
            module.eval()
        if task.custom_step is not None:
            task.custom_step(self.batch, 0, 0, _Control(self, task, stage))
            return
        terms = task.loss(self.batch, 0, 0)
        self.backward(task, stage, terms["total"], terms)

    def backward(self, task: TrainTask, stage: str, total: torch.Tensor, terms: dict) -> None:
        assert total.dim() == 0 and torch.isfinite(total), f"[{stage}] total {total}"
        nodes = graph_nodes(total)
        checked = [key for key, value in terms.items()
                   if key != "total" and isinstance(value, torch.Tensor) and value.grad_fn is not None]
        unreached = [key for key in checked if not reaches_total(terms[key], nodes)]
        params = self.parameters()
        for param in params.values():
            param.grad = None
        total.backward()
        self.updates.append(Update(stage, dict(task.modules), dict(task.frozen),
                                   {key: (None if p.grad is None else p.grad.detach().clone())
                                    for key, p in params.items()}, checked, unreached, float(total.detach())))
        for param in params.values():
            param.grad = None


class _Control:
    """A ``StepControl`` whose ``backward_and_step`` records the update instead of stepping."""

    def __init__(self, probe: StageProbe, task: TrainTask, stage: str) -> None:
        self.probe, self.task, self.stage, self.step = probe, task, stage, 0
        self.updates_left = task.updates_per_batch  # one batch: every update the task takes per batch

    def autocast(self):
        return contextlib.nullcontext()

    def backward_and_step(self, loss: torch.Tensor, grad_hook=None) -> None:
        terms = self.probe.terms_of() if self.probe.terms_of is not None else {}
        assert terms, (f"[{self.stage}] a custom_step whose loss terms this test cannot see: teach "
                       "_capture_custom_terms the method's loss function")
        assert terms["total"] is loss, "the custom step backpropagates another total than its terms'"
        self.probe.backward(self.task, self.stage, loss, terms)
        # the method's hook (LaKD's soft mask) runs on the gradients, as the trainer would call it
        params = self.probe.parameters()
        for key, grad in self.probe.updates[-1].grads.items():
            params[key].grad = None if grad is None else grad.clone()
        if grad_hook is not None:
            grad_hook()
        for param in params.values():
            param.grad = None


def _capture_custom_terms(method) -> Callable[[], dict]:
    """For methods with a ``custom_step``: the terms of each update, from the method's loss
    function (LaKD's ``copy_losses``, wrapped on the instance)."""
    latest: dict[str, dict] = {"terms": {}}
    if hasattr(method, "copy_losses"):
        original = method.copy_losses

        def copy_losses(*args, **kwargs):
            out = original(*args, **kwargs)
            latest["terms"] = out[0]
            return out

        method.copy_losses = copy_losses
    return lambda: latest["terms"]


def _names(modules: dict[str, nn.Module]) -> dict[int, str]:
    return {id(p): f"{root}.{name}" for root, module in modules.items() for name, p in module.named_parameters()}


def _predictions(method, batch: dict) -> dict[int, list[torch.Tensor]]:
    method.train_mode(False)
    out = {}
    with torch.no_grad():
        for length in range(1, TINY.t_obs + 1):
            prediction = method.predict(truncate_batch(batch, length, TINY), length)
            out[length] = [t.clone() for t in (prediction.traj, prediction.prob, prediction.backfill) if t is not None]
    return out


def _changed(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return any(not torch.equal(x, y) for x, y in zip(a, b, strict=True))


@contextlib.contextmanager
def _perturbed(modules: list[nn.Module], seed: int):
    """Every parameter of ``modules`` moved by a small random amount; restored afterwards."""
    saved = [{k: v.clone() for k, v in m.state_dict().items()} for m in modules]
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in modules:
            for param in module.parameters():
                param.add_(0.05 * torch.randn(param.shape, generator=generator, dtype=param.dtype))
    try:
        yield
    finally:
        for module, state in zip(modules, saved, strict=True):
            module.load_state_dict(state)


# ----------------------------------------------------------------------------- the test
def test_the_registry_is_covered() -> None:
    assert {"ori", "it", "dto", "fln", "lakd", "clls", "tapd", "tapd-oaf", "tapd-ps"} <= set(LEARNED)
    assert set(BACKBONES.names()) == {"demo", "hivt"}


@pytest.mark.parametrize("backbone", BACKBONES.names())
@pytest.mark.parametrize("name", LEARNED)
def test_every_term_reaches_the_total_and_every_trained_parameter_gets_a_gradient(name: str, backbone: str) -> None:
    torch.manual_seed(0)
    method = METHODS.get(name)(MethodContext(protocol=TINY, dataset="sim-av2", backbone=backbone,
                                             backbone_size="tiny"))
    saved = method.modules()
    data = FakeSamples(4, seed=1, **SHAPE)
    probe = StageProbe(batch=collate([data[i] for i in range(len(data))]), known=dict(saved),
                       terms_of=_capture_custom_terms(method))
    assert isinstance(probe, Trainer)
    method.fit(TrainData(train=data, val=None), probe)
    assert probe.updates, f"{name} trained nothing"
    names = {}
    for module_map in [saved, *({f"{s}:{k}": v for k, v in {**t.modules, **t.frozen}.items()}
                                for s, t in probe.tasks)]:
        names.update(_names(module_map))

    trained: set[int] = set()
    for update in probe.updates:
        where = f"{name}/{backbone} stage {update.stage!r}"
        assert not update.unreached_terms, f"{where}: loss terms that do not reach the total: {update.unreached_terms}"
        trainable = {id(p) for m in update.trainable.values() for p in m.parameters() if p.requires_grad}
        trained |= trainable
        missing = sorted(names[k] for k in trainable if update.grads[k] is None
                         and (name, names[k]) not in NO_GRADIENT_ALLOWED)
        assert not missing, f"{where}: trainable parameters without a gradient from the total: {missing}"
        bad = sorted(names[k] for k in trainable
                     if update.grads[k] is not None and not torch.isfinite(update.grads[k]).all())
        assert not bad, f"{where}: non-finite gradients: {bad}"
        for module_name, module in update.trainable.items():
            norm = sum(float(update.grads[id(p)].abs().sum()) for p in module.parameters()
                       if update.grads.get(id(p)) is not None)
            assert norm > 0, f"{where}: module {module_name!r} gets an all-zero gradient"
        leaked = sorted(names[k] for k, g in update.grads.items() if k not in trainable and g is not None)
        assert not leaked, f"{where}: parameters outside the stage's trainable modules got gradients: {leaked[:6]}"
        for frozen_name, module in update.frozen.items():
            assert not module.training, f"{where}: frozen module {frozen_name!r} left in training mode"

    untrained = sorted(names[id(p)] for m in saved.values() for p in m.parameters()
                       if p.requires_grad and id(p) not in trained)
    assert not untrained, f"{name}/{backbone}: saved parameters that no stage trains: {untrained[:6]}"

    batch = random_batch(batch_size=2, agents=4, lanes=3, points=6, t_hist=TINY.t_obs, t_fut=TINY.t_fut, seed=5)
    before = _predictions(method, batch)
    for length, outputs in before.items():
        assert all(torch.isfinite(t).all() for t in outputs), f"{name}/{backbone}: non-finite prediction at {length}"
    with _perturbed(list(saved.values()), seed=1):
        after = _predictions(method, batch)
    same = [length for length in before if not _changed(before[length], after[length])]
    assert not same, f"{name}/{backbone}: perturbing every weight leaves the predictions at {same} unchanged"
    for seed, (module_name, module) in enumerate(saved.items(), start=2):
        with _perturbed([module], seed=seed):
            after = _predictions(method, batch)
        shapes = any(_changed(before[n], after[n]) for n in before)
        if (name, module_name) in NOT_ON_INFERENCE_PATH:  # keep the allow-list honest
            assert not shapes, f"{name}/{backbone}: {module_name!r} is listed as training-only but shapes predictions"
        else:
            assert shapes, f"{name}/{backbone}: the saved module {module_name!r} does not shape any prediction"
    restored = _predictions(method, batch)
    assert not any(_changed(before[n], restored[n]) for n in before), "the perturbation was not undone"
