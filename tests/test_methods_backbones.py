"""Every learned method on every backbone, end to end: build, fit (smoke preset, tiny sizes, fake
data), evaluate at two observation lengths. No method holds backbone-specific code, so the same
method must train and predict on ``demo`` and on ``hivt``."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from fake_samples import FakeSamples
from lengthbench.backbones import CONFIGS as DEMO_CONFIGS
from lengthbench.backbones import HIVT_CONFIGS, DeMo, DeMoConfig, HiVT, HiVTConfig
from lengthbench.engine.evaluate import evaluate
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.core.registry import BACKBONES, METHODS
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import Trainer

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
SHAPE = dict(agents=4, lanes=6, t_obs=TINY.t_obs, t_fut=TINY.t_fut)
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4", "eval_batch_size": "4"})
DEMO_TINY = DeMoConfig(hidden=16, num_heads=2, agent_blocks=1, scene_blocks=1, state_cross=1, state_mamba=1,
                       mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1, hybrid_mode_self=1, hybrid_mamba=1,
                       d_state=4, embed_hidden=8, lane_hidden=(16, 16), head_hidden=16, dense_hidden=8)
HIVT_TINY = HiVTConfig(hidden=16, num_heads=2, num_temporal_layers=1, num_global_layers=1)
BACKBONE_CLASSES = {"demo": DeMo, "hivt": HiVT}
LEARNED = ("ori", "it", "dto", "fln", "lakd", "clls", "tapd", "tapd-oaf", "tapd-ps")


@pytest.fixture(autouse=True)
def tiny_sizes(monkeypatch):
    monkeypatch.setitem(DEMO_CONFIGS, "tiny", DEMO_TINY)
    monkeypatch.setitem(HIVT_CONFIGS, "tiny", HIVT_TINY)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_every_learned_method_and_backbone_is_covered() -> None:
    learned = {name for name in METHODS.names() if METHODS.get(name).needs_training}
    assert learned == set(LEARNED), "a new learned method: add it to LEARNED"
    assert set(BACKBONES.names()) == set(BACKBONE_CLASSES)


def _backbones_in(modules: dict[str, nn.Module]) -> set[type]:
    return {type(m) for module in modules.values() for m in module.modules() if isinstance(m, (DeMo, HiVT))}


@pytest.mark.parametrize("backbone", sorted(BACKBONE_CLASSES))
@pytest.mark.parametrize("name", LEARNED)
def test_method_fits_and_predicts_on_backbone(name: str, backbone: str, tmp_path) -> None:
    torch.manual_seed(0)
    context = MethodContext(protocol=TINY, dataset="sim-av2", backbone=backbone, backbone_size="tiny")
    method = METHODS.get(name)(context)
    assert _backbones_in(method.modules()) == {BACKBONE_CLASSES[backbone]}
    trainer = Trainer(PRESET, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2",
                      identity={"method": name, "backbone": backbone}, log=lambda s: None)
    method.fit(TrainData(train=FakeSamples(4, seed=1, **SHAPE), val=None), trainer)
    assert any((tmp_path / "checkpoints").iterdir())
    result = evaluate(method, FakeSamples(4, seed=2, **SHAPE), TINY, (2, 8), batch_size=4)
    assert sorted(result.metrics) == [2, 8]
    for metrics in result.metrics.values():
        assert all(torch.isfinite(torch.tensor(float(v))) for v in metrics.values())
    assert method.record_notes() is not None


def test_dto_distils_hivt_interaction_attention() -> None:
    """DTO's decoder-attention term on HiVT (its interaction attention maps): zero for a student equal
    to the teacher at the full length, positive and finite for a shorter copy."""
    from helpers_batch import random_batch

    torch.manual_seed(0)
    method = METHODS.get("dto")(MethodContext(protocol=TINY, dataset="sim-av2", backbone="hivt", backbone_size="tiny"))
    method.lengths = (TINY.t_obs,)
    method.student.load_state_dict(method.teacher.state_dict())
    method.teacher.eval()
    method.student.eval()
    batch = random_batch(2, agents=5, lanes=4, t_hist=TINY.t_obs, t_fut=TINY.t_fut, seed=0)
    with torch.no_grad():
        losses = method.distillation_losses(batch)
    for key in ("enc_mse", "dec_traj", "dec_prob_kl", "dec_attn_kl"):
        assert float(losses[key]) == pytest.approx(0.0, abs=1e-5), key
    method.lengths = (2, 8)
    with torch.no_grad():
        losses = method.distillation_losses(batch)
    assert float(losses["enc_mse"]) > 0 and float(losses["dec_attn_kl"]) > 0
    assert all(torch.isfinite(v) for v in losses.values())


SMOKE_SMALLER = ["--set", "preset.train_size=8", "--set", "preset.batch_size=4", "--set", "preset.val_size=4",
                 "--set", "preset.eval_batch_size=4"]


def test_plugplay_table_from_hivt_and_demo_runs(tmp_path, capsys) -> None:
    """Real ``lengthbench run`` records on both backbones → the plug-and-play table: HiVT rows in the
    upper section, DeMo rows in the lower one, the AV1 lengths as columns; other tables keep to DeMo."""
    import csv
    import io

    from lengthbench.cli import main

    dirs = ["--runs-dir", str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache")]
    for backbone in ("hivt", "demo"):
        assert main(["run", "--method", "ori", "--backbone", backbone, "--dataset", "sim-av1", "--preset", "smoke",
                     *dirs, *SMOKE_SMALLER]) == 0
    capsys.readouterr()
    assert main(["tables", "--kind", "plugplay", "--format", "csv", "--runs-dir", str(tmp_path / "runs")]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    cells = {(r["section"], r["row"], r["setting"], int(r["obs_len"]), r["metric"]) for r in rows}
    for section, label, setting in (("HiVT", "HiVT_Ori", "hivt"), ("DeMo", "DeMo_Ori", "demo")):
        for length in (5, 10, 15, 20):
            for metric in ("minADE_6", "minFDE_6"):
                assert (section, label, setting, length, metric) in cells
    assert all(float(r["mean"]) == float(r["mean"]) for r in rows)  # no NaN
    assert main(["tables", "--kind", "compare", "--format", "csv", "--runs-dir", str(tmp_path / "runs")]) == 0
    assert "HiVT" not in capsys.readouterr().out
