"""TaPD end to end: the three stages through the real Trainer and evaluator (fast, tiny protocol),
``--resume`` loading finished stages, and ``lengthbench run`` on ``sim-av2`` (slow)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from fake_samples import FakeSamples
from test_tapd import TINY, tiny_method

from lengthbench.core.presets import PRESETS
from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer

# Two epochs of one batch: U = 2 OAF updates under the update budget, one per OAF stage.
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4", "eval_batch_size": "4", "epochs": "2"})
SHAPE = dict(agents=4, lanes=6, t_obs=TINY.t_obs, t_fut=TINY.t_fut)


def _fit(name: str, run_dir: Path, resume: bool = False, **options):
    method = tiny_method(name, **options)
    trainer = EpochTrainer(PRESET, run_dir, torch.device("cpu"), seed=0, resume=resume, protocol_name="av2",
                      identity={"method": name}, log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(4, seed=1, **SHAPE), val=None), trainer)
    return method, trainer


@pytest.mark.parametrize("name, stages", [("tapd", ["oaf_pretrain", "tbm", "oaf_finetune"]),
                                          ("tapd-oaf", ["oaf_pretrain"]), ("tapd-ps", ["oaf_pretrain"])])
def test_fit_evaluate_and_resume(tmp_path, name, stages) -> None:
    method, _ = _fit(name, tmp_path)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == sorted(stages)
    result = evaluate(method, FakeSamples(4, seed=2, **SHAPE), TINY, TINY.lengths, batch_size=4)
    assert sorted(result.metrics) == list(TINY.lengths)
    assert all(torch.isfinite(torch.tensor(v["minFDE_6"])) for v in result.metrics.values())
    if name == "tapd":
        assert sorted(result.backfill) == [n for n in TINY.lengths if n < TINY.t_obs]
        assert {"minADE_1", "minADE_6", "minFDE_1", "minFDE_6"} <= set(result.backfill[2])
    else:
        assert result.backfill == {}
    if name == "tapd":  # --resume: every finished stage is loaded, nothing is retrained
        logs = {p.name: p.read_text() for p in (tmp_path / "logs").iterdir()}
        again, _ = _fit(name, tmp_path, resume=True)
        for part, module in method.modules().items():
            for a, b in zip(module.state_dict().values(), again.modules()[part].state_dict().values(), strict=True):
                assert torch.equal(a, b)
        assert {p.name: p.read_text() for p in (tmp_path / "logs").iterdir()} == logs


def _logged_lr(run_dir: Path, stage: str) -> list[float]:
    import csv

    with open(run_dir / "logs" / f"{stage}.csv", newline="") as f:
        return [float(row["lr"]) for row in csv.DictReader(f)]


def test_finetune_lr_scale_scales_stage_3_s_schedule_only(tmp_path, monkeypatch) -> None:
    """``finetune_lr_scale`` multiplies the fine-tuning stage's learning rate, update by update, in
    the step log and in the rate the optimiser steps with; the pre-training and TBM stages keep the
    preset's. 1 (the default) is left out of the config hash."""
    stepped: list[float] = []
    adamw_step = torch.optim.AdamW.step

    def recording_step(self, *args, **kwargs):
        stepped.append(float(self.param_groups[0]["lr"]))
        return adamw_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", recording_step)
    rates = {}
    for name, options in (("base", {}), ("scaled", {"finetune_lr_scale": 0.25})):
        stepped.clear()
        _fit("tapd", tmp_path / name, **options)
        rates[name] = list(stepped)
    for stage in ("oaf_pretrain", "tbm"):
        assert _logged_lr(tmp_path / "scaled", stage) == _logged_lr(tmp_path / "base", stage)
    base, scaled = _logged_lr(tmp_path / "base", "oaf_finetune"), _logged_lr(tmp_path / "scaled", "oaf_finetune")
    assert base and scaled == pytest.approx([0.25 * v for v in base])
    tail = len(base)  # stage 3's updates are the last ones the optimiser took
    assert rates["base"][-tail:] == pytest.approx(base) and rates["scaled"][-tail:] == pytest.approx(scaled)
    assert rates["scaled"][:-tail] == rates["base"][:-tail]
    from lengthbench.core.config import RunConfig
    from lengthbench.core.errors import UserError
    from lengthbench.engine.runner import build_method

    def options(*set_options):
        spec = RunConfig.parse(method="tapd", dataset="sim-av2", preset="smoke", set_options=list(set_options))
        return build_method(spec)[3]["options"]

    assert "finetune_lr_scale" not in options() and "finetune_lr_scale" not in options("finetune_lr_scale=1")
    assert options("finetune_lr_scale=0.1")["finetune_lr_scale"] == 0.1
    with pytest.raises(UserError, match="finetune_lr_scale=0"):
        tiny_method("tapd", finetune_lr_scale=0)


def _sim_ready() -> bool:
    try:
        return importlib.util.find_spec("lengthbench.data.sim.generate") is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _sim_ready(),
                    reason="the sim-av2 generator (lengthbench.data.sim.generate) is not available yet")
@pytest.mark.parametrize("name", ["tapd", "tapd-oaf", "tapd-ps"])
def test_cli_smoke_run_writes_a_record(tmp_path, name) -> None:
    from lengthbench.cli import main

    argv = ["run", "--method", name, "--dataset", "sim-av2", "--preset", "smoke",
            "--runs-dir", str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache")]
    assert main(argv) == 0
    (path,) = (tmp_path / "runs").glob(f"sim-av2/{name}/*/record.json")
    record = json.loads(path.read_text())
    assert sorted(int(k) for k in record["metrics"]) == [10, 20, 30, 40, 50]
    assert all("minFDE_6" in v for v in record["metrics"].values())
    if name == "tapd":
        assert sorted(int(k) for k in record["backfill_metrics"]) == [10, 20, 30, 40]
    else:
        assert not record["backfill_metrics"]
    assert record["notes"]["trained_lengths"] == [10, 20, 30, 40, 50]
