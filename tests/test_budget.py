"""Training budgets: the update-matched protocol (``budget=updates``) and the papers' schedules
(``budget=paper``) — the plan of every registered method, the updates the trainer really counts in
real runs on a tiny built-in split (LaKD's M per batch, TaPD's split, IT's models, DTO's teacher),
the record's per-model fields and val curve, resume, the config hash, and the tables' footnotes,
sections and refusals."""

from __future__ import annotations

import csv
import io
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

from lengthbench.core.budget import StagePlan, plan_budget, split_in_proportion
from lengthbench.core.config import RunConfig
from lengthbench.core.errors import UserError
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.registry import DATASETS, METHODS
from lengthbench.engine.optim import LRSchedule
from lengthbench.engine.records import ResultStore, config_hash
from lengthbench.engine.runner import build_method, run_method
from tests.helpers_kill import killed_ori_run

LEARNED = ("ori", "it", "dto", "fln", "lakd", "clls", "tapd", "tapd-oaf", "tapd-ps")
SIM = DATASETS.get("sim-av2").protocol

# Quick on the built-in data: 1000 scenes, batch 16 → 62 steps per epoch, 5 epochs → U = 310.
QUICK_STEPS, QUICK_EPOCHS = 62, 5
# method → {model: (deployed, updates under "updates", updates under "paper")} at quick.
QUICK_TABLE = {
    "ori": {"backbone": (True, 310, 310)},
    "it": {f"len{n}": (True, 310, 310) for n in SIM.lengths},
    "dto": {"teacher": (False, 310, 310), "student": (True, 310, 310)},
    "fln": {"net": (True, 310, 310)},
    "lakd": {"backbone": (True, 310, 930)},
    "clls": {"backbone": (True, 310, 310)},
    "tapd": {"oaf": (True, 310, 620), "tbm": (False, 310, 310)},
    "tapd-oaf": {"oaf": (True, 310, 310)},
    "tapd-ps": {"oaf": (True, 310, 310)},
}


def test_the_table_covers_every_registered_learned_method() -> None:
    learned = {name for name in METHODS.names() if METHODS.get(name).needs_training}
    assert learned == set(LEARNED) == set(QUICK_TABLE), "a new learned method: give it a row here"


@pytest.mark.parametrize("name", LEARNED)
def test_the_plan_of_every_method_at_quick(name: str, tiny_backbones) -> None:
    """Under ``updates`` every deployed forecaster gets U = 310 and auxiliary models their own U; under
    ``paper`` every stage its full epochs (LaKD 3 updates per batch)."""
    method = METHODS.get(name)(MethodContext(protocol=SIM, dataset="sim-av2", backbone_size="tiny"))
    stages = method.training_stages()
    for column, protocol in ((1, "updates"), (2, "paper")):
        plan = plan_budget(stages, protocol, epochs=QUICK_EPOCHS, steps_per_epoch=QUICK_STEPS)
        totals: dict[str, list] = {}
        for budget in plan.stages:
            entry = totals.setdefault(budget.model, [budget.deployed, 0])
            entry[1] += budget.updates
        assert {m: tuple(v) for m, v in totals.items()} == {m: (row[0], row[column])
                                                              for m, row in QUICK_TABLE[name].items()}
    if name == "tapd":  # the OAF's U split in proportion to the stages' epochs (1:1), or by pretrain_share
        split = {b.stage: b.updates for b in plan_budget(stages, "updates", epochs=5, steps_per_epoch=62).stages}
        assert split == {"oaf_pretrain": 155, "tbm": 310, "oaf_finetune": 155}
        shared = METHODS.get(name)(MethodContext(protocol=SIM, dataset="sim-av2", backbone_size="tiny",
                                                 options={"pretrain_share": 0.8}))
        split = {b.stage: b.updates for b in plan_budget(shared.training_stages(), "updates", epochs=5,
                                                          steps_per_epoch=62).stages}
        assert split == {"oaf_pretrain": 248, "tbm": 310, "oaf_finetune": 62}


def test_splits_add_up_and_bad_plans_are_one_line_errors() -> None:
    assert split_in_proportion(310, [1, 1]) == [155, 155]
    assert split_in_proportion(311, [1, 1]) == [156, 155] and sum(split_in_proportion(7, [1, 2, 4])) == 7
    two = [StagePlan("a", model="m"), StagePlan("b", model="m")]
    with pytest.raises(UserError, match="cannot give each of the 2 stages"):
        plan_budget(two, "updates", epochs=1, steps_per_epoch=1)
    with pytest.raises(UserError, match="gets no update"):
        plan_budget([StagePlan("a", model="m", weight=1000.0), StagePlan("b", model="m", weight=1.0)],
                    "updates", epochs=1, steps_per_epoch=2)
    with pytest.raises(UserError, match="stage names repeat"):
        plan_budget([StagePlan("a", model="m"), StagePlan("a", model="n")], "paper", epochs=1, steps_per_epoch=1)
    with pytest.raises(UserError, match="choose one of updates, paper"):
        PRESETS["quick"].with_overrides({"budget": "fair"})
    with pytest.raises(UserError, match="applies to budget=updates only"):
        PRESETS["quick"].with_overrides({"budget": "paper", "updates": "100"})
    assert PRESETS["paper"].with_overrides({"budget": "updates", "updates": "100"}).updates == 100
    assert plan_budget([StagePlan("a", model="m")], "updates", epochs=5, steps_per_epoch=62,
                       updates=1000).stages[0].updates == 1000
    config = RunConfig.parse("ori", "sim-av2", set_options=["preset.budget=paper"])
    assert config.resolved_preset().budget == "paper"
    with pytest.raises(UserError, match="applies to budget=updates only"):
        RunConfig.parse("ori", "sim-av2", set_options=["preset.budget=paper", "preset.updates=5"])
    with pytest.raises(UserError, match="pretrain_share"):
        METHODS.get("tapd")(MethodContext(protocol=SIM, dataset="sim-av2", options={"pretrain_share": 1.0}))


def test_presets_budgets_and_the_hash_differs_between_protocols(tmp_path) -> None:
    assert (PRESETS["smoke"].budget, PRESETS["quick"].budget, PRESETS["paper"].budget) == ("updates", "updates",
                                                                                          "paper")
    assert PRESETS["quick"].val_curve and not PRESETS["paper"].val_curve
    hashes = set()
    for budget in ("updates", "paper"):
        spec = RunConfig(method="ori", dataset="sim-av2", preset="smoke", preset_overrides={"budget": budget},
                         runs_dir=str(tmp_path))
        hashes.add(config_hash(build_method(spec)[3]))
    assert len(hashes) == 2


# ------------------------------------------------------------------------------ real runs, tiny
# 8 training scenes in batches of 4 → 2 steps per epoch; 2 epochs → U = 4; warm-up 1 of 2 epochs.
TINY_PRESET = {"backbone_size": "tiny", "train_size": 8, "val_size": 4, "batch_size": 4, "eval_batch_size": 4,
               "epochs": 2, "warmup_epochs": 1}
TRAIN_LENGTHS = (10, 30, 50)  # three keep IT, FLN and TaPD small, and give LaKD its M = 3 copies
# method → {model: (deployed, updates under "updates", under "paper")} at TINY_PRESET.
TINY_TABLE = {
    "ori": {"backbone": (True, 4, 4)},
    "it": {"len10": (True, 4, 4), "len30": (True, 4, 4), "len50": (True, 4, 4)},
    "dto": {"teacher": (False, 4, 4), "student": (True, 4, 4)},
    "fln": {"net": (True, 4, 4)},
    "lakd": {"backbone": (True, 4, 12)},
    "clls": {"backbone": (True, 4, 4)},
    "tapd": {"oaf": (True, 4, 8), "tbm": (False, 4, 4)},
    "tapd-oaf": {"oaf": (True, 4, 4)},
    "tapd-ps": {"oaf": (True, 4, 4)},
}


def _spec(method: str, root: Path, budget: str, **overrides) -> RunConfig:
    return RunConfig(method=method, dataset="sim-av2", preset="smoke",
                     preset_overrides={**TINY_PRESET, "budget": budget, **overrides}, train_lengths=TRAIN_LENGTHS,
                     lengths=(10, 50), runs_dir=str(root / "runs"), cache_dir=str(root / "cache"), device="cpu")


@pytest.fixture(scope="module")
def runs(tiny_demo, tmp_path_factory):
    """Every registered method (and cv) trained under both protocols: ``{(method, budget): record}``."""
    root = tmp_path_factory.mktemp("budget")
    records = {}
    for budget in ("updates", "paper"):
        for method in ("cv", *LEARNED):
            records[method, budget] = run_method(_spec(method, root, budget), log=lambda line: None)
    return root, records


@pytest.mark.parametrize("budget", ["updates", "paper"])
@pytest.mark.parametrize("method", LEARNED)
def test_counted_updates_per_model(runs, method: str, budget: str) -> None:
    """What the trainer counted equals the protocol's rule for every model of every method."""
    _, records = runs
    training = records[method, budget].training
    column = 1 if budget == "updates" else 2
    assert training["protocol"] == budget and training["target_updates"] == 4 and training["steps_per_epoch"] == 2
    counted = {name: (model["deployed"], model["updates"]) for name, model in training["models"].items()}
    assert counted == {name: (row[0], row[column]) for name, row in TINY_TABLE[method].items()}
    for name, model in training["models"].items():
        assert set(model) >= {"deployed", "updates", "samples", "seconds", "val_seconds", "stages", "val_curve"}
        assert model["seconds"] > 0
        stages = model["stages"]
        assert sum(s["updates"] for s in stages) == model["updates"]
        assert all(s["updates"] == s["planned_updates"] for s in stages)
        # trained here, or (IT's full-length model, DTO's teacher) taken from the Ori record beside it
        assert all(not s["loaded"] or s["adopted_from"].endswith("/ori/" + records["ori", budget].config_hash
                                                                 + "-s0/record.json") for s in stages)
        assert model["samples"] == sum(s["samples"] for s in stages) == 4 * sum(s["batches"] for s in stages)
        if budget == "updates" and model["deployed"]:
            assert model["updates"] == training["target_updates"], f"{method}/{name} is not update-matched"


def test_lakd_counts_m_updates_per_batch(runs) -> None:
    _, records = runs
    paper = records["lakd", "paper"].training["models"]["backbone"]["stages"][0]
    assert (paper["updates"], paper["batches"], paper["updates_per_batch"]) == (12, 4, 3)  # 2 epochs x 2 x M
    matched = records["lakd", "updates"].training["models"]["backbone"]["stages"][0]
    assert (matched["updates"], matched["batches"]) == (4, 2)  # 3 copies, then the 1 update left
    assert records["lakd", "updates"].notes["optimizer_steps_per_batch"] == 3


def test_the_val_curve_is_in_the_record_per_epoch(runs) -> None:
    _, records = runs
    oaf = records["tapd", "paper"].training["models"]["oaf"]
    assert [(p["stage"], p["epoch"], p["updates"], p["model_updates"]) for p in oaf["val_curve"]] == [
        ("oaf_pretrain", 1, 2, 2), ("oaf_pretrain", 2, 4, 4), ("oaf_finetune", 1, 2, 6), ("oaf_finetune", 2, 4, 8)]
    assert all(p["obs_len"] == 50 and p["minFDE_6"] >= p["minADE_6"] > 0 for p in oaf["val_curve"])
    assert records["tapd", "paper"].training["models"]["tbm"]["val_curve"] == [], "the TBM does not forecast"
    it = records["it", "updates"].training["models"]
    assert {p["obs_len"] for p in it["len10"]["val_curve"]} == {10}, "IT's models are scored at their own length"
    # under the update budget TaPD's pre-training is one epoch of the data: one point per stage
    matched = records["tapd", "updates"].training["models"]["oaf"]["val_curve"]
    assert [(p["stage"], p["updates"]) for p in matched] == [("oaf_pretrain", 2), ("oaf_finetune", 2)]


def test_the_hash_differs_between_protocols_in_real_runs(runs) -> None:
    _, records = runs
    for method in LEARNED:
        assert records[method, "updates"].config_hash != records[method, "paper"].config_hash
    assert records["cv", "updates"].config_hash == records["cv", "paper"].config_hash  # trains nothing
    assert records["cv", "updates"].training == {}


def _logged_lrs(root: Path, record, stage: str) -> list[float]:
    store = ResultStore(root / "runs")
    path = store.run_dir(record.dataset, record.method, record.config_hash, record.seed) / "logs" / f"{stage}.csv"
    with path.open() as handle:
        return [float(row["lr"]) for row in csv.DictReader(handle)]


def test_each_stages_schedule_follows_its_own_updates(runs) -> None:
    """Warm-up over half of each stage's updates (1 of 2 epochs), then the cosine; LaKD's log shows each
    batch's first update (updates 0, 3 under paper)."""
    root, records = runs
    preset = RunConfig(method="ori", dataset="sim-av2", preset="smoke",
                       preset_overrides=TINY_PRESET).resolved_preset()
    for stage in ("oaf_pretrain", "oaf_finetune"):
        schedule = LRSchedule.for_stage(preset, 2)
        assert _logged_lrs(root, records["tapd", "updates"], stage) == pytest.approx([schedule.at(0), schedule.at(1)])
    schedule = LRSchedule.for_stage(preset, 12)
    assert _logged_lrs(root, records["lakd", "paper"], "main") == pytest.approx([schedule.at(u) for u in (0, 3, 6, 9)])


def test_the_val_curve_leaves_training_unchanged(runs) -> None:
    root, records = runs
    quiet = run_method(_spec("ori", root, "updates", val_curve=False), log=lambda line: None)
    assert quiet.metrics == records["ori", "updates"].metrics
    assert quiet.training["models"]["backbone"]["val_curve"] == []


class _Killed(Exception):
    pass


def test_a_resumed_multi_stage_run_counts_each_update_once(runs, monkeypatch) -> None:
    """TaPD stopped inside its fine-tuning (checkpoints every batch), resumed: the finished stages are loaded
    with the counts of the run that trained them, the stopped one continues, and the record equals the
    uninterrupted run's (updates, samples, batches, val curve)."""
    import lengthbench.engine.trainer as trainer_module

    root, records = runs
    spec = _spec("tapd", root / "killed", "paper", checkpoint_every_steps=1)
    append = trainer_module.StepLog.append

    def dies(self, stage, row):
        append(self, stage, row)
        if stage == "oaf_finetune" and row["step"] == 3:  # after 3 of its 4 batches (checkpointed at 2)
            raise _Killed

    monkeypatch.setattr(trainer_module.StepLog, "append", dies)
    with pytest.raises(_Killed):
        run_method(spec, log=lambda line: None)
    monkeypatch.undo()
    resumed = run_method(spec.replace(resume=True), log=lambda line: None)
    expected = records["tapd", "paper"]
    assert resumed.metrics == expected.metrics

    def counts(record):
        return {name: ([(s["stage"], s["updates"], s["batches"], s["samples"]) for s in model["stages"]],
                       model["val_curve"]) for name, model in record.training["models"].items()}

    assert counts(resumed) == counts(expected)
    loaded = {s["stage"]: s["loaded"] for m in resumed.training["models"].values() for s in m["stages"]}
    assert loaded == {"oaf_pretrain": True, "tbm": True, "oaf_finetune": False}


def test_a_killed_process_resumes_with_its_counts(tmp_path) -> None:
    """``kill -9`` in the middle of a run (see tests/test_resume.py), then ``--resume``: the record counts
    U updates exactly, and one val point per epoch."""
    argv, env = killed_ori_run(tmp_path)
    done = subprocess.run(argv + ["--resume"], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "resuming from" in done.stdout + done.stderr
    (record,) = ResultStore(tmp_path / "runs").find(method="ori")
    model = record.training["models"]["backbone"]
    assert (model["updates"], model["samples"], model["stages"][0]["batches"]) == (12, 48, 12)
    assert [(p["epoch"], p["updates"]) for p in model["val_curve"]] == [(1, 4), (2, 8), (3, 12)]


def test_a_partial_run_without_its_step_log_resumes_with_the_same_counts(tmp_path, capsys) -> None:
    """``runs --drop-partial-logs`` deletes a partial Ori run's step log (Ori resumes from its
    checkpoint alone); the rerun still counts U exactly and keeps one val point per epoch."""
    from lengthbench.cli import main

    argv, env = killed_ori_run(tmp_path)
    (run_dir,) = (tmp_path / "runs").glob("sim-av2/ori/*-s0")
    assert main(["runs", "--runs-dir", str(tmp_path / "runs"), "--drop-partial-logs"]) == 0
    assert "dropped the step logs of 1 partial run(s)" in capsys.readouterr().err
    assert not (run_dir / "logs").exists() and (run_dir / "checkpoints").is_dir()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    model = ResultStore(tmp_path / "runs").find(method="ori")[0].training["models"]["backbone"]
    assert (model["updates"], model["samples"], model["stages"][0]["batches"]) == (12, 48, 12)
    assert [(p["epoch"], p["updates"]) for p in model["val_curve"]] == [(1, 4), (2, 8), (3, 12)]
    assert METHODS.get("lakd").resumes_from_step_log and not METHODS.get("ori").resumes_from_step_log
    from lengthbench.run_folders import drop_partial_logs

    kept = [SimpleNamespace(state=state, method=method, path=tmp_path / method)
            for method, state in (("lakd", "partial"), ("ori", "running"), ("nosuch", "partial"))]
    folders = {status.method: status.path for status in kept}
    for folder in folders.values():
        (folder / "logs").mkdir(parents=True)
        (folder / "logs" / "main.csv").write_text("epoch,step\n")
    assert drop_partial_logs(kept) == [], "LaKD reads its log to resume; a running run and an unknown method stay"
    assert all((folder / "logs" / "main.csv").is_file() for folder in folders.values())


# ------------------------------------------------------------------------------ tables
def test_tables_keep_protocols_apart_and_say_the_updates(runs) -> None:
    from lengthbench.reporting.tables.compare import build_compare
    from lengthbench.reporting.tables.groups import group_records
    from lengthbench.reporting.tables.render import render

    root, records = runs  # the table `lengthbench compare` prints of exactly these records
    table = build_compare(group_records(records.values(), ResultStore(root / "runs")), select_default=False)
    sections = table.sections
    assert len(sections) == 2 and "budget updates" in sections[0] and "budget paper" in sections[1]
    for section in sections:  # each ranked on its own; cv (trains nothing) joins both
        methods = {row.method for row in table.rows_in(section)}
        assert {"cv", "ori", "lakd", "tapd"} <= methods
        assert len({s for row in table.rows_in(section) for s in row.setups}) == 1
    text = render(table, "md")
    assert "training: preset smoke, backbone_size=tiny" in text and "sim-av2 U=4" in text
    assert "DeMo_TaPD (tapd) 4 (oaf: oaf_pretrain 2 + oaf_finetune 2) + tbm 4" in text
    assert "DeMo_TaPD (tapd) 8 (oaf: oaf_pretrain 4 + oaf_finetune 4) + tbm 4" in text
    assert "DeMo_LaKD (lakd) 12 (3 per batch)" in text and "DeMo_DTO (dto) 4 + teacher 4" in text
    assert "ranked and tested only within their own section" in text
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    tapd = [row for row in rows if row["method"] == "tapd"]
    assert {row["training"].rsplit("budget ", 1)[-1] for row in tapd} == {"updates", "paper"}
    assert {row["updates"] for row in tapd} == {"4 (oaf: oaf_pretrain 2 + oaf_finetune 2) + tbm 4",
                                                "8 (oaf: oaf_pretrain 4 + oaf_finetune 4) + tbm 4"}


def test_a_section_mixing_setups_is_refused() -> None:
    from lengthbench.reporting.tables.budget import TrainingSetup
    from lengthbench.reporting.tables.model import Row, Table
    from lengthbench.reporting.tables.rows import check_setups

    table = Table("compare", "", ["Method"], [], [Row(["a"], [], setups=(TrainingSetup("updates", "quick"),)),
                                                  Row(["b"], [], setups=(TrainingSetup("paper", "quick"),))])
    with pytest.raises(UserError, match="mixes training setups"):
        check_setups(table)


def test_seed_notes_count_correctly() -> None:
    from types import SimpleNamespace

    from lengthbench.reporting.tables.rows import seed_note

    def groups(*counts):
        return [SimpleNamespace(records=[None] * n) for n in counts]

    assert seed_note(groups(3, 3)) == "mean ± std over 3 seeds per row (n_seeds in the CSV)"
    assert seed_note(groups(1)) == "one seed per row (no std)"
    assert "1 or 3 per row" in seed_note(groups(1, 3))


def test_compare_defaults_to_three_seeds() -> None:
    from lengthbench.cli.app import build_parser
    from lengthbench.cli.compare import compare_configs

    args = build_parser().parse_args(["compare", "--methods", "ori"])
    assert args.seeds is None  # resolved per dataset: 0,1,2 on built-in data, 0 on real data
    assert [c.seed for c in compare_configs(args)] == [0, 1, 2]


def test_the_bench_preset_gives_every_deployed_forecaster_32000_updates(tiny_backbones) -> None:
    """bench on the built-in 8,000-scene split: 250 steps per epoch x 128 epochs = U 32,000 (docs/benchmark.md)."""
    bench = PRESETS["bench"]
    train_scenes = dict(DATASETS.get("sim-av2").sizes)["train"]
    steps = train_scenes // bench.batch_size
    assert (bench.budget, bench.train_size, steps * bench.epochs) == ("updates", None, 32000)
    tapd = METHODS.get("tapd")(MethodContext(protocol=SIM, dataset="sim-av2", backbone_size="tiny"))
    split = {b.stage: b.updates for b in plan_budget(tapd.training_stages(), "updates", epochs=bench.epochs,
                                                      steps_per_epoch=steps).stages}
    assert split == {"oaf_pretrain": 16000, "tbm": 32000, "oaf_finetune": 16000}


def test_a_rows_cost_sums_every_model_of_a_run_and_averages_the_seeds(runs) -> None:
    """``cost_text``: training samples and time per seed, summed over a run's models (DTO: teacher +
    student; TaPD: OAF + TBM), mean over seeds; the footnote joins it after the updates."""
    from lengthbench.reporting.tables.budget import TrainingSetup, budget_note, cost_text

    _, records = runs
    for method in ("ori", "dto", "tapd"):
        models = records[method, "updates"].training["models"].values()
        assert cost_text([records[method, "updates"]]).startswith(f"{sum(m['samples'] for m in models):,} samples, ")
    dto, ori = records["dto", "updates"], records["ori", "updates"]
    assert sum(m["samples"] for m in dto.training["models"].values()) == \
        2 * ori.training["models"]["backbone"]["samples"], "DTO's teacher is counted"
    assert cost_text([ori, ori]).endswith("(mean of 2 seeds)") and "mean of" not in cost_text([ori])
    assert cost_text([SimpleNamespace(training={})]) == ""
    note = budget_note(TrainingSetup(budget="updates", preset="smoke"), [("DeMo_Ori", ["4"], "16 samples, 3 s"),
                                                                       ("CV", [], "")], [ori])
    assert note.endswith("Updates counted per row: DeMo_Ori 4. Training samples and time per seed, all models of a "
                         "row (wall clock of the machines that trained it): DeMo_Ori 16 samples, 3 s")


def test_a_row_says_which_model_was_taken_from_oris_record() -> None:
    from lengthbench.reporting.tables.budget import updates_text

    models = {"len10": {"deployed": True, "updates": 310, "stages": [{"stage": "len10", "updates": 310}]},
              "len50": {"deployed": True, "updates": 310,
                        "stages": [{"stage": "len50", "updates": 310, "adopted_from": "runs/ori/x-s0/record.json"}]}}
    text = updates_text(SimpleNamespace(training={"models": models}, notes={}))
    assert text == "2 × 310 (len10, len50) (len50 taken from an Ori record, its updates counted there too)"


def test_a_dto_row_says_its_student_starts_from_the_teacher() -> None:
    from types import SimpleNamespace

    from lengthbench.reporting.tables.budget import updates_text

    models = {"teacher": {"deployed": False, "updates": 310, "stages": [{"stage": "teacher", "updates": 310}]},
              "student": {"deployed": True, "updates": 310, "stages": [{"stage": "student", "updates": 310}]}}
    record = SimpleNamespace(training={"models": models}, notes={"student_init": "from the teacher"})
    assert updates_text(record).endswith("(the student starts from the teacher's weights, so it deploys the "
                                         "teacher's updates too)")
    assert "starts from" not in updates_text(SimpleNamespace(training={"models": models},
                                                             notes={"student_init": "fresh"}))


def test_a_preset_takes_its_dataset_settings_and_they_are_the_same_config_as_the_set_option() -> None:
    """bench trains sim-av1 for 256 epochs (its own doubling check failed at 128): the preset on
    that dataset is the config that ``--set preset.epochs=256`` gave, so those runs are its records."""
    from lengthbench.core.config import RunConfig
    from lengthbench.core.presets import get_preset
    from lengthbench.engine.records import config_hash
    from lengthbench.engine.runner import build_method

    assert get_preset("bench", "sim-av1").epochs == 256 and get_preset("bench", "sim-av2").epochs == 128
    assert get_preset("bench").epochs == 128 and get_preset("quick", "sim-av1") == PRESETS["quick"]
    default = build_method(RunConfig.parse("ori", "sim-av1", preset="bench"))[3]
    explicit = build_method(RunConfig.parse("ori", "sim-av1", preset="bench", set_options=["preset.epochs=256"]))[3]
    assert config_hash(default) == config_hash(explicit)
    half = RunConfig.parse("ori", "sim-av1", preset="bench", set_options=["preset.epochs=128"])
    assert half.resolved_preset().epochs == 128


def test_a_records_setup_is_read_against_its_datasets_preset() -> None:
    """The tables' setup label: a sim-av1 bench run at 256 epochs is the preset itself; one at 128
    (the budget that failed its doubling check) is the preset with an override."""
    from lengthbench.core.presets import get_preset
    from lengthbench.engine.records import RunRecord
    from lengthbench.reporting.tables.budget import record_setup

    def setup(epochs: int, dataset: str = "sim-av1") -> str:
        preset = {**get_preset("bench", dataset).to_dict(), "epochs": epochs}
        record = RunRecord(method="ori", dataset=dataset, protocol={}, config={"preset": preset}, seed=0)
        return record_setup(record).label

    assert setup(256) == "preset bench, budget updates"
    assert setup(128) == "preset bench, epochs=128, budget updates"
    assert setup(128, "sim-av2") == "preset bench, budget updates"
