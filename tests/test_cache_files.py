"""Crafted cache files, tried on a copy of a good cache: garbage and pickle payloads whose digest the
manifest was rewritten to match, wrong keys / dtypes / shapes / values, manifest entries that leave
the part folder, garbage and deeply nested JSON. Each is a ``DataError`` naming the file (or a
warning line and a rebuild), never a traceback; a good cache is reused as it is."""

from __future__ import annotations

import json
import pathlib
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from test_cache import _assert_same_items, _data_parser, _items, fake_sim, small_shards  # noqa: F401

from lengthbench.core.errors import DataError
from lengthbench.data.cache import CachedSplit, load_split, prepare_split
from lengthbench.data.cache import shards as cache_shards
from lengthbench.data.cache.keys import file_digest, read_json
from lengthbench.data.cache.shards import ShardLayout, load_shard

KW = dict(size=3)  # sim-av2 val, one shard of 3 samples


@pytest.fixture
def good(fake_sim, tmp_path):  # noqa: F811
    """A prepared cache (kept pristine) and the items it serves."""
    source = tmp_path / "good"
    summary = prepare_split("sim-av2", "val", cache_dir=source, log=None, **KW)
    items = _items(load_split("sim-av2", "val", cache_dir=source, log=None, **KW))
    return source, summary, items


@pytest.fixture
def copy(good, tmp_path):
    """A copy of the good cache to craft files in: ``(root, part_dir, shard path, items)``."""
    source, summary, items = good
    root = tmp_path / "copy"
    shutil.copytree(source, root)
    part_dir = root / summary.part_dir.relative_to(source)
    return root, part_dir, part_dir / "shard-00000.pt", items


def _match_manifest(part_dir: Path, name: str = "shard-00000.pt") -> None:
    """Rewrite the manifest so its size and digest match whatever the shard file now holds."""
    path = part_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    for entry in manifest["shards"]:
        if entry["file"] == name:
            entry["bytes"], entry["digest"] = (part_dir / name).stat().st_size, file_digest(part_dir / name)
    path.write_text(json.dumps(manifest))


def _save(path: Path, payload) -> None:
    path.unlink()
    torch.save(payload, path)


def _payload(path: Path) -> dict:
    return {k: (v.clone() if isinstance(v, torch.Tensor) else v)
            for k, v in torch.load(path, weights_only=True).items()}


def _rebuilds(root: Path, items: list[dict], capsys, *expected: str) -> str:
    """Loading the split warns (naming ``expected``), rebuilds and serves the good items again."""
    capsys.readouterr()
    data = load_split("sim-av2", "val", cache_dir=root, **KW)
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warnings, err
    for text in expected:
        assert text in warnings[0], (text, warnings[0])
    _assert_same_items(items, _items(data))
    again = prepare_split("sim-av2", "val", cache_dir=root, log=None, **KW)
    assert again.reused, "the repaired cache is reused as it is"
    return warnings[0]


def _direct(root: Path) -> CachedSplit:
    """A CachedSplit opened straight on the (crafted) files, without the repair of load_split."""
    part_dir = next(root.glob("*/*/*/part-000-of-001"))
    manifest = json.loads((part_dir / "manifest.json").read_text())
    return CachedSplit([part_dir], [manifest])


# ---------------------------------------------------------------------------------------------
# 1. garbage and 2. pickle payloads whose digest the manifest was rewritten to match


@pytest.mark.parametrize("garbage", [b"", b"garbage" * 100, b"PK\x03\x04" + bytes(300)])
def test_garbage_shard_with_matching_digest(copy, capsys, garbage):
    root, part_dir, shard, items = copy
    shard.write_bytes(garbage)
    _match_manifest(part_dir)
    with pytest.raises(DataError, match="shard-00000.pt: is not a readable tensor file.*rebuild") as caught:
        _direct(root)
    assert "\n" not in str(caught.value)
    warning = _rebuilds(root, items, capsys, str(shard), "not a readable tensor file", "rebuilding this shard")
    assert "\n" not in warning


def test_truncated_shard_with_matching_digest(copy, capsys):
    root, part_dir, shard, items = copy
    shard.write_bytes(shard.read_bytes()[:-100])
    _match_manifest(part_dir)
    with pytest.raises(DataError, match="shard-00000.pt"):
        _direct(root)
    _rebuilds(root, items, capsys, str(shard), "rebuilding this shard")


class _Payload:
    """Unpickling this (were it allowed) would create a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def test_pickle_payload_is_refused_not_run(copy, capsys, tmp_path):
    root, part_dir, shard, items = copy
    marker = tmp_path / "ran"
    payload = _payload(shard)
    payload["agent_hist_pos"] = _Payload(marker)
    _save(shard, payload)
    _match_manifest(part_dir)
    with pytest.raises(DataError, match=r"shard-00000.pt: holds pickled objects .*UnpicklingError"):
        _direct(root)
    _rebuilds(root, items, capsys, str(shard), "UnpicklingError", "rebuilding this shard")
    assert not marker.exists(), "the payload was never run"


def test_legacy_format_and_non_dict_payloads(copy, capsys):
    root, part_dir, shard, items = copy
    torch.save(_payload(shard), shard, _use_new_zipfile_serialization=False)
    _match_manifest(part_dir)
    with pytest.raises(DataError, match="shard-00000.pt: is not a readable tensor file"):
        _direct(root)
    _save(shard, [torch.zeros(3)])
    _match_manifest(part_dir)
    with pytest.raises(DataError, match="holds a list, not the dict"):
        _direct(root)
    _rebuilds(root, items, capsys, str(shard), "holds a list")


# ---------------------------------------------------------------------------------------------
# 3. wrong keys, dtypes, shapes and values


def _nan_row(payload):
    payload["agent_hist_pos"][1, 0, 3, 0] = float("nan")


def _inf_lane(payload):
    payload["lane_points"][0, 0, 0, 1] = float("inf")


def _neg_inf_theta(payload):
    payload["theta"][2] = -float("inf")


MUTATIONS = {
    "missing key": (lambda p: p.pop("agent_fut_pos"), "key 'agent_fut_pos' is missing"),
    "unexpected key": (lambda p: p.update(extra=torch.zeros(1)), "unexpected key 'extra'"),
    "wrong dtype": (lambda p: p.update(agent_hist_pos=p["agent_hist_pos"].double()),
                    "key 'agent_hist_pos': torch.float64, expected torch.float32"),
    "int mask": (lambda p: p.update(agent_mask=p["agent_mask"].long()), "key 'agent_mask': torch.int64"),
    "short history": (lambda p: p.update(agent_hist_vel=p["agent_hist_vel"][:, :, :49]),
                      "key 'agent_hist_vel': shape [3, 32, 49, 2], expected [S=3, N=32, T_obs=50, 2]"),
    "fewer lanes": (lambda p: p.update(lane_points=p["lane_points"][:, :50]), "M=96"),
    "other future": (lambda p: p.update(agent_fut_valid=p["agent_fut_valid"][:, :, :30]), "T_fut=60"),
    "extra row": (lambda p: p.update(origin=torch.cat([p["origin"], p["origin"][:1]])),
                  "key 'origin': shape [4, 2], expected [S=3, 2]"),
    "not a tensor": (lambda p: p.update(theta=[0.0, 0.0, 0.0]), "key 'theta': a list, not a tensor"),
    "sparse": (lambda p: p.update(agent_type=p["agent_type"].to_sparse()), "key 'agent_type': torch.sparse_coo"),
    "NaN position": (_nan_row, "key 'agent_hist_pos': non-finite values (NaN or inf), first in sample row 1"),
    "inf lane point": (_inf_lane, "key 'lane_points': non-finite"),
    "-inf theta": (_neg_inf_theta, "key 'theta': non-finite values (NaN or inf), first in sample row 2"),
    "type code": (lambda p: p["agent_type"].__setitem__((0, 1), 9), "key 'agent_type': codes outside 0..3"),
    "negative lane type": (lambda p: p["lane_type"].__setitem__((0, 0), -1), "key 'lane_type': codes outside"),
    "foreign source": (lambda p: p["source_index"].__setitem__(0, 7), "key 'source_index': values outside"),
    "other window": (lambda p: p["window_end"].__setitem__(0, 17), "key 'window_end': values outside"),
    "metadata type": (lambda p: p.update(city=[1, 2, 3]), "key 'city': expected a list of 3 strings"),
    "short metadata": (lambda p: p.update(scenario_id=p["scenario_id"][:2]), "key 'scenario_id'"),
    "schema": (lambda p: p.update(schema_version=99), "key 'schema_version': 99, expected 1"),
}


@pytest.mark.parametrize("name", list(MUTATIONS))
def test_wrong_content_is_named_and_rebuilt(copy, capsys, name):
    mutate, message = MUTATIONS[name]
    root, part_dir, shard, items = copy
    payload = _payload(shard)
    mutate(payload)
    _save(shard, payload)
    _match_manifest(part_dir)
    with pytest.raises(DataError) as caught:
        _direct(root)
    assert caught.value.path == str(shard) and message in caught.value.reason, caught.value.reason
    assert "rebuild" in caught.value.reason
    _rebuilds(root, items, capsys, str(shard), message, "rebuilding this shard")


def test_load_shard_checks_once_per_load(copy):
    """The check is one vectorised pass per shard load: good payloads pass as they are."""
    root, part_dir, shard, items = copy
    manifest = json.loads((part_dir / "manifest.json").read_text())
    layout = ShardLayout.of(manifest["settings"], manifest["shards"][0])
    assert (layout.agents, layout.t_obs, layout.t_fut, layout.lanes, layout.points, layout.samples) == \
        (32, 50, 60, 96, 20, 3)
    payload = load_shard(shard, layout)
    assert payload["agent_hist_pos"].shape == (3, 32, 50, 2)
    bad = _payload(shard)
    _nan_row(bad)
    with pytest.raises(DataError, match="non-finite"):
        cache_shards.check_shard(bad, shard, layout)
    cache_shards.check_shard(bad, shard, layout, values=False)  # the structure alone is fine


def test_worker_copy_rechecks_structure(copy):
    """A CachedSplit unpickled in a DataLoader worker re-maps its shards and re-checks their layout."""
    root, part_dir, shard, items = copy
    data = load_split("sim-av2", "val", cache_dir=root, log=None, **KW)
    clone = pickle.loads(pickle.dumps(data))
    _assert_same_items(items, _items(clone))
    payload = _payload(shard)
    payload["agent_hist_pos"] = payload["agent_hist_pos"][:, :, :10]
    _save(shard, payload)
    clone = pickle.loads(pickle.dumps(data))
    with pytest.raises(DataError, match="key 'agent_hist_pos': shape"):
        clone[0]


# ---------------------------------------------------------------------------------------------
# 4. manifest entries that leave the part folder


@pytest.mark.parametrize("name", ["../../../../outside.pt", "ABSOLUTE", "sub/shard-00000.pt", "shard-00000.pt/..",
                                  "shard-0.pt", "shard-00000.pt\x00", "shard-٠٠٠٠٠.pt", 7, None])
def test_shard_names_that_leave_the_part_folder(copy, capsys, tmp_path, name):
    root, part_dir, shard, items = copy
    outside = tmp_path / "outside.pt"
    shutil.copy(shard, outside)  # a perfectly good shard, but outside the cache
    if name == "ABSOLUTE":
        name = str(outside)
    manifest_path = part_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["file"] = name
    manifest_path.write_text(json.dumps(manifest))
    before = outside.read_bytes()
    with pytest.raises(DataError, match=r"manifest.json: shard file .* is not a shard of this cache"):
        _direct(root)
    warning = _rebuilds(root, items, capsys, str(part_dir), "is not a shard file name of this cache",
                        "rebuilding this part")
    assert "outside.pt" not in warning or "shards[0].file" in warning
    assert outside.read_bytes() == before, "nothing outside the cache is touched"


def test_shard_link_out_of_the_part_folder(copy, capsys, tmp_path):
    root, part_dir, shard, items = copy
    outside = tmp_path / "outside.pt"
    shutil.copy(shard, outside)
    shard.unlink()
    shard.symlink_to(outside)  # same name, same digest, but it lives elsewhere
    with pytest.raises(DataError, match="is not a shard of this cache"):
        _direct(root)
    _rebuilds(root, items, capsys, str(shard), "resolves outside the part folder", "rebuilding this shard")
    assert not shard.is_symlink() and outside.read_bytes() == shard.read_bytes()


# ---------------------------------------------------------------------------------------------
# 5. garbage or deeply nested manifests and settings; malformed manifests


DEEP = "[" * 100_000 + "]" * 100_000


@pytest.mark.parametrize("data, reason", [
    (DEEP.encode(), "nested too deeply"),
    (('{"a": ' + "[" * 500 + "]" * 500 + "}").encode(), "nested deeper than 32 levels"),
    (b"{not json", "unreadable"),
    (b"\xff\xfe garbage", "unreadable"),
    (b"[1, 2]", "not a JSON object"),
    (b'{"complete": NaN}', "incomplete"),
])
def test_garbage_or_deep_manifest_rebuilds_the_part(copy, capsys, data, reason):
    root, part_dir, shard, items = copy
    (part_dir / "manifest.json").write_bytes(data)
    warning = _rebuilds(root, items, capsys, str(part_dir), reason, "rebuilding this part")
    assert len(warning) < 400


@pytest.mark.parametrize("text, reason", [(DEEP, "nested too deeply"), ("garbage", "unreadable"),
                                          ('{"dataset": "other"}', "differ")])
def test_garbage_or_deep_settings_are_rewritten(copy, capsys, text, reason):
    root, part_dir, shard, items = copy
    settings = part_dir.parent / "settings.json"
    good = settings.read_text()
    settings.write_text(text)
    capsys.readouterr()
    data = load_split("sim-av2", "val", cache_dir=root, **KW)
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and str(settings) in warnings[0] and reason in warnings[0], warnings
    assert settings.read_text() == good
    _assert_same_items(items, _items(data))


def _edit(key, value):
    def edit(manifest):
        target = manifest
        for part in key[:-1]:
            target = target[part]
        target[key[-1]] = value
    return edit


MALFORMED = {
    "settings not an object": (_edit(("settings",), [1]), "no settings object"),
    "part not a list": (_edit(("part",), 5), "is for slice 5"),
    "shards not a list": (_edit(("shards",), "x"), "shards is not a list"),
    "shard not an object": (_edit(("shards", 0), 3), "shards[0] is not an object"),
    "source index out of range": (_edit(("shards", 0, "source_indices"), [0, 1, 99]), "exactly once"),
    "negative source index": (_edit(("shards", 0, "source_indices"), [-1, 0, 1]), "source_indices"),
    "samples as text": (_edit(("shards", 0, "samples"), "3"), "shards[0].samples"),
    "samples disagree": (_edit(("shards", 0, "samples"), 2), "differs from its sources' samples"),
    "bool bytes": (_edit(("shards", 0, "bytes"), True), "shards[0].bytes"),
    "sources not objects": (_edit(("sources",), [1, 2, 3]), "sources[0] is not an object"),
    "sources other indices": (_edit(("sources", 0, "index"), 5), "other indices"),
    "bad file not an object": (_edit(("bad_files",), ["x"]), "bad_files[0]"),
    "counts wrong": (_edit(("counts", "samples"), 1000), "counts differ"),
    "cut as text": (_edit(("shards", 0, "agents_cut"), "many"), "agents_cut"),
    "listed twice": (lambda m: m["shards"].append(dict(m["shards"][0])), "a shard file is listed twice"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_manifest_rebuilds_the_part(copy, capsys, name):
    edit, reason = MALFORMED[name]
    root, part_dir, shard, items = copy
    path = part_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
    _rebuilds(root, items, capsys, str(part_dir), reason, "rebuilding this part")


def test_read_json_never_raises(tmp_path):
    path = tmp_path / "x.json"
    for text in (DEEP, "{" * 5000, '{"a":' * 5000, "nul\x00l", "1e999999", ""):
        path.write_text(text)
        value, reason = read_json(path)
        assert value is None and reason
    path.write_text('{"a": {"b": [1, 2, {"c": 3}]}}')
    assert read_json(path) == ({"a": {"b": [1, 2, {"c": 3}]}}, "")


def test_crafted_part_folders_are_ignored(copy, capsys):
    root, part_dir, shard, items = copy
    for name in ("part-000-of-000", "part-005-of-002", "part-0-of-1", "part-٠٠٠-of-٠٠١", "part-x-of-y"):
        (part_dir.parent / name).mkdir()
        shutil.copy(part_dir / "manifest.json", part_dir.parent / name / "manifest.json")
    data = load_split("sim-av2", "val", cache_dir=root, **KW)
    assert len(data.manifests) == 1
    _assert_same_items(items, _items(data))


def test_cli_prepare_warns_and_repairs(copy, capsys):
    """`lengthbench data prepare` on a garbage shard whose digest matches: a warning line, exit 0."""
    root, part_dir, shard, items = copy
    shard.write_bytes(b"garbage" * 10)
    _match_manifest(part_dir)
    args = _data_parser().parse_args(["prepare", "--dataset", "sim-av2", "--split", "val", "--size", "3",
                                      "--cache-dir", str(root)])
    capsys.readouterr()
    assert args.func(args) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"warning: {shard}: is not a readable tensor file" in err
    _assert_same_items(items, _items(load_split("sim-av2", "val", cache_dir=root, log=None, **KW)))


# ---------------------------------------------------------------------------------------------
# Good caches: unchanged


def test_good_cache_is_reused_untouched_and_each_shard_loaded_once(fake_sim, small_shards, tmp_path,  # noqa: F811
                                                                   monkeypatch):
    kwargs = dict(cache_dir=tmp_path, size=10, windows="all-ends", log=None)
    first = _items(load_split("sim-av2", "val", **kwargs))
    files = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.rglob("*") if p.is_file()}
    assert sum(p.suffix == ".pt" for p in files) == 10
    calls = []
    real = torch.load

    def counting(path, *args, **kw):
        calls.append(Path(path).name)
        return real(path, *args, **kw)

    monkeypatch.setattr(torch, "load", counting)
    data = load_split("sim-av2", "val", **kwargs)
    _assert_same_items(first, _items(data))
    assert sorted(calls) == sorted(p.name for p in files if p.suffix == ".pt"), "one load per shard"
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.rglob("*") if p.is_file()} == files


def test_shard_replaced_by_a_folder(copy, capsys):
    root, part_dir, shard, items = copy
    shard.unlink()
    shard.mkdir()
    (shard / "x").write_text("x")
    _rebuilds(root, items, capsys, str(shard), "missing", "rebuilding this shard")
    assert shard.is_file()
