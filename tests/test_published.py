"""``lengthbench run`` prints its numbers beside the published leaderboard row of the same config."""

from __future__ import annotations

from types import SimpleNamespace

from lengthbench.reporting.published import format_beside_published

HEADER = "kind,section,row,method,setting,dataset,config_hash,obs_len,column,metric,mean,std,n_seeds,scored_on\n"
VAL_500 = "val (500 samples)"


def _write_board(folder, config_hash: str, means: dict[str, float], std: float, seeds: int,
                 scored: str = VAL_500) -> None:
    """``folder/compare.csv`` with Ori rows of ``config_hash`` at 10 and 50 steps (``means`` per metric),
    scored on ``scored`` (``results.scored_on``'s text)."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = [f"compare,,DeMo_Ori,ori,,sim-av2,{config_hash},{n},{n}Ts,{metric},{mean},{std},{seeds},{scored}\n"
            for n in (10, 50) for metric, mean in means.items()]
    (folder / "compare.csv").write_text(HEADER + "".join(rows))


def _board(tmp_path, monkeypatch, seeds: int = 3) -> None:
    _write_board(tmp_path / "boards" / "sim-av2", "abc123", {"minADE_6": 2.0, "minFDE_6": 5.0}, 0.2, seeds)
    monkeypatch.setenv("LENGTHBENCH_LEADERBOARDS", str(tmp_path / "boards"))


def _record(config_hash: str) -> SimpleNamespace:
    return SimpleNamespace(dataset="sim-av2", method="ori", config_hash=config_hash, notes={},
                           metrics={10: {"minADE_6": 2.1, "minFDE_6": 5.4, "count": 500.0},
                                    50: {"minADE_6": 2.0, "minFDE_6": 4.8, "count": 500.0}})


def test_a_run_of_the_published_config_is_shown_beside_its_row(tmp_path, monkeypatch) -> None:
    _board(tmp_path, monkeypatch)
    text = format_beside_published(_record("abc123"))
    assert "same config abc123" in text and "3 seed(s)" in text
    line = next(line for line in text.splitlines() if line.split()[:2] == ["10", "minFDE_6"])
    assert line.split()[2:] == ["5.400", "5.000", "±", "0.200", "+0.400", "m", "(+8.0", "%)", "=", "+2.0", "std"]


def test_a_run_of_another_config_is_shown_beside_the_published_setup_flagged(tmp_path, monkeypatch) -> None:
    _board(tmp_path, monkeypatch)
    text = format_beside_published(_record("zzz999"))
    assert "config abc123, ANOTHER SETUP than this run's zzz999" in text and "+0.400 m" in text
    monkeypatch.setenv("LENGTHBENCH_LEADERBOARDS", str(tmp_path / "none"))
    assert "no ori row" in format_beside_published(_record("abc123"))


def test_a_subfolder_leaderboard_is_found_by_config_hash(tmp_path, monkeypatch) -> None:
    """The README demo's preset is published in ``<dataset>/quick/compare.csv`` beside the main board."""
    _board(tmp_path, monkeypatch)
    demo = tmp_path / "boards" / "sim-av2" / "quick"
    _write_board(demo, "quick1", {"minADE_6": 3.0, "minFDE_6": 8.0}, 0.1, 3)
    text = format_beside_published(_record("quick1"))
    assert "same config quick1" in text and str(demo / "compare.csv") in text
    line = next(line for line in text.splitlines() if line.split()[:2] == ["50", "minFDE_6"])
    assert line.split()[2:5] == ["4.800", "8.000", "±"]
    assert "same config abc123" in format_beside_published(_record("abc123"))  # the main board still answers
    several = format_beside_published(_record("zzz999"))  # two published setups, neither this run's
    assert "for configs abc123, quick1" in several and "beside" not in several


def test_rows_of_one_config_in_two_files_are_read_from_one_file(tmp_path, monkeypatch) -> None:
    """The same hash on the main board (2 seeds) and in a subfolder (3 seeds): the main board's rows only,
    its means and its seed count, and the file named is the one the numbers come from."""
    _board(tmp_path, monkeypatch, seeds=2)
    main = tmp_path / "boards" / "sim-av2" / "compare.csv"
    _write_board(tmp_path / "boards" / "sim-av2" / "more", "abc123", {"minADE_6": 3.0, "minFDE_6": 8.0}, 0.1, 3)
    text = format_beside_published(_record("abc123"))
    assert f"({main}, same config abc123; mean ± std over 2 seed(s))" in text
    line = next(line for line in text.splitlines() if line.split()[:2] == ["50", "minFDE_6"])
    assert line.split()[2:4] == ["4.800", "5.000"]


def test_another_setup_published_only_in_a_subfolder_names_that_file(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "boards" / "sim-av2" / "quick"
    _write_board(folder, "quick1", {"minFDE_6": 8.0}, 0.5, 3)
    monkeypatch.setenv("LENGTHBENCH_LEADERBOARDS", str(tmp_path / "boards"))
    text = format_beside_published(_record("zzz999"))
    assert f"({folder / 'compare.csv'}, config quick1, ANOTHER SETUP" in text and "-3.200 m" in text


def test_the_board_scored_on_the_run_s_own_split_is_preferred_and_another_is_flagged(tmp_path, monkeypatch) -> None:
    """The benchmark's test-split board sorts before the val-scored one of the same config: a run scored
    on val is shown beside the val board, and beside a test board only with a note."""
    boards = tmp_path / "boards" / "sim-av2"
    _write_board(boards / "bench", "abc123", {"minFDE_6": 4.0}, 0.1, 3, scored="test (5000 samples)")
    monkeypatch.setenv("LENGTHBENCH_LEADERBOARDS", str(tmp_path / "boards"))
    text = format_beside_published(_record("abc123"))
    assert "NOTE: the published rows are scored on test (5000 samples), this run on val (500 samples)" in text
    _write_board(boards / "bench-u32k", "abc123", {"minFDE_6": 5.0}, 0.2, 3)
    text = format_beside_published(_record("abc123"))
    assert str(boards / "bench-u32k" / "compare.csv") in text and "NOTE" not in text
    line = next(line for line in text.splitlines() if line.split()[:2] == ["50", "minFDE_6"])
    assert line.split()[2:4] == ["4.800", "5.000"]


def test_a_run_without_sample_counts_cannot_tell_whether_the_scenes_match(tmp_path, monkeypatch) -> None:
    _board(tmp_path, monkeypatch)
    record = _record("abc123")
    for values in record.metrics.values():
        del values["count"]
    text = format_beside_published(record)
    assert "this run on val (samples not recorded): whether they are the same scenes is not recorded" in text
