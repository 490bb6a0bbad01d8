"""DTO: the frozen teacher gets no gradient and does not move; the student starts as the teacher;
distillation terms vanish when student equals teacher at full length; ``teacher_record=auto`` asks
the context's record finder (and trains the teacher without one); smoke run."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch
from fake_samples import FakeSamples
from helpers_batch import random_batch

from baselines.dto import DTO, attention_kl
from baselines.ori import find_ori_record
from lengthbench.backbones.demo import CONFIGS
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import AV2, TruncationProtocol
from lengthbench.core.registry import DATASETS, METHODS
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer
from tests.helpers_ori import save_ori_record
from tests.tiny_models import TINY_DEMO

TINY_PROTOCOL = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
TINY = TINY_DEMO
# The smoke preset, shrunk further so that the CLI smoke test stays within seconds.
SMOKE_SMALLER = ["--set", "preset.train_size=8", "--set", "preset.batch_size=4", "--set", "preset.val_size=4",
                 "--set", "preset.eval_batch_size=4"]
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4"})


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def context(monkeypatch) -> MethodContext:
    monkeypatch.setitem(CONFIGS, "tiny", TINY)
    return MethodContext(protocol=TINY_PROTOCOL, dataset="sim-av2", backbone_size="tiny")


def tiny_batch(seed: int = 0) -> dict:
    return random_batch(batch_size=4, agents=5, lanes=6, points=10, t_hist=8, t_fut=6, seed=seed)


def trainer(tmp_path, log=lambda s: None) -> EpochTrainer:
    return EpochTrainer(PRESET, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2", log=log)


def test_teacher_gets_no_gradient_and_is_unchanged_by_a_student_step(context, tmp_path) -> None:
    method = DTO(context)
    before = {k: v.clone() for k, v in method.teacher.state_dict().items()}
    student_before = [p.detach().clone() for p in method.student.parameters()]
    task = method.student_task()
    trainer(tmp_path).fit(task, FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10), stage="student")
    assert all(not p.requires_grad and p.grad is None for p in method.teacher.parameters())
    assert all(torch.equal(before[k], v) for k, v in method.teacher.state_dict().items())
    assert any(not torch.equal(a, b) for a, b in zip(student_before, method.student.parameters(), strict=True))

    # a direct backward of the distillation loss reaches the student only
    losses = method.distillation_losses(tiny_batch())
    losses["total"].backward()
    assert all(p.grad is None for p in method.teacher.parameters())
    assert all(torch.isfinite(v) for v in losses.values())


def test_distillation_vanishes_for_a_student_equal_to_the_teacher_at_full_length(context) -> None:
    method = DTO(context)
    method.lengths = (TINY_PROTOCOL.t_obs,)
    method.student.load_state_dict(method.teacher.state_dict())
    method.teacher.eval()
    method.student.eval()
    with torch.no_grad():
        losses = method.distillation_losses(tiny_batch())
    for key in ("enc_mse", "dec_traj", "dec_prob_kl", "dec_attn_kl"):
        assert float(losses[key]) == pytest.approx(0.0, abs=1e-5), key
    method.lengths = (2, 8)  # a short copy (agents hidden by truncation) gives finite, positive terms
    with torch.no_grad():
        losses = method.distillation_losses(tiny_batch())
    assert float(losses["enc_mse"]) > 0 and float(losses["dec_attn_kl"]) > 0
    assert all(torch.isfinite(v) for v in losses.values())


def test_attention_kl_renormalises_the_teacher_over_the_students_keys() -> None:
    teacher = torch.tensor([[[[0.5, 0.25, 0.25]]]])  # [B=1, H=1, Q=1, S=3]
    student = torch.tensor([[[[2 / 3, 1 / 3, 0.0]]]])  # key 2 hidden from the student
    keys = torch.tensor([[True, True, False]])
    assert float(attention_kl(teacher, student, keys)) == pytest.approx(0.0, abs=1e-6)
    assert float(attention_kl(teacher, torch.tensor([[[[0.5, 0.5, 0.0]]]]), keys)) > 0


def test_fit_trains_teacher_then_student(context, tmp_path) -> None:
    method = DTO(context)
    data = TrainData(train=FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10), val=None)
    run = trainer(tmp_path)
    method.fit(data, run)
    assert run.final_checkpoint("teacher").exists() and run.final_checkpoint("student").exists()
    assert "stage 'teacher'" in method.record_notes()["teacher"]
    assert PRESET.budget == "updates" and method.record_notes()["student_init"] == "fresh", \
        "update-matched: the deployed student gets exactly its own U"
    assert set(method.state_dict()) == {"student"}
    prediction = method.predict(tiny_batch(), 2)
    assert prediction.traj.shape == (4, 6, 6, 2)


def test_the_student_starts_from_the_teacher_under_the_paper_budget_only_by_default(context, tmp_path,
                                                                                      monkeypatch) -> None:
    from baselines.dto import StudentInit, starts_from_teacher

    assert DTO.default_options["init_from_teacher"] is StudentInit.AUTO
    assert [starts_from_teacher(StudentInit.AUTO, b) for b in ("paper", "updates")] == [True, False]
    given = ("true", "True", True, "false", False)
    assert [starts_from_teacher(v, "updates") for v in given] == [True, True, True, False, False]
    with pytest.raises(ValueError, match="init_from_teacher=maybe: choose one of auto, true, false"):
        starts_from_teacher("maybe", "paper")
    method = DTO(context)
    copied = []
    monkeypatch.setattr(method.student, "load_state_dict", lambda state: copied.append(set(state)))
    run = EpochTrainer(dataclasses.replace(PRESET, budget="paper"), tmp_path, torch.device("cpu"), seed=0,
                       protocol_name="av2", log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10), val=None), run)
    assert copied == [set(method.teacher.state_dict())], "the student was loaded with the teacher's weights"
    assert method.record_notes()["student_init"] == "from the teacher"


def _ori_record(store: ResultStore, context: MethodContext) -> tuple[object, object]:
    """A complete Ori record (with its checkpoint) in ``store``: (the Ori method, the record path)."""
    torch.manual_seed(3)
    ori = METHODS.get("ori")(context)
    config = {"method": "ori", "stands_for": "the config the runner would build"}
    return ori, save_ori_record(store, config, "0123456789ab", ori.state_dict(), 8)


def _teacher_run(dto: DTO, path, lines: list):
    """A trainer with DTO's plan, and the data it plans for."""
    train = FakeSamples(4, t_obs=8, t_fut=6, lanes=5, points=10)
    run = trainer(path, log=lines.append)
    return run, run.plan(dto.training_stages(), train), TrainData(train=train, val=None)


def test_teacher_record_auto_asks_the_context_and_takes_only_an_equivalent_record(context, tmp_path) -> None:
    store = ResultStore(tmp_path / "runs")
    ori, path = _ori_record(store, context)  # a record without training counts: not the teacher's training
    asked = []

    def find_record(method, *, train_lengths, windows=None):
        asked.append((method, train_lengths, windows))
        return path if train_lengths == TINY_PROTOCOL.lengths else None

    dto = DTO(dataclasses.replace(context, options={"teacher_record": "auto"}, train_lengths=(4, 8),
                                  find_record=find_record))
    assert find_ori_record(dto.context) == path
    assert asked == [("ori", (4, 8), None), ("ori", TINY_PROTOCOL.lengths, None)]  # its lengths, then the protocol's
    lines = []
    run, plan, data = _teacher_run(dto, tmp_path / "auto", lines)
    dto.fit_teacher(data, run, plan)
    assert lines[0] == (f"[teacher] not taking Ori's model from {path}: it holds no training counts; "
                        "training it as Ori") and run.final_checkpoint("teacher").exists()
    assert "adopted_from" not in run.training_record()["models"]["teacher"]["stages"][0]

    explicit = DTO(dataclasses.replace(context, options={"teacher_record": str(path)}))  # needs no finder
    lines = []
    run, plan, data = _teacher_run(explicit, tmp_path / "explicit", lines)
    explicit.fit_teacher(data, run, plan)
    assert lines == [f"[teacher] taken from {path} (its record holds no training counts; not trained again)"]
    assert explicit.teacher_source == f"Ori's model, taken from {path}"
    assert not run.final_checkpoint("teacher").exists()
    adopted = run.training_record()["models"]["teacher"]["stages"][0]
    assert (adopted["adopted_from"], adopted["loaded"], adopted["updates"]) == (str(path), True, 0)
    teacher = zip(ori.backbone.state_dict().values(), explicit.teacher.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in teacher)


def test_a_refused_record_leaves_the_teacher_at_oris_initialisation(context, tmp_path) -> None:
    """``auto`` loads a record before it can judge it; refused, the teacher trains from its own
    initialisation, exactly as with ``teacher_record=`` (empty), not from the record's weights."""
    store = ResultStore(tmp_path / "runs")
    _, path = _ori_record(store, context)  # no training counts: refused
    teachers = []
    for choice, finder in (("auto", lambda method, **kw: path), ("", None)):
        torch.manual_seed(0)
        dto = DTO(dataclasses.replace(context, options={"teacher_record": choice}, find_record=finder))
        run, plan, data = _teacher_run(dto, tmp_path / (choice or "empty"), [])
        dto.fit_teacher(data, run, plan)
        teachers.append(dto.teacher.state_dict())
    assert all(torch.equal(teachers[0][key], teachers[1][key]) for key in teachers[1])


def test_a_named_teacher_record_that_cannot_be_used_is_an_error(context, tmp_path) -> None:
    missing = tmp_path / "sim-av2" / "ori" / "0123456789ab-s0" / "record.json"
    dto = DTO(dataclasses.replace(context, options={"teacher_record": str(missing)}))
    run, plan, data = _teacher_run(dto, tmp_path / "run", [])
    with pytest.raises((UserError, DataError), match=str(missing.parent)):
        dto.fit_teacher(data, run, plan)


@pytest.mark.parametrize("finder", [None, lambda method, **kw: None], ids=["no-finder", "no-match"])
def test_teacher_record_auto_without_a_record_trains_the_teacher(context, tmp_path, finder) -> None:
    dto = DTO(dataclasses.replace(context, options={"teacher_record": "auto"}, find_record=finder))
    assert find_ori_record(dto.context) is None
    lines = []
    run, plan, data = _teacher_run(dto, tmp_path, lines)
    dto.fit_teacher(data, run, plan)
    assert "training it as Ori" in lines[0] and run.final_checkpoint("teacher").exists()
    assert "stage 'teacher' exactly as Ori" in dto.teacher_source


def _sim_missing() -> str:
    if "sim-av2" not in DATASETS:
        return "dataset sim-av2 is not registered yet"
    if importlib.util.find_spec("lengthbench.data.sim.generate") is None:
        return "sim-av2's generator (lengthbench.data.sim.generate) is not written yet"
    return ""


@pytest.mark.skipif(bool(_sim_missing()), reason=_sim_missing() or "sim-av2 ready")
def test_smoke_run_writes_a_record_with_every_length(tmp_path) -> None:
    from lengthbench.cli import main

    code = main(["run", "--method", "dto", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir",
                 str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache"), *SMOKE_SMALLER])
    assert code == 0
    records = ResultStore(tmp_path / "runs").find(method="dto")
    assert len(records) == 1 and set(records[0].metrics) == set(AV2.lengths)
