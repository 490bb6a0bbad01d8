"""Efficiency probes: FLOP rules on known layers, the uncounted-op guard, parameters on the
inference path, the record's schema and the ``efficiency`` table. No timing is asserted.

Methods use a tiny protocol (8 history steps, 6 future) and the ``small`` DeMo; one CLI test runs
the real command on one built-in scene.
"""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from helpers_batch import random_batch
from torch import nn

from lengthbench.backbones.layers.lane_encoder import LaneEncoder
from lengthbench.cli import main
from lengthbench.core.errors import UserError
from lengthbench.core.method import MethodContext
from lengthbench.core.protocol import TruncationProtocol, truncate_batch
from lengthbench.core.registry import METHODS
from lengthbench.engine.records import ResultStore
from lengthbench.reporting.efficiency import (
    RECORD_SCHEMA,
    SCENES_VERSION,
    SceneSet,
    count_flops,
    count_parameters,
    measure_latency,
    parameter_usage,
    probe_methods,
    ratio_lines,
    summarise,
    write_record,
)
from lengthbench.reporting.tables.efficiency import load_efficiency
from lengthbench.reporting.tables.kinds import build_tables
from lengthbench.reporting.tables.render import render

TINY = TruncationProtocol(name="av2", hz=10, step=2, t_obs=8, t_fut=6, lengths=(2, 4, 6, 8))


def tiny_method(name: str):
    torch.manual_seed(0)
    context = MethodContext(protocol=TINY, dataset="fake", backbone="demo", backbone_size="small")
    method = METHODS.get(name)(context)
    method.train_mode(False)
    return method


def tiny_scenes(count: int = 1) -> SceneSet:
    batches = [random_batch(1, agents=5, lanes=4, points=20, t_hist=TINY.t_obs, t_fut=TINY.t_fut, seed=i)
               for i in range(count)]
    info = {"version": SCENES_VERSION, "dataset": "fake", "split": "val", "count": count,
            "scenario_ids": [f"fake-{i}" for i in range(count)], "agents": [4] * count, "lanes": [4] * count}
    return SceneSet(batches=batches, info=info)


@pytest.fixture(scope="module")
def methods():
    return {name: tiny_method(name) for name in ("it", "tapd")}


@pytest.fixture(scope="module")
def flops(methods):
    batch = tiny_scenes().batches[0]
    out = {}
    for name, method in methods.items():
        for length in TINY.lengths:
            module = method.inference_module(length).eval()
            truncated = truncate_batch(batch, length, TINY)
            out[name, length] = count_flops(lambda module=module, truncated=truncated: module(truncated))
    return out


# ---------------------------------------------------------------- FLOP rules
def test_linear_relu_flops_are_exact() -> None:
    model = nn.Sequential(nn.Linear(4, 3), nn.ReLU())
    x = torch.randn(5, 4)
    count = count_flops(lambda: model(x))
    assert count.matmul == 2 * 5 * 4 * 3  # a multiply-add is 2 FLOPs
    assert count.elementwise == 5 * 3  # ReLU, one per output element (the bias add is fused into addmm)
    assert count.total == count.matmul + count.elementwise and count.uncounted_share == 0.0


def test_cpu_fused_attention_is_counted() -> None:
    q, k, v = (torch.randn(1, 2, 8, 4) for _ in range(3))
    count = count_flops(lambda: F.scaled_dot_product_attention(q, k, v))
    assert count.matmul == 2 * (2 * 2 * 8 * 4 * 8)  # QKᵀ and AV, [B·H, S, D] × [B·H, D, S]


def test_multihead_attention_fast_path_is_counted() -> None:
    embed, seq = 8, 5
    mha = nn.MultiheadAttention(embed, 2, batch_first=True).eval()
    x = torch.randn(1, seq, embed)
    count = count_flops(lambda: mha(x, x, x, need_weights=False))
    projections = 2 * seq * embed * 3 * embed + 2 * seq * embed * embed
    attention = 2 * (2 * seq * seq * embed)
    assert count.matmul == projections + attention
    assert torch.backends.mha.get_fastpath_enabled()  # restored after counting


def test_material_uncounted_work_fails_loudly() -> None:
    x = torch.randn(64, 64)
    with pytest.raises(UserError, match="FLOP count incomplete.*_fft_r2c"):
        count_flops(lambda: torch.fft.rfft(x))


def test_uncounted_matrix_product_fails_even_when_small() -> None:
    a = torch.randn(64, 64)
    b = torch.randn(64)
    with pytest.raises(UserError, match="look like matrix products.*mv"):
        count_flops(lambda: (a @ a).sum() + torch.mv(a, b).sum(), limit=1.0)


def test_demo_flops_are_fully_counted(flops) -> None:
    for count in flops.values():
        assert count.uncounted_share == 0.0
        assert count.elementwise > 0 and count.matmul > count.elementwise  # the scan's element-wise work is in


def test_tapd_flops_change_with_length_and_its_barely(flops) -> None:
    it = [flops["it", n].total for n in TINY.lengths]
    tapd = [flops["tapd", n].total for n in TINY.lengths]
    # TaPD runs TBM + OAF below t_obs and the OAF alone at t_obs; IT runs one backbone at every length,
    # whose cost only grows with the agent scan.
    assert tapd[0] > 1.2 * tapd[-1]
    assert max(it) / min(it) < 1.15
    assert max(tapd) / min(tapd) > max(it) / min(it)
    assert all(t > i for t, i in zip(tapd[:-1], it[:-1]))
    assert tapd[-1] == pytest.approx(it[-1], rel=0.02)  # OAF alone ≈ the same backbone


# ---------------------------------------------------------------- parameters on the path
def test_tapd_params_on_path_are_oaf_plus_tbm_below_t_obs(methods) -> None:
    tapd = methods["tapd"]
    batch = truncate_batch(tiny_scenes().batches[0], 2, TINY)
    usage = parameter_usage(tapd, 2, batch)
    assert usage.on_path == count_parameters(tapd.oaf) + count_parameters(tapd.tbm)
    assert usage.on_path_by_module == {"oaf": count_parameters(tapd.oaf), "tbm": count_parameters(tapd.tbm)}
    assert usage.not_on_path == {}
    # DeMo's loss-only heads and the norm rows of the other lengths are listed apart
    assert usage.training_only["length-specific norms of other lengths"] > 0
    assert any("dense_predictor" in k for k in usage.training_only)
    assert usage.effective == usage.on_path - sum(usage.training_only.values())
    full = parameter_usage(tapd, 8, truncate_batch(tiny_scenes().batches[0], 8, TINY))
    assert full.on_path == count_parameters(tapd.oaf) and full.not_on_path == {"tbm": count_parameters(tapd.tbm)}


def test_it_params_on_path_are_one_model(methods) -> None:
    it = methods["it"]
    usage = parameter_usage(it, 4, truncate_batch(tiny_scenes().batches[0], 4, TINY))
    single = count_parameters(it.backbones["4"])
    assert usage.on_path == single and usage.on_path_by_module == {"len4": single}
    assert usage.not_on_path == {f"len{n}": single for n in (2, 6, 8)}
    assert 0 < usage.effective < usage.on_path


def test_parameter_usage_leaves_gradients_alone(methods) -> None:
    tapd = methods["tapd"]
    parameter_usage(tapd, 2, truncate_batch(tiny_scenes().batches[0], 2, TINY))
    assert all(p.grad is None for p in tapd.oaf.parameters())


# ---------------------------------------------------------------- latency, record, table
def test_measure_latency_returns_median_and_p90() -> None:
    model = nn.Linear(3, 3)
    median, p90 = measure_latency(lambda batch: model(batch), torch.randn(2, 3), repeats=5, device=torch.device("cpu"),
                                  warmup=1)
    assert 0 < median <= p90


def test_record_schema_and_table(methods, tmp_path) -> None:
    scenes = tiny_scenes(2)
    rows = probe_methods([(methods["it"], False), (methods["tapd"], False)], scenes, (2, 8), repeats=2,
                         device=torch.device("cpu"), warmup=1)
    assert [(r.method, r.obs_len) for r in rows] == [("it", 2), ("it", 8), ("tapd", 2), ("tapd", 8)]
    # counted and timed on the dense lane pass, what a GPU runs (not the CPU-only blank-lane packing)
    encoders = [m for method in ("it", "tapd") for root in methods[method].modules().values()
                for m in root.modules() if isinstance(m, LaneEncoder)]
    assert encoders and all(m.pack_blank is False for m in encoders)
    path = tmp_path / "runs" / "fake" / "efficiency" / "demo-small-cpu-b1.json"
    write_record(path, rows, scenes, {"batch_size": 1}, torch.device("cpu"))
    record = json.loads(path.read_text())
    assert record["schema"] == RECORD_SCHEMA and record["scenes"]["version"] == SCENES_VERSION
    assert record["scenes"]["agents"] == [4, 4] and record["scenes"]["lanes"] == [4, 4]
    env = record["environment"]
    assert env["device"] == "cpu" and env["threads"] == torch.get_num_threads()
    assert env["torch_version"] == torch.__version__
    row = record["rows"][2]
    for key in ("params", "params_effective", "params_on_path", "params_not_on_path", "params_training_only", "flops",
                "matmul_flops", "elementwise_flops", "flops_uncounted_share", "latency_ms_median", "latency_ms_p90",
                "device", "dtype", "threads", "torch_version", "batch_size", "trained"):
        assert key in row, key
    assert row["timed_runs"] == 2 * 2 and row["dtype"] == "float32" and row["trained"] is False
    assert row["latency_ms_median"] <= row["latency_ms_p90"]
    assert len(row["flops_per_scene"]) == 2

    loaded = {(r.method, r.obs_len): r for r in load_efficiency(tmp_path / "runs", "fake")}
    assert loaded["tapd", 2].params == row["params"] and loaded["tapd", 2].flops == pytest.approx(row["flops"])
    table = build_tables(ResultStore(tmp_path / "runs"), ["efficiency"], ["fake"])[0]
    text = render(table, "md")
    assert "2Ts" in text and "8Ts" in text and "TaPD" in text and "Params (M)" in text


def test_newest_record_wins(tmp_path) -> None:
    folder = tmp_path / "fake" / "efficiency"
    folder.mkdir(parents=True)
    row = {"method": "it", "obs_len": 2, "params": 1, "flops": 1.0, "latency_ms_median": 1.0, "device": "cpu"}
    (folder / "b.json").write_text(json.dumps({"created": "2026-01-01T00:00:00+00:00", "rows": [row]}))
    (folder / "a.json").write_text(json.dumps({"created": "2026-02-01T00:00:00+00:00",
                                               "rows": [{**row, "params": 2}]}))
    (folder / "z.json").write_text(json.dumps([{**row, "params": 3}]))  # bare list: no time, read first
    assert [r.params for r in load_efficiency(tmp_path, "fake")] == [2]


def test_efficiency_command_on_a_builtin_scene(tmp_path, capsys) -> None:
    runs = tmp_path / "runs"
    argv = ["efficiency", "--methods", "it,tapd", "--lengths", "10,50", "--dataset", "sim-av2", "--preset", "smoke",
            "--scenes", "1", "--repeats", "1", "--warmup", "0", "--runs-dir", str(runs),
            "--cache-dir", str(tmp_path / "cache")]
    assert main(argv) == 0
    captured = capsys.readouterr()
    out = captured.out  # the report; what happens while it runs goes to stderr
    assert "tapd/it at 10" in out and "wrote" not in out and "wrote" in captured.err
    assert "M params" in captured.err and "M params" not in out  # each case counted: progress
    assert "untrained weights for it, tapd" in out  # said in the header, not only in a column
    record = json.loads((runs / "sim-av2" / "efficiency" / "demo-small-cpu-b1.json").read_text())
    assert record["scenes"]["identity"]["kind"] == "sim" and len(record["scenes"]["agents"]) == 1
    assert main(["tables", "--kind", "efficiency", "--runs-dir", str(runs)]) == 0
    table = capsys.readouterr().out
    assert "10Ts" in table and "(untrained weights)" in table


@pytest.mark.parametrize("argv, message", [
    (["--scenes", "1", "--batch-size", "2"], "fewer than --batch-size"),
    (["--repeats", "0"], "--repeats"),
    (["--lengths", "99"], "99"),
], ids=["batch-larger-than-scenes", "no-repeats", "impossible-length"])
def test_efficiency_user_errors(argv, message, tmp_path, capsys) -> None:
    base = ["efficiency", "--methods", "it", "--preset", "smoke", "--runs-dir", str(tmp_path / "runs"),
            "--cache-dir", str(tmp_path / "cache")]
    assert main(base + argv) == 2
    assert message in capsys.readouterr().err


def test_a_trained_run_record_is_used(tmp_path) -> None:
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.records import RunRecord, config_hash, file_sha256
    from lengthbench.engine.runner import build_method
    from lengthbench.engine.trainer import CHECKPOINT_VERSION, atomic_torch_save

    runs = ResultStore(tmp_path / "runs")
    method, _, _, config = build_method(RunConfig.parse(method="ori", dataset="sim-av2", preset="smoke"))
    hash_ = config_hash(config)
    checkpoint = runs.run_dir("sim-av2", "ori", hash_, 0) / "final.pt"
    atomic_torch_save({"checkpoint_version": CHECKPOINT_VERSION, "method": "ori", "config_hash": hash_, "seed": 0,
                       "modules": method.state_dict()}, checkpoint)
    runs.save(RunRecord(method="ori", dataset="sim-av2", protocol={"name": "av2"}, config=config, seed=0,
                        checkpoint=checkpoint.name, checkpoint_sha256=file_sha256(checkpoint)))
    argv = ["efficiency", "--methods", "ori", "--lengths", "50", "--preset", "smoke", "--scenes", "1", "--repeats", "1",
            "--warmup", "0", "--runs-dir", str(runs.root), "--cache-dir", str(tmp_path / "cache")]
    assert main(argv) == 0
    record = json.loads((runs.root / "sim-av2" / "efficiency" / "demo-small-cpu-b1.json").read_text())
    assert record["rows"][0]["trained"] is True


def test_latency_summary_is_median_and_nearest_rank_p90() -> None:
    assert summarise([10.0, 1.0, 9.0, 2.0, 8.0, 3.0, 7.0, 4.0, 6.0, 5.0]) == (5.5, 9.0)
    assert summarise([4.0, 1.0, 3.0]) == (3.0, 4.0)  # nearest rank: ceil(0.9 * 3) = 3rd value


def test_ratios_are_against_the_named_reference_only() -> None:
    from types import SimpleNamespace as Row

    rows = [Row(method=m, obs_len=10, flops=f, latency_ms_median=t)
            for m, f, t in (("it", 1e9, 10.0), ("tapd", 2e9, 15.0))]
    assert ratio_lines(rows, "it") == ["tapd/it at 10: latency 1.50x (median), FLOPs 2.00x, latency/FLOPs ratio 0.75"]
    assert ratio_lines(rows, "tapd")[0].startswith("it/tapd at 10: latency 0.67x")
    assert ratio_lines(rows, None) == [] and ratio_lines(rows, "ori") == []


def test_records_of_two_gpu_models_get_their_own_files(monkeypatch) -> None:
    from lengthbench.reporting.efficiency.command import device_slug

    assert device_slug(torch.device("cpu")) == "cpu"
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "NVIDIA H100 80GB HBM3")
    assert device_slug(torch.device("cuda:0")) == "cuda-nvidia-h100-80gb-hbm3"
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "NVIDIA A100-SXM4-40GB")
    assert device_slug(torch.device("cuda:0")) == "cuda-nvidia-a100-sxm4-40gb"
