"""engine.allocator: when the retained-memory malloc settings are applied, and with what."""

from __future__ import annotations

import sys

import pytest

from lengthbench.engine import allocator


@pytest.fixture
def fresh(monkeypatch):
    """A process where nothing was decided yet, glibc's mallopt replaced by a recorder."""
    calls: list[tuple[int, int]] = []

    def mallopt(param: int, value: int) -> int:
        calls.append((param, value))
        return 1

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator, "_glibc_mallopt", lambda: mallopt)
    for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES", allocator.OPT_OUT):
        monkeypatch.delenv(name, raising=False)
    return calls


def test_sets_both_thresholds_once(fresh) -> None:
    assert allocator.retained() is False
    assert allocator.retain_freed_memory() is True
    assert fresh == [(-3, allocator.MMAP_THRESHOLD), (-1, allocator.TRIM_THRESHOLD)]
    assert allocator.retain_freed_memory() is True and allocator.retained() is True
    assert len(fresh) == 2, "the second call must not call mallopt again"


def test_a_refused_mmap_threshold_leaves_the_trim_threshold_alone(fresh, monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(allocator, "_glibc_mallopt", lambda: lambda param, value: calls.append(param) or 0)
    assert allocator.retain_freed_memory() is False and allocator.retained() is False
    assert calls == [-3]


def test_a_glibc_malloc_tunable_is_the_users_choice(fresh, monkeypatch) -> None:
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1048576")
    assert allocator.retain_freed_memory() is False
    assert fresh == []


def test_other_glibc_tunables_do_not_count(fresh, monkeypatch) -> None:
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.pthread.rseq=0")
    assert allocator.retain_freed_memory() is True


@pytest.mark.parametrize("value", ["0", "off", "False"])
def test_opt_out(fresh, monkeypatch, value) -> None:
    monkeypatch.setenv(allocator.OPT_OUT, value)
    assert allocator.retain_freed_memory() is False
    assert fresh == []


@pytest.mark.parametrize("name", ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"])
def test_the_users_own_malloc_settings_win(fresh, monkeypatch, name) -> None:
    monkeypatch.setenv(name, "65536")
    assert allocator.retain_freed_memory() is False
    assert fresh == []


def test_a_refused_setting_reports_false(fresh, monkeypatch) -> None:
    monkeypatch.setattr(allocator, "_glibc_mallopt", lambda: lambda param, value: 0)
    assert allocator.retain_freed_memory() is False


def test_no_glibc_no_change(fresh, monkeypatch) -> None:
    monkeypatch.setattr(allocator, "_glibc_mallopt", lambda: None)
    assert allocator.retain_freed_memory() is False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_real_mallopt_is_found_on_linux() -> None:
    mallopt = allocator._glibc_mallopt()
    if mallopt is None:
        pytest.skip("this Linux's C library is not glibc")
    assert mallopt(-1, allocator.TRIM_THRESHOLD) == 1  # glibc accepts the values this module sets
    assert mallopt(-3, allocator.MMAP_THRESHOLD) == 1


def test_the_command_line_applies_them_before_a_subcommand(fresh, capsys) -> None:
    from lengthbench.cli import main

    assert main(["list"]) == 0
    assert len(fresh) == 2
