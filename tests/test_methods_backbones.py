"""Every learned method on every backbone, end to end: build, fit (smoke preset, tiny sizes, fake
data), evaluate at two observation lengths. No method holds backbone-specific code, so the same
method must train and predict on ``demo`` and on ``hivt``."""

from __future__ import annotations

import pytest
import torch
from fake_samples import FakeSamples
from torch import nn

from lengthbench.backbones import DeMo, HiVT
from lengthbench.core.method import MethodContext
from lengthbench.core.presets import PRESETS
from lengthbench.core.protocol import TruncationProtocol
from lengthbench.core.registry import BACKBONES, METHODS
from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.runner import TrainData
from lengthbench.engine.trainer import EpochTrainer
from lengthbench.engine.trainer_protocol import Trainer

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))
SHAPE = dict(agents=4, lanes=6, t_obs=TINY.t_obs, t_fut=TINY.t_fut)
# Two epochs of one batch: U = 2 updates, one for each of TaPD's two OAF stages.
PRESET = PRESETS["smoke"].with_overrides({"batch_size": "4", "eval_batch_size": "4", "epochs": "2"})
BACKBONE_CLASSES = {"demo": DeMo, "hivt": HiVT}
LEARNED = ("ori", "it", "dto", "fln", "lakd", "clls", "tapd", "tapd-oaf", "tapd-ps")


@pytest.fixture(autouse=True)
def tiny_sizes(tiny_backbones):
    """Every test here builds the ``tiny`` backbones on one thread (``conftest.tiny_backbones``)."""


def test_every_learned_method_and_backbone_is_covered() -> None:
    learned = {name for name in METHODS.names() if METHODS.get(name).needs_training}
    assert learned == set(LEARNED), "a new learned method: add it to LEARNED"
    assert set(BACKBONES.names()) == set(BACKBONE_CLASSES)


class ProtocolOnly:
    """A trainer with nothing but the ``Trainer`` protocol: a method that reads anything else fails."""

    def __init__(self, trainer: EpochTrainer) -> None:
        self._trainer = trainer

    @property
    def default_epochs(self) -> int:
        return self._trainer.default_epochs

    def plan(self, stages, data):
        return self._trainer.plan(stages, data)

    def fit(self, task, data, stage="main", epochs=None) -> None:
        self._trainer.fit(task, data, stage=stage, epochs=epochs)

    def log(self, message: str) -> None:
        self._trainer.log(message)

    def log_rows(self, stage: str) -> list:
        return self._trainer.log_rows(stage)

    def adopt(self, stage: str, counts, source: str) -> None:
        self._trainer.adopt(stage, counts, source)


def _backbones_in(modules: dict[str, nn.Module]) -> set[type]:
    return {type(m) for module in modules.values() for m in module.modules() if isinstance(m, (DeMo, HiVT))}


@pytest.mark.parametrize("backbone", sorted(BACKBONE_CLASSES))
@pytest.mark.parametrize("name", LEARNED)
def test_method_fits_and_predicts_on_backbone(name: str, backbone: str, tmp_path) -> None:
    torch.manual_seed(0)
    context = MethodContext(protocol=TINY, dataset="sim-av2", backbone=backbone, backbone_size="tiny")
    method = METHODS.get(name)(context)
    assert _backbones_in(method.modules()) == {BACKBONE_CLASSES[backbone]}
    trainer = EpochTrainer(PRESET, tmp_path, torch.device("cpu"), seed=0, protocol_name="av2",
                           identity={"method": name, "backbone": backbone}, log=lambda s: None)
    seam = ProtocolOnly(trainer)
    assert isinstance(seam, Trainer)
    method.fit(TrainData(train=FakeSamples(4, seed=1, **SHAPE), val=None), seam)  # the protocol is all it gets
    assert any((tmp_path / "checkpoints").iterdir())
    result = evaluate(method, FakeSamples(4, seed=2, **SHAPE), TINY, (2, 8), batch_size=4)
    assert sorted(result.metrics) == [2, 8]
    for metrics in result.metrics.values():
        assert all(torch.isfinite(torch.tensor(float(v))) for v in metrics.values())
    assert method.record_notes() is not None


@pytest.mark.parametrize("backbone", sorted(BACKBONE_CLASSES))
def test_norm_len_routes_the_length_norms_and_nothing_else(backbone: str) -> None:
    """``encode(..., norm_len=n)`` equals the model whose norms for the observed length are those of n
    (TaPD normalises a completed full history with the observed length's norms)."""
    from helpers_batch import random_batch

    torch.manual_seed(0)
    model = BACKBONES.get(backbone)("tiny", t_fut=TINY.t_fut, norm_lengths=(2, 4, 8)).eval()
    specific = [m for m in model.modules() if getattr(m, "is_length_specific", False)]
    assert specific
    with torch.no_grad():
        for norm in specific:  # make the lengths' norms differ
            norm.weight.uniform_(0.5, 1.5)
    batch = random_batch(batch_size=2, agents=4, lanes=3, points=6, t_hist=8, t_fut=6, seed=5)
    with torch.no_grad():
        routed = model.decode(model.encode(batch, 8, norm_len=2)).traj
        assert not torch.allclose(routed, model(batch, 8).traj)
        for norm in specific:  # length 2's norms in length 8's slot
            norm.weight[2] = norm.weight[0]
            if norm.bias is not None:
                norm.bias[2] = norm.bias[0]
        assert torch.equal(routed, model(batch, 8).traj)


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


def test_fln_on_hivt_gives_each_length_its_own_positional_table_and_no_stand_in_embedding() -> None:
    """FLN's independent positional encoding where the backbone has one (HiVT's temporal table): one
    table per training length, routed like the norms; only the serving length's table acts; no
    post-encoder embedding. On DeMo (no positional encoding) the embedding stand-in stays."""
    from helpers_batch import random_batch

    torch.manual_seed(0)
    method = METHODS.get("fln")(MethodContext(protocol=TINY, dataset="sim-av2", backbone="hivt", backbone_size="tiny"))
    table = method.net.backbone.local_encoder.temporal_encoder.pos_embed
    assert method.net.embedding is None and table.shape[0] == len(method.lengths) == 4 and table.dim() == 3
    assert method.net.backbone.config.length_positions
    method.train_mode(False)
    batch = random_batch(2, agents=5, lanes=4, t_hist=TINY.t_obs, t_fut=TINY.t_fut, seed=0)
    with torch.no_grad():
        base = method.predict(batch, 3).traj  # served by length 4 = table 1
        for row, acts in ((0, False), (1, True), (2, False), (3, False)):
            saved = table[row].clone()
            table[row] += 0.5
            assert (not torch.allclose(method.predict(batch, 3).traj, base)) == acts, row
            table[row] = saved
    demo = METHODS.get("fln")(MethodContext(protocol=TINY, dataset="sim-av2", backbone="demo", backbone_size="tiny"))
    assert demo.net.embedding is not None
    ori = METHODS.get("ori")(MethodContext(protocol=TINY, dataset="sim-av2", backbone="hivt", backbone_size="tiny"))
    assert ori.modules()["backbone"].local_encoder.temporal_encoder.pos_embed.dim() == 2  # HiVT's own: shared
