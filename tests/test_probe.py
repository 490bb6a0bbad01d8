"""`lengthbench data probe`: the models on synthetic histories (a gap where old history matters, none
where it does not), masking of the full-fit probes, the CLI end to end on a tiny split, its errors,
and `--sim-off` with the generator's switches (skipped while the generator has none)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from lengthbench.cli import main
from lengthbench.data.probe import (
    PROBES,
    ChannelScale,
    FocalHistory,
    MLPConfig,
    design_matrix,
    fit_mlp,
    fit_ridge,
    probe_histories,
)
from lengthbench.data.probe.histories import available_mechanisms, parse_sim_off
from lengthbench.data.probe.run import holdout_mask

STEPS, T_FUT = 20, 6
TINY = ["--train-size", "30", "--val-size", "12", "--epochs", "3", "--threads", "1"]


def synthetic(count: int, target, seed: int, derived: bool = False) -> FocalHistory:
    """Random histories of ``STEPS`` steps whose future is ``target(pos, vel)`` ``[S, T_FUT, 2]`` plus 1 cm noise."""
    gen = torch.Generator().manual_seed(seed)
    pos = torch.randn(count, STEPS, 2, generator=gen) * 5.0
    vel = torch.randn(count, STEPS, 2, generator=gen)
    heading = torch.randn(count, STEPS, generator=gen)
    fut = target(pos, vel) + 0.01 * torch.randn(count, T_FUT, 2, generator=gen)
    return FocalHistory(pos=pos, vel=vel, heading=heading, valid=torch.ones(count, STEPS, dtype=torch.bool),
                        derived=torch.full((count,), derived), fut=fut,
                        fut_valid=torch.ones(count, T_FUT, dtype=torch.bool))


def oldest_position(pos, vel):  # only the oldest step knows the future
    return pos[:, :1].expand(-1, T_FUT, -1) * torch.linspace(0.5, 1.0, T_FUT)[None, :, None]


def newest_velocity(pos, vel):  # the newest step is all one needs
    return pos[:, -1:] + vel[:, -1:] * torch.arange(1, T_FUT + 1.0)[None, :, None]


def gap_of(rows, name: str) -> float:
    row = next(r for r in rows if r.name == name)
    short, full = min(row.fde), max(row.fde)
    return (row.fde[short][0] - row.fde[full][0]) / row.fde[full][0]


def test_ridge_shows_a_gap_only_where_old_history_matters(one_thread) -> None:
    rows = probe_histories(synthetic(400, oldest_position, 0), synthetic(200, oldest_position, 1), [5],
                           probes=("ridge",))
    assert sorted(rows[0].fde) == [5, STEPS]  # the full length is always added
    assert rows[0].fde[STEPS][0] < 0.1 and gap_of(rows, "ridge") > 10.0  # metres of error vs. centimetres
    # Enough rows that the full length's 4x more inputs do not overfit the noise (which would show as a gap < 0).
    flat = probe_histories(synthetic(4000, newest_velocity, 2), synthetic(500, newest_velocity, 3), [10],
                           probes=("ridge", "cv"))
    assert abs(gap_of(flat, "ridge")) < 0.05
    assert gap_of(flat, "cv") == 0.0  # cv's window (10 steps) is inside both lengths


def test_fit_ridge_chooses_lambda_on_held_out_rows() -> None:
    train = synthetic(300, newest_velocity, 4)
    x = design_matrix(train, STEPS, scale=ChannelScale.fit(train))
    model = fit_ridge(x, train.fut, holdout_mask(len(train)))
    assert set(model.holdout_fde) and model.lam == min(model.holdout_fde, key=lambda lam: (model.holdout_fde[lam],
                                                                                          -lam))
    assert model.predict(x).shape == (300, T_FUT, 2)


def test_design_matrix_pads_hidden_steps_with_zeros() -> None:
    history = synthetic(3, newest_velocity, 5)
    channels = 7
    per_length = design_matrix(history, 4)
    padded = design_matrix(history, 4, width=STEPS).view(3, STEPS, channels)
    assert per_length.shape == (3, 4 * channels)
    assert torch.equal(padded[:, -4:].reshape(3, -1), per_length)
    assert not padded[:, :-4].any() and torch.equal(padded[:, -4:, -1], torch.ones(3, 4))


@pytest.mark.parametrize("derived", [False, True], ids=["measured", "derived"])
def test_full_fit_scored_truncated_ignores_steps_outside_the_window(derived: bool, one_thread) -> None:
    train, val = synthetic(200, oldest_position, 6), synthetic(50, oldest_position, 7, derived)
    scale = ChannelScale.fit(train)
    holdout = holdout_mask(len(train))
    x_train = design_matrix(train, STEPS, scale=scale)
    ridge = fit_ridge(x_train, train.fut, holdout)
    mlp = fit_mlp(x_train, train.fut, holdout, MLPConfig(hidden=16, max_epochs=3), seed=0)
    obs_len = 5
    old = slice(0, STEPS - obs_len)
    pos, vel, heading = val.pos.clone(), val.vel.clone(), val.heading.clone()
    pos[:, old] += 100.0
    vel[:, old] *= -3.0
    heading[:, old] += 1.0
    valid = val.valid.clone()
    valid[:, :3] = False  # a shorter track: only hidden steps differ
    perturbed = replace(val, pos=pos, vel=vel, heading=heading, valid=valid)
    for model in (ridge, mlp):
        before = model.predict(design_matrix(val, obs_len, width=STEPS, scale=scale))
        after = model.predict(design_matrix(perturbed, obs_len, width=STEPS, scale=scale))
        assert torch.equal(before, after)
        full_before = model.predict(design_matrix(val, STEPS, scale=scale))
        assert not torch.equal(full_before, model.predict(design_matrix(perturbed, STEPS, scale=scale)))


def test_mlp_is_deterministic_per_seed(one_thread) -> None:
    train = synthetic(120, newest_velocity, 8)
    x = design_matrix(train, STEPS)
    config = MLPConfig(hidden=16, max_epochs=4)
    holdout = holdout_mask(len(train))
    first, again = (fit_mlp(x, train.fut, holdout, config, seed=3).predict(x) for _ in range(2))
    assert torch.equal(first, again)
    assert not torch.equal(first, fit_mlp(x, train.fut, holdout, config, seed=4).predict(x))


def test_cli_probe_on_a_tiny_built_in_split(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("LENGTHBENCH_RUNS", str(tmp_path / "runs"))
    argv = ["data", "probe", "--dataset", "sim-av2", "--cache-dir", str(tmp_path / "cache"), "--seeds", "0,1"]
    assert main(argv + TINY) == 0
    out = capsys.readouterr().out
    (path,) = (tmp_path / "runs" / "probe").glob("sim-av2-*.json")
    assert f"wrote {path}" in out and all(label in out for label in PROBES.values())
    assert "L=10" in out and "L=50" in out and "gap 10→50" in out
    record = json.loads(path.read_text())
    assert record["schema"] == "lengthbench.data.probe/1" and path.name == f"sim-av2-{record['settings_hash']}.json"
    assert [row["name"] for row in record["probes"]] == list(PROBES)
    assert record["settings"]["seeds"] == [0, 1] and record["data"]["train"]["used"] == 30
    assert record["data"]["val"]["sources"]["kind"] == "sim" and record["wall_seconds"]["total"] > 0
    for row in record["probes"]:
        assert list(row["per_length"]) == ["10", "20", "30", "40", "50"]
        fde = row["per_length"]["50"]["fde"]
        assert len(fde["per_seed"]) == (2 if row["name"].startswith("mlp") else 1) and fde["mean"] > 0
        assert record["gaps_pct"][row["name"]] == row["gap_pct"]["of_means"]
    mlp, mlp_full = (next(r for r in record["probes"] if r["name"] == n) for n in ("mlp", "mlp-full"))
    assert mlp["per_length"]["50"] == mlp_full["per_length"]["50"]  # the full-length model is the same one


@pytest.mark.parametrize(
    "extra, message",
    [(["--dataset", "nowhere"], "unknown dataset 'nowhere'"),
     (["--dataset", "av2"], "dataset av2 needs its data"),
     (["--dataset", "av2", "--data-root", "/no/such/folder"], "data root /no/such/folder does not exist"),
     (["--dataset", "av2", "--sim-off", "speed_drift"], "dataset av2 is real data: drop --sim-off"),
     (["--dataset", "sim-av2", "--seeds", "0,x"], "--seeds: 'x' is not a whole number"),
     (["--dataset", "sim-av2", "--lengths", "10,60"], "observation length 60 is impossible for av2")],
    ids=["unknown-dataset", "no-root", "missing-root", "sim-off-on-real", "bad-seed", "too-long"],
)
def test_cli_probe_errors_are_one_line(extra, message, monkeypatch, capsys) -> None:
    monkeypatch.delenv("LENGTHBENCH_AV2_ROOT", raising=False)
    assert main(["data", "probe"] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_sim_off_names_are_checked(monkeypatch) -> None:
    from lengthbench.core.errors import UserError
    from lengthbench.data.datasets import SIM_AV2_SPEC
    from lengthbench.data.sim import config as sim_config

    monkeypatch.setattr(sim_config, "MECHANISMS", ("turn_preparation", "speed_drift", "queue_dynamics"), raising=False)
    assert parse_sim_off("queue_dynamics, turn_preparation", SIM_AV2_SPEC) == ("turn_preparation", "queue_dynamics")
    assert parse_sim_off("all", SIM_AV2_SPEC) == sim_config.MECHANISMS
    assert parse_sim_off(None, SIM_AV2_SPEC) == ()
    with pytest.raises(UserError, match="unknown mechanism 'telepathy'; choose from turn_preparation, speed_drift"):
        parse_sim_off("speed_drift,telepathy", SIM_AV2_SPEC)
    with pytest.raises(UserError, match="no mechanism given"):
        parse_sim_off(" , ", SIM_AV2_SPEC)
    monkeypatch.delattr(sim_config, "MECHANISMS")
    with pytest.raises(UserError, match="no switchable mechanisms yet"):
        parse_sim_off("speed_drift", SIM_AV2_SPEC)


needs_switches = pytest.mark.skipif(available_mechanisms() is None or not hasattr(
    __import__("lengthbench.data.sim", fromlist=["SimConfig"]).SimConfig, "without"),
    reason="the generator has no MECHANISMS / SimConfig.without yet")


@needs_switches
def test_sim_off_generates_without_the_cache(tmp_path, capsys) -> None:
    from lengthbench.data.datasets import SIM_AV2_SPEC
    from lengthbench.data.probe.histories import _generated, load_histories

    mechanism = available_mechanisms()[0]
    out = tmp_path / "off.json"
    argv = ["data", "probe", "--dataset", "sim-av2", "--sim-off", mechanism, "--cache-dir", str(tmp_path / "cache"),
            "--out", str(out)]
    assert main(argv + TINY) == 0
    assert f"with {mechanism} off" in capsys.readouterr().out
    record = json.loads(out.read_text())
    assert record["settings"]["sim_off"] == [mechanism] and record["data"]["train"]["sim_off"] == [mechanism]
    assert not (tmp_path / "cache").exists()  # nothing was cached
    assert main(["data", "probe", "--dataset", "sim-av2", "--sim-off", "nosuch"]) == 2
    assert "unknown mechanism 'nosuch'" in capsys.readouterr().err
    # With nothing switched off, the generated path is the cached path: same seeds, same feature code.
    generated, _ = _generated(SIM_AV2_SPEC, "val", 4, (), 1)
    cached, _ = load_histories(SIM_AV2_SPEC, "val", 4, cache_dir=tmp_path / "cache2")
    for name in FocalHistory.__dataclass_fields__:
        assert torch.equal(getattr(generated, name), getattr(cached, name)), name


def test_generating_in_worker_processes_gives_the_same_histories() -> None:
    """--workers 2 with --sim-off: the same focal histories as one process (numpy across the pool)."""
    import dataclasses

    from lengthbench.data.datasets import get_dataset
    from lengthbench.data.probe.histories import _CHUNK, _generated

    spec = get_dataset("sim-av1")
    one, _ = _generated(spec, "val", _CHUNK + 3, ["reaction_lag"], workers=1)
    two, _ = _generated(spec, "val", _CHUNK + 3, ["reaction_lag"], workers=2)
    for field in dataclasses.fields(one):
        assert torch.equal(getattr(one, field.name), getattr(two, field.name)), field.name


def _share_record(short_fdes, full_fdes, sim_off=(), dataset="sim-av2", hidden=128) -> dict:
    """A minimal probe record: the MLP row's per-seed FDE at 10 and 50 steps."""
    def stats(values):
        return {"fde": {"mean": sum(values) / len(values), "std": 0.0, "per_seed": list(values)}}

    sources = {"kind": "sim", "seed": 1, "count": 8000}
    return {"schema": "lengthbench.data.probe/1", "shortest_length": 10, "full_length": 50,
            "settings": {"dataset": dataset, "lengths": [10, 50], "train_size": 8000, "val_size": 500,
                         "sim_off": list(sim_off), "seeds": list(range(len(short_fdes))), "mlp": {"hidden": hidden}},
            "data": ({"train": dict(sources, sim_off=list(sim_off)), "val": dict(sources, count=500)} if sim_off
                     else {"train": {"sources": sources}, "val": {"sources": dict(sources, count=500)}}),
            "probes": [{"name": "mlp", "per_length": {"10": stats(short_fdes), "50": stats(full_fdes)}}]}


def test_mechanism_shares_are_the_gap_that_goes_with_the_mechanism() -> None:
    from lengthbench.data.probe.shares import format_shares, mechanism_shares

    base = _share_record([5.5] * 3, [5.0] * 3)  # gap +10 %
    half = _share_record([5.25] * 3, [5.0] * 3, sim_off=["speed_drift"])  # +5 %: share 0.5
    none = _share_record([5.5] * 3, [5.0] * 3, sim_off=["reaction_lag"])  # +10 %: share 0
    rows = mechanism_shares(base, [half, none])
    assert rows[0].gap == pytest.approx(10.0) and rows[0].share is None
    assert rows[1].share == pytest.approx(0.5) and rows[1].share_ci == pytest.approx((0.5, 0.5))
    assert rows[1].verdict == "above" and rows[2].share == pytest.approx(0.0) and rows[2].verdict == "below"
    noisy = _share_record([5.1, 5.5, 5.3, 5.2], [5.0] * 4, sim_off=["style_visible"])  # +5.5 % ± seeds
    (row,) = mechanism_shares(base, [noisy])[1:]
    assert row.share_ci[0] < 1 / 3 < row.share_ci[1] and row.verdict == "undecided"
    assert mechanism_shares(base, [half, noisy])[2] == row  # each record's draws do not depend on its company
    assert "off: speed_drift" in format_shares(rows) and "+0.50 [+0.50, +0.50]" in format_shares(rows)
    (few,) = mechanism_shares(base, [_share_record([5.25] * 2, [5.0] * 2, sim_off=["queue_dynamics"])])[1:]
    assert few.verdict == "too few seeds"  # two seeds: an interval that says nothing


def test_mechanism_shares_decide_without_dividing_by_a_base_gap_near_zero() -> None:
    from lengthbench.data.probe.shares import format_shares, mechanism_shares

    # one of three base seeds has no gap: a tenth of the draws have a base gap <= 0
    base = _share_record([5.5, 5.5, 5.0], [5.0] * 3)
    off = _share_record([5.6, 5.7, 5.8], [5.0] * 3, sim_off=["speed_drift"])  # a far larger gap: share < 0
    rows = mechanism_shares(base, [off])
    assert rows[1].share_ci is None and rows[1].verdict == "below"
    assert "undefined" in format_shares(rows)


def test_mechanism_shares_refuse_records_that_do_not_compare(tmp_path, capsys) -> None:
    base = _share_record([5.5] * 3, [5.0] * 3)
    off = _share_record([5.2] * 3, [5.0] * 3, sim_off=["speed_drift"])
    paths = {}
    for name, record in {"base": base, "off": off,
                         "av1": _share_record([5.2] * 3, [5.0] * 3, ["speed_drift"], "sim-av1"),
                         "wide": _share_record([5.2] * 3, [5.0] * 3, ["speed_drift"], hidden=256),
                         "flat": _share_record([5.0] * 3, [5.0] * 3)}.items():
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(record))
    no_lengths = dict(off, probes=[{"name": "mlp", "per_length": {}}])
    paths["no-lengths"] = tmp_path / "no-lengths.json"
    paths["no-lengths"].write_text(json.dumps(no_lengths))
    (tmp_path / "broken.json").write_text("{")
    assert main(["data", "shares", str(paths["base"]), str(paths["off"])]) == 0
    out = capsys.readouterr().out
    assert "share of the base gap" in out and "seed noise only" in out
    for argv, message in [([paths["off"], paths["base"]], "the base record has mechanisms off"),
                          ([paths["base"], paths["base"]], "has no mechanism off"),
                          ([paths["base"], paths["av1"]], "probe setting dataset 'sim-av1' differs"),
                          ([paths["base"], paths["wide"]], "probe setting mlp"),
                          ([paths["flat"], paths["off"]], "a share of a gap that is not positive"),
                          ([paths["base"], paths["no-lengths"]], "no per-seed FDE at its shortest and full"),
                          ([paths["base"], tmp_path / "broken.json"], "not a readable probe record"),
                          ([paths["base"], tmp_path / "absent.json"], "no such probe record")]:
        assert main(["data", "shares", *map(str, argv)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1
